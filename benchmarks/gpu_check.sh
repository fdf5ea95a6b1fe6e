#!/usr/bin/env bash
# One device call after a merge: CUDA tests, the trial scene's kernel profile and speed, and the
# settling block (with Warp's example as the baseline), each under its own time limit.
# Assumes PYTHONPATH holds warp and trimesh (../shared/gpu/README.md). Logs go to $OUT.
set -u
out="${OUT:-/tmp/out}"
mkdir -p "$out"
python3 -c "import warp as wp; wp.init(); print(wp.get_device('cuda:0').name)" 2>&1 | tail -1
# -rxX lists the expected failures and the unexpected passes (an xpass of a CUDA known failure means it is fixed)
timeout "${T_TESTS:-200}" python3 -m pytest -q -rxX -p no:cacheprovider -k cuda tests/ 2>&1 | tail -25 > "$out/pytest_cuda.log"
tail -12 "$out/pytest_cuda.log"
timeout "${T_PROFILE:-70}" python3 benchmarks/profile_kernels.py --device cuda:0 --scene trial --fill 1.0 --steps 50 2>&1 \
    | grep -v "^Module" > "$out/profile_trial_cuda.log"; tail -14 "$out/profile_trial_cuda.log"
timeout "${T_TRIAL:-60}" python3 benchmarks/bench_trial_transfer.py --device cuda:0 --feed-rate 400 --fill 1.0 --steps 2000 \
    --repeats 3 --json "$out/bench_trial_cuda.json" 2>&1 | grep -v "^Module" | tail -4 | tee "$out/bench_trial_cuda.log"
timeout "${T_MESH:-60}" python3 benchmarks/bench_mesh_kernel.py --device cuda:0 --fill 1.0 --feed-rate 400 --cache /tmp/mesh_cache --block-dims 32 128 256 \
    2>&1 | grep -v "^Module" | tail -9 | tee "$out/bench_mesh_cuda.log"
timeout "${T_SETTLE:-160}" python3 benchmarks/bench_settling.py --device cuda:0 --sizes ${SIZES:-10000 1000000} --skins 0 0.4 \
    --settle-steps 100 --steps 200 --repeats 3 --stage-steps 10 --baseline-frames 10 \
    --json "$out/bench_settling_cuda.json" 2>&1 | grep -v "^Module\|^step took" | tee "$out/bench_settling_cuda.log" | tail -12
if [ "${T_EFFECTS:-0}" -gt 0 ]; then
    timeout "$T_EFFECTS" python3 benchmarks/bench_effects.py --device cuda:0 --count ${EFFECTS_N:-1000000} --skin 0.4 \
        --settle-steps 50 --steps 100 --repeats 5 --json "$out/bench_effects_cuda.json" 2>&1 | grep -v "^Module" \
        | tail -7 | tee "$out/bench_effects_cuda.log"
fi
tar czf "$out/logs.tgz" -C "$out" --exclude logs.tgz . 2>/dev/null
