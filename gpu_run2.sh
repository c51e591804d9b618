#!/usr/bin/env bash
# kernel profile (PCG one launch an iteration, for its compile time) beside the engine alone (no body)
T0=$(date +%s)
python3 -m pip install -q --no-index --no-deps --no-build-isolation --target /tmp/site .whl/*.whl . 2>&1 | grep -v WARN | tail -2
export PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1
OUT=${OUT:-gpu_out}; mkdir -p $OUT
F="Potential division|pcg.py|beta = g|den = delta|\^\^\^|^$|Warning|While compiling|not int32|activate|deactivate"
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader
SEQ=/tmp/gpuseq
python3 -P -c "
import tifusion; tifusion.init('cpu')
from tifusion.synth.scene import SynthOptions, generate
generate('$SEQ', SynthOptions(frames=40, width=640, height=480, motion='wave'), progress=False)" > $OUT/seq.txt 2>&1
echo "=== seq at $(( $(date +%s)-T0 )) s"
B="python3 -P benchmarks/bench_pipeline.py --arch cuda --seq $SEQ"
TIFUSION_PCG_UNROLL=1 TI_OFFLINE_CACHE_FILE_PATH=/tmp/tc1 timeout 400 $B --frames 14 --warmup 4 --kernel-profile > $OUT/kernel_profile.txt 2>&1 &
P1=$!
TI_OFFLINE_CACHE_FILE_PATH=/tmp/tc2 timeout 400 $B --frames 40 --body-mode none --lock /tmp/l2 --lock-peers 2 --json $OUT/bench_engine.json > $OUT/bench_engine.txt 2>&1 &
P2=$!
TI_OFFLINE_CACHE_FILE_PATH=/tmp/tc3 timeout 400 $B --frames 40 --lock /tmp/l2 --lock-peers 2 --json $OUT/bench_full.json > $OUT/bench_full.txt 2>&1 &
P3=$!
wait $P2; echo "=== engine alone rc=$? at $(( $(date +%s)-T0 )) s"; grep -v -E "$F" $OUT/bench_engine.txt | grep -E "^\||frames/s|busy"
wait $P3; echo "=== full rc=$? at $(( $(date +%s)-T0 )) s"; grep -v -E "$F" $OUT/bench_full.txt | grep -E "^\||frames/s|busy"
wait $P1; echo "=== profile rc=$? at $(( $(date +%s)-T0 )) s"; grep -v -E "$F" $OUT/kernel_profile.txt | grep -E "^\||frames/s|busy" | head -20; grep -E "^\[" $OUT/kernel_profile.txt | head -70
