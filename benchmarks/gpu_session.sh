#!/usr/bin/env bash
# One device call: CUDA test run of the core tests, then the settling benchmark with the
# Warp example baseline. Results go to $OUT (JSON + log). Assumes PYTHONPATH holds warp.
set -u
out="${OUT:-/tmp/out}"
mkdir -p "$out"
python3 -c "import warp as wp; wp.init(); print(wp.get_device('cuda:0').name)"
python3 -m pytest -q -p no:benchmark -p no:cacheprovider tests/test_core_impacts.py tests/test_core_dynamics.py \
    tests/test_core_search_and_input.py 2>&1 | tail -15 | tee "$out/pytest_cuda.log"
python3 benchmarks/bench_settling.py --device cuda:0 --sizes ${SIZES:-1000 10000 100000 1000000} \
    --settle-steps 200 --steps 200 --repeats 5 --stage-steps 20 --baseline-frames 10 \
    --json "$out/bench_settling_cuda.json" 2>&1 | grep -v "^Module\|^step took" | tee "$out/bench_settling_cuda.log"
