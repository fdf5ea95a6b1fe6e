#!/usr/bin/env bash
# GPU checks of the speed branch (issue 8), one part per device call (each well under 10 minutes):
#   PART=tests     the CUDA parametrisations of the suite (cell list, graph with a skin, factories, restarts)
#   PART=profile   launches, per-kernel device time and bytes per sphere: trial scene, 1M block (skin 0, 0.4)
#   PART=bench     Warp's hash grid vs the cell list; the settling block 1e3..1e6 with Warp's example; trial scene
#   PART=scaling   the settling block at N = 1e4 .. 1e8 (stops at the first size that does not fit)
# Results go to $OUT. Assumes PYTHONPATH holds warp and trimesh (../shared/gpu/README.md).
set -u
out="${OUT:-/tmp/out}"
mkdir -p "$out"
part="${PART:-tests}"
python3 -c "import warp as wp; wp.init(); print(wp.get_device('cuda:0').name)"
case "$part" in
tests)
    python3 -m pytest -q -p no:benchmark -p no:cacheprovider -k "cuda" tests/ 2>&1 | tail -25 | tee "$out/pytest_cuda.log" ;;
profile)
    python3 benchmarks/profile_kernels.py --device cuda:0 --dense 1000000 --feed-rate 400 --fill 1.0 --steps 20 2>&1 \
        | grep -v "^Module" | tee "$out/profile_kernels_cuda.log" ;;
bench)
    python3 benchmarks/bench_neighbors.py --device cuda:0 --sizes 1000 100000 1000000 --repeats 50 2>&1 \
        | grep -v "^Module" | tee "$out/bench_neighbors_cuda.log"
    python3 benchmarks/bench_settling.py --device cuda:0 --sizes 1000 10000 100000 1000000 --skins 0 0.4 \
        --settle-steps 200 --steps 200 --repeats 5 --stage-steps 20 --baseline-frames 10 \
        --json "$out/bench_settling_cuda.json" 2>&1 | grep -v "^Module\|^step took" | tee "$out/bench_settling_cuda.log"
    python3 benchmarks/bench_trial_transfer.py --device cuda:0 --feed-rate 400 --fill ${FILL:-1.0} --steps 2000 \
        --repeats 3 --json "$out/bench_trial_cuda.json" 2>&1 | grep -v "^Module" | tail -4 | tee "$out/bench_trial_cuda.log" ;;
scaling)
    python3 benchmarks/bench_settling.py --device cuda:0 --scaling --skins 0.4 --max-bytes ${MAX_BYTES:-75e9} \
        --settle-steps 50 --steps 50 --repeats 3 --stage-steps 5 --no-baseline \
        --json "$out/bench_scaling_cuda.json" 2>&1 | grep -v "^Module\|^step took" | tee "$out/bench_scaling_cuda.log" ;;
esac
