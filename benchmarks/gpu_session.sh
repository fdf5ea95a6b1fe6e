#!/usr/bin/env bash
# One device call: the CUDA parametrisations of the test suite, then the benchmarks (settling box
# with Warp's example_dem baseline; the trial transfer scene). Results go to $OUT.
# Assumes PYTHONPATH holds warp and trimesh (../shared/gpu/README.md).
set -u
out="${OUT:-/tmp/out}"
mkdir -p "$out"
python3 -c "import warp as wp; wp.init(); print(wp.get_device('cuda:0').name)"
python3 -m pytest -q -p no:benchmark -p no:cacheprovider -k "cuda" tests/ 2>&1 | tail -25 | tee "$out/pytest_cuda.log"
python3 benchmarks/bench_settling.py --device cuda:0 --sizes ${SIZES:-1000 10000 100000 1000000} --skins 0 0.4 \
    --settle-steps 200 --steps 200 --repeats 5 --stage-steps 20 --baseline-frames 10 \
    --json "$out/bench_settling_cuda.json" 2>&1 | grep -v "^Module\|^step took" | tee "$out/bench_settling_cuda.log"
python3 benchmarks/bench_trial_transfer.py --device cuda:0 --feed-rate 400 --fill ${FILL:-2.0} --steps 2000 \
    --json "$out/bench_trial_cuda.json" 2>&1 | grep -v "^Module" | tail -4 | tee "$out/bench_trial_cuda.log"
