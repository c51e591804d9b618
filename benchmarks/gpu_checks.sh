#!/usr/bin/env bash
# The GPU checks and benchmarks of one device session, in priority order, each under its own
# time limit, outputs in $OUT (default ./gpu_out). Run from the repository root on a CUDA machine
# where taichi (and pytest) import, e.g. after
#   python3 -m pip install -q --no-index --no-deps --no-build-isolation --target /tmp/site .whl/*.whl .
#   export PYTHONPATH=/tmp/site
# Usage: bash benchmarks/gpu_checks.sh [SECONDS]   (the whole budget, default 560)
set -u
BUDGET=${1:-560}
OUT=${OUT:-gpu_out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
T0=$(date +%s)
left() { echo $(( BUDGET - ($(date +%s) - T0) )); }
step() { echo "=== $1 at $(( $(date +%s) - T0 )) s"; }
# Taichi's compile warnings, filtered from the printed tails (the files keep everything)
F="Potential division|pcg.py|beta = g|den = delta|\^\^\^|^$|Warning|While compiling|not int32|activate|deactivate"
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader

step "generate the 640x480 wave sequence (40 frames, clothing, object, noise)"
SEQ=${SEQ:-/tmp/tifusion_gpu_seq}
[ -d "$SEQ" ] || python3 -P -c "
import tifusion; tifusion.init('cpu')
from tifusion.synth.scene import SynthOptions, generate
generate('$SEQ', SynthOptions(frames=40, width=640, height=480, motion='wave'), progress=False)"

step "full system (the body tracked), PCG one iteration per launch (compiles in ~40 s instead of ~100 s)"
TIFUSION_PCG_UNROLL=1 timeout $(( $(left) < 240 ? $(left) : 240 )) python3 benchmarks/bench_pipeline.py --arch cuda \
  --seq "$SEQ" --frames 40 --progress --json "$OUT/bench_pipeline.json" > "$OUT/bench_pipeline.txt" 2>&1
grep -v -E "$F" "$OUT/bench_pipeline.txt" | tail -16

step "kernel profile of the full system (the profiler compiles its own kernels: ~100 s)"
TIFUSION_PCG_UNROLL=1 timeout $(( $(left) < 200 ? $(left) : 200 )) python3 benchmarks/bench_pipeline.py --arch cuda \
  --seq "$SEQ" --frames 12 --warmup 4 --kernel-profile > "$OUT/kernel_profile.txt" 2>&1
grep -E "^\[" "$OUT/kernel_profile.txt" | head -40

step "full system, the body pose solved jointly with the warp field (body mode joint)"
TIFUSION_PCG_UNROLL=1 timeout $(( $(left) < 150 ? $(left) : 150 )) python3 benchmarks/bench_pipeline.py --arch cuda \
  --seq "$SEQ" --frames 40 --body-mode joint --json "$OUT/bench_pipeline_joint.json" > "$OUT/bench_pipeline_joint.txt" 2>&1
grep -v -E "$F" "$OUT/bench_pipeline_joint.txt" | tail -14

step "full system with Taichi's memory pool at 0.35 GB (peak process memory)"
TIFUSION_PCG_UNROLL=1 timeout $(( $(left) < 70 ? $(left) : 70 )) python3 benchmarks/bench_pipeline.py --arch cuda \
  --seq "$SEQ" --frames 16 --device-memory-gb 0.35 --json "$OUT/bench_pipeline_mem035.json" > "$OUT/bench_pipeline_mem035.txt" 2>&1
grep -v -E "$F" "$OUT/bench_pipeline_mem035.txt" | tail -4

step "joint motion tests on CUDA (the one-block triangular solves)"
timeout $(( $(left) < 300 ? $(left) : 300 )) python3 -P -m pytest -q -x -p no:cacheprovider --arch cuda \
  tests/test_joint_motion.py > "$OUT/tests_joint.txt" 2>&1
tail -4 "$OUT/tests_joint.txt"

step "body fit tests on CUDA (passed 2026-12-20)"
timeout $(( $(left) < 240 ? $(left) : 240 )) python3 -P -m pytest -q -x -p no:cacheprovider --arch cuda \
  tests/test_body_fit.py > "$OUT/tests_body_fit.txt" 2>&1
tail -4 "$OUT/tests_body_fit.txt"
step "block Cholesky against numpy (CUDA only; passed 2026-12-20)"
timeout $(( $(left) > 10 ? $(left) - 5 : 5 )) python3 -P -m pytest -q -p no:cacheprovider --arch cuda tests/test_dense_cholesky.py > "$OUT/tests_chol.txt" 2>&1
tail -3 "$OUT/tests_chol.txt"
step end
