#!/usr/bin/env bash
# The GPU checks and benchmarks of one device session, in priority order, each under its own
# time limit, outputs in $OUT (default ./gpu_out). Run from the repository root on a CUDA machine
# where taichi (and pytest) import, e.g. after
#   python3 -m pip install -q --no-index --no-deps --no-build-isolation --target /tmp/site .whl/*.whl .
#   export PYTHONPATH=/tmp/site
# Usage: bash benchmarks/gpu_checks.sh [SECONDS]   (the whole budget, default 560)
#        SKIP="profile mem035" bash benchmarks/gpu_checks.sh   (leave out the steps so named)
set -u
SKIP=" ${SKIP:-} "
want() { [[ "$SKIP" != *" $1 "* ]]; }
BUDGET=${1:-560}
OUT=${OUT:-gpu_out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
T0=$(date +%s)
left() { echo $(( BUDGET - ($(date +%s) - T0) )); }
lim() { local l; l=$(left); echo $(( l < $1 ? (l > 5 ? l : 5) : $1 )); }
step() { echo "=== $1 at $(( $(date +%s) - T0 )) s"; }
# Taichi's compile warnings, filtered from the printed tails (the files keep everything)
F="Potential division|pcg.py|beta = g|den = delta|\^\^\^|^$|Warning|While compiling|not int32|activate|deactivate"
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader

if want kernels; then
step "one-block Cholesky (shared and global paths), the normal equations, the exhaustive nearest point and 4-NN scan against numpy / cKDTree"
timeout $(lim 150) python3 -P -m pytest -q -x -p no:cacheprovider --arch cuda tests/test_dense_cholesky.py \
  tests/test_knn.py tests/test_body_fit.py -k "block or nearest or fused or normal_equations or compact or tiled or scan or exhaustive" \
  > "$OUT/tests_kernels.txt" 2>&1
tail -3 "$OUT/tests_kernels.txt"
step "the same Cholesky tests with the shared-memory path off (TIFUSION_SHARED_CHOLESKY=0: the global path)"
TIFUSION_SHARED_CHOLESKY=0 timeout $(lim 90) python3 -P -m pytest -q -x -p no:cacheprovider --arch cuda \
  tests/test_dense_cholesky.py > "$OUT/tests_cholesky_shared.txt" 2>&1
tail -3 "$OUT/tests_cholesky_shared.txt"
fi

if want micro; then
step "the dense Cholesky's paths and block sizes (U = 106): µs per solve, error against numpy"
timeout $(lim 90) python3 -P benchmarks/micro_cholesky.py > "$OUT/micro_cholesky.txt" 2>&1
grep -E "^\||^dense" "$OUT/micro_cholesky.txt"
want micro_ne && timeout $(lim 60) python3 -P benchmarks/micro_normal_equations.py > "$OUT/micro_normal_equations.txt" 2>&1
grep -E "^\||^normal" "$OUT/micro_normal_equations.txt"
fi

step "generate the 640x480 wave sequence (40 frames, clothing, object, noise)"
SEQ=${SEQ:-/tmp/tifusion_gpu_seq}
[ -d "$SEQ" ] || python3 -P -c "
import tifusion; tifusion.init('cpu')
from tifusion.synth.scene import SynthOptions, generate
generate('$SEQ', SynthOptions(frames=40, width=640, height=480, motion='wave'), progress=False)"

# PCG_UNROLL=1 bash benchmarks/gpu_checks.sh: PCG one iteration per launch in the benchmarks (the
# unrolled kernel's ~100 s compile saved; GN + PCG is then ~2x slower), else the defaults.
[ -n "${PCG_UNROLL:-}" ] && export TIFUSION_PCG_UNROLL=$PCG_UNROLL
# BASE_SITE=DIR: a site folder with another build of the package installed (e.g. the previous
# commit's: git archive COMMIT | tar -x -C base, then pip install --no-deps --target DIR base),
# benchmarked by this tree's bench_pipeline.py in the same call, side by side: both runs compile
# at once (a cold second frame alone takes 2-2.5 minutes on an H200), then wait for each other
# (--lock-peers 2) and time their frames one at a time (--lock), so neither is timed while the
# other compiles. Each gets its own kernel cache.
if want bench; then
step "full system (the body tracked), PCG unroll ${TIFUSION_PCG_UNROLL:-default (unrolled: its compile takes ~100 s)}${BASE_SITE:+, beside the baseline in $BASE_SITE}"
PEERS=1; [ -n "${BASE_SITE:-}" ] && want baseline && PEERS=2
LOCK="$OUT/bench.lock"; rm -f "$LOCK" "$LOCK.ready"
L=$(lim 360)
timeout $L python3 benchmarks/bench_pipeline.py --arch cuda --seq "$SEQ" --frames 40 --lock "$LOCK" \
  --lock-peers $PEERS --json "$OUT/bench_pipeline.json" > "$OUT/bench_pipeline.txt" 2>&1 &
P1=$!
if [ $PEERS = 2 ]; then
TI_OFFLINE_CACHE_FILE_PATH=/tmp/tifusion_base_cache PYTHONPATH="$BASE_SITE:${PYTHONPATH:-}" timeout $L \
  python3 -P benchmarks/bench_pipeline.py --arch cuda --seq "$SEQ" --frames 40 --lock "$LOCK" --lock-peers 2 \
  --json "$OUT/bench_pipeline_baseline.json" > "$OUT/bench_pipeline_baseline.txt" 2>&1 &
P2=$!
fi
wait $P1
grep -v -E "$F" "$OUT/bench_pipeline.txt" | tail -26
if [ $PEERS = 2 ]; then
wait $P2
step "the baseline build in $BASE_SITE"
grep -v -E "$F" "$OUT/bench_pipeline_baseline.txt" | tail -16
fi
fi

# variant NAME LIMIT_S TAIL ENV...: the full-system benchmark again with the environment ENV (a
# switch's baseline), into $OUT/bench_pipeline_NAME.{json,txt}; its last TAIL lines printed
variant() {
  local name=$1 l=$2 tail_n=$3
  shift 3
  env "$@" timeout $(lim "$l") python3 benchmarks/bench_pipeline.py --arch cuda --seq "$SEQ" --frames 40 \
    --json "$OUT/bench_pipeline_$name.json" > "$OUT/bench_pipeline_$name.txt" 2>&1
  grep -v -E "$F" "$OUT/bench_pipeline_$name.txt" | tail -"$tail_n"
}

if want scans0; then
step "the same with the node queries and edges by the index and the ring search (TIFUSION_NODE_SCAN=0 TIFUSION_EDGE_SCAN=0: the growth read waits again; the scans' baseline)"
variant scans0 200 26 TIFUSION_NODE_SCAN=0 TIFUSION_EDGE_SCAN=0
fi

if want early0; then
step "the same with the body tracked after the engine's frame (TIFUSION_BODY_EARLY=0: the earlier body launch's baseline; kernels cached)"
variant early0 150 26 TIFUSION_BODY_EARLY=0
fi

if want trace; then
step "the device's timeline without the kernel profiler (CUPTI through PyTorch's profiler; kernels cached)"
timeout $(lim 150) python3 benchmarks/trace_device.py --seq "$SEQ" --frames 12 --top 30 > "$OUT/trace_device.txt" 2>&1
grep -v -E "$F" "$OUT/trace_device.txt" | tail -50
fi

if want unfused; then
step "the same with the body's LM iteration as ten launches (TIFUSION_BODY_FUSED=0, the baseline)"
variant unfused 150 14 TIFUSION_BODY_FUSED=0
fi

if want shared; then
step "the same with the one-block Cholesky in global memory (TIFUSION_SHARED_CHOLESKY=0, the baseline)"
variant shared 150 14 TIFUSION_SHARED_CHOLESKY=0
fi

if want memory; then
# (each run compiles the kernels of a first frame, ~50 s on an H100: 80 s was too short)
step "where the GPU memory goes (0.35 GB pool; module loading lazy, then eager)"
CUDA_MODULE_LOADING=LAZY timeout $(lim 160) python3 benchmarks/probe_gpu_memory.py --seq "$SEQ" \
  > "$OUT/memory_lazy.txt" 2>&1
grep -E "^\||^CUDA" "$OUT/memory_lazy.txt"
want memory_eager && CUDA_MODULE_LOADING=EAGER timeout $(lim 160) python3 benchmarks/probe_gpu_memory.py --seq "$SEQ" \
  > "$OUT/memory_eager.txt" 2>&1
grep -E "^\||^CUDA" "$OUT/memory_eager.txt"
fi

if want cprofile; then
step "where the host's time goes (cProfile over the frames after the warm-up)"
timeout $(lim 120) python3 benchmarks/bench_pipeline.py --arch cuda --seq "$SEQ" --frames 20 --cprofile \
  > "$OUT/cprofile.txt" 2>&1
grep -v -E "$F" "$OUT/cprofile.txt" | grep -A 28 "by tottime" | head -30
fi

if want grid; then
step "the same with the body's nearest vertices by the grid (the scan's baseline; kernels cached)"
timeout $(lim 90) python3 benchmarks/bench_pipeline.py --arch cuda --body-nearest grid \
  --seq "$SEQ" --frames 40 --json "$OUT/bench_pipeline_grid.json" > "$OUT/bench_pipeline_grid.txt" 2>&1
grep -v -E "$F" "$OUT/bench_pipeline_grid.txt" | tail -14
fi

if want profile; then
step "kernel profile of the full system (the profiler compiles its own kernels; PCG one iteration per launch)"
TIFUSION_PCG_UNROLL=1 timeout $(lim 170) python3 benchmarks/bench_pipeline.py --arch cuda \
  --seq "$SEQ" --frames 10 --warmup 4 --kernel-profile > "$OUT/kernel_profile.txt" 2>&1
grep -E "^\[" "$OUT/kernel_profile.txt" | head -40
fi

if want mem035; then
step "full system with Taichi's memory pool at 0.35 GB (peak process memory)"
timeout $(lim 70) python3 benchmarks/bench_pipeline.py --arch cuda \
  --seq "$SEQ" --frames 16 --device-memory-gb 0.35 --json "$OUT/bench_pipeline_mem035.json" > "$OUT/bench_pipeline_mem035.txt" 2>&1
grep -v -E "$F" "$OUT/bench_pipeline_mem035.txt" | tail -4
fi

if want bodytests; then
step "body fit tests on CUDA"
timeout $(lim 240) python3 -P -m pytest -q -x -p no:cacheprovider --arch cuda \
  tests/test_body_fit.py > "$OUT/tests_body_fit.txt" 2>&1
tail -4 "$OUT/tests_body_fit.txt"
fi

if want jointtests; then
step "joint motion tests on CUDA"
timeout $(lim 300) python3 -P -m pytest -q -x -p no:cacheprovider --arch cuda \
  tests/test_joint_motion.py > "$OUT/tests_joint.txt" 2>&1
tail -4 "$OUT/tests_joint.txt"
fi
step end
