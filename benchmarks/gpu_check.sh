#!/usr/bin/env bash
# One device call after a merge: CUDA tests, the trial scene's kernel profile and speed, the mesh
# kernel alone, the settling block (with Warp's example as the baseline) and the effect costs,
# each under its own time limit (T_<PART> seconds; 0 skips the part). Logs go to $OUT.
# Assumes PYTHONPATH holds warp and trimesh (../shared/gpu/README.md); XDIST=N runs the tests in
# N processes (needs pytest-xdist staged, e.g. from .gpu/xdist); TESTS_K="cuda and ..." picks a subset.
#   T_TESTS=200 T_PROFILE=70 T_TRIAL=60 T_MESH=60 T_PROBE=0 T_LAUNCH=0 T_SETTLE=160 T_EFFECTS=0 (defaults)
#   T_PROBE: the mesh kernel's stage clocks (mesh_stage_clocks, with the scene's skin);
#   T_LAUNCH: a trivial kernel's graph launch against its parameter count (bench_launch_params.py)
#   T_ROWS: mesh kernel and trial step with the row candidates computed first or in the mesh kernel
#   T_SORT: the dense block (SORT_N spheres, default 1M) in lattice order, in random slot order
#   (--shuffle) and shuffled then sorted by cell (--shuffle --sort), alternated
#   T_BESIDE: trial step with the mesh stage beside the particle contacts (MESH_BESIDE_PAIRS) or
#   after them, alternated, and the CUDA test of both ways (test_mesh_skin -k beside)
#   T_AB: the 1M dense block (AB_N spheres) with the defaults against each switch:
#   --block-dim 256, --max-registers 128, --snapshot-host (last good state over PCIe), --no-plane-masks
#   T_SKIN: trial step and loop at each neighbour skin of SKIN_VALUES [R_min] (default "0.4 0.8 1.2 0.4
#   0.8 1.2"), with how often the rows were rebuilt (every 5.8 steps at the scene's 0.4 R_min)
#   T_EFFECTS: bench_effects.py on the dense block (EFFECTS_N spheres); EFFECTS_ONLY="bare;default" picks
#   configurations (names as bench_effects.py --only spells them, separated by ';'); EFFECTS_FUSED=both times
#   each configuration with the second half kick fused into the next drift and apart (--fused-kicks)
#   T_STALLS: Nsight Compute's warp stall reasons and source counters of the 1M dense block's contact kernel
#   (constant rolling, no ledger; the full report in $OUT/ncu_stalls.txt)
#   T_NCU: per-kernel Nsight Compute metrics of the trial scene and the dense block (NCU_N spheres)
#   T_STAGES: the trial step's graph with stages left out (bench_trial_stages.py: which stage sets the step)
#   T_FETCH: straight code against a loop of the same arithmetic, one thread and 864 (bench_code_fetch.py)
#   SIZES="10000 1000000" SKINS="0 0.4" SETTLE_ARGS="--settle-steps 100 --steps 200 --repeats 3
#   --stage-steps 10 --baseline-frames 10"
set -u
out="${OUT:-/tmp/out}"
mkdir -p "$out"
python3 -c "import warp as wp; wp.init(); print(wp.get_device('cuda:0').name)" 2>&1 | tail -1
on() { [ "${1:-0}" -gt 0 ]; }
if on "${T_TESTS:-200}"; then
    workers=""
    if on "${XDIST:-0}"; then workers="-n $XDIST"; fi
    # -v writes a line per test as it ends, into $OUT (it comes back even when the time limit cuts
    # the run before pytest's summary: an eighth-session run lost the names of its 6 failures so);
    # SIGINT at the limit makes pytest print the summary of what ran. -rfExX lists failures, errors,
    # expected failures and unexpected passes (an xpass of a CUDA known failure means it is fixed)
    timeout -s INT "${T_TESTS:-200}" python3 -m pytest -v -rfExX -p no:cacheprovider $workers -k "${TESTS_K:-cuda}" tests/ \
        > "$out/pytest_cuda.log" 2>&1
    grep -E "FAILED|ERROR|XPASS|passed|failed" "$out/pytest_cuda.log" | grep -v "PASSED" | tail -20
fi
if on "${T_PROFILE:-70}"; then
    timeout "${T_PROFILE:-70}" python3 benchmarks/profile_kernels.py --device cuda:0 --scene trial --fill 1.0 --steps 50 2>&1 \
        | grep -v "^Module" > "$out/profile_trial_cuda.log"; tail -14 "$out/profile_trial_cuda.log"
fi
if on "${T_TRIAL:-60}"; then
    timeout "${T_TRIAL:-60}" python3 benchmarks/bench_trial_transfer.py --device cuda:0 --feed-rate 400 --fill 1.0 --steps 2000 \
        --repeats 3 --json "$out/bench_trial_cuda.json" 2>&1 | grep -v "^Module" | tail -4 | tee "$out/bench_trial_cuda.log"
    # and at the scene's steady size (about 1,050 particles after 3 s at 400 particles/s)
    timeout "${T_TRIAL:-60}" python3 benchmarks/bench_trial_transfer.py --device cuda:0 --feed-rate 400 --fill 3.0 --steps 2000 \
        --repeats 3 --json "$out/bench_trial_full_cuda.json" 2>&1 | grep -v "^Module" | tail -4 \
        | tee "$out/bench_trial_full_cuda.log"
fi
if on "${T_AB:-0}"; then
    ab="benchmarks/bench_settling.py --device cuda:0 --sizes ${AB_N:-1000000} --skins 0.4 --settle-steps 50 --steps 100
        --repeats 3 --stage-steps 5 --no-baseline"
    for flags in "" "--block-dim 256" "--max-registers 128" "--snapshot-host" "--no-plane-masks" ""; do
        echo "== dense ${AB_N:-1000000} $flags" | tee -a "$out/ab.log"
        timeout "$T_AB" python3 $ab $flags 2>&1 | grep -v "^Module\|^step took" | tail -1 | tee -a "$out/ab.log"
    done
fi
if on "${T_ROWS:-0}"; then
    # the mesh row candidates computed first, in a launch of their own (ROW_CANDIDATES_FIRST), or in
    # the mesh kernel: the mesh kernel alone and the trial step, alternated, T_ROWS seconds a run
    for v in no yes no yes; do
        echo "== row candidates first: $v" | tee -a "$out/rows_ab.log"
        timeout "$T_ROWS" python3 benchmarks/bench_mesh_kernel.py --device cuda:0 --fill 1.0 --feed-rate 400 \
            --cache /tmp/mesh_cache --row-candidates-first $v 2>&1 | grep -v "^Module" | tail -4 | tee -a "$out/rows_ab.log"
        timeout "$T_ROWS" python3 benchmarks/bench_trial_transfer.py --device cuda:0 --feed-rate 400 --fill 1.0 \
            --steps 2000 --repeats 3 --row-candidates-first $v 2>&1 | grep -v "^Module" | tail -2 | tee -a "$out/rows_ab.log"
    done
fi
if on "${T_SORT:-0}"; then
    for flags in "" "--shuffle" "--shuffle --sort" "" "--shuffle" "--shuffle --sort"; do
        echo "== dense ${SORT_N:-1000000} $flags" | tee -a "$out/sort.log"
        timeout "$T_SORT" python3 benchmarks/bench_settling.py --device cuda:0 --sizes ${SORT_N:-1000000} --skins 0.4 \
            --settle-steps 50 --steps 100 --repeats 3 --stage-steps 5 --no-baseline $flags 2>&1 \
            | grep -v "^Module\|^step took" | tail -1 | tee -a "$out/sort.log"
    done
fi
if on "${T_BESIDE:-0}"; then
    timeout -s INT "$T_BESIDE" python3 -m pytest -v -rfExX -p no:cacheprovider -k "cuda and beside" \
        tests/test_mesh_skin.py > "$out/pytest_beside.log" 2>&1
    grep -E "FAILED|ERROR|passed|failed" "$out/pytest_beside.log" | grep -v PASSED | tail -5
    for v in no yes no yes; do
        echo "== mesh stage beside the pair contacts: $v" | tee -a "$out/beside_ab.log"
        timeout "$T_BESIDE" python3 benchmarks/bench_trial_transfer.py --device cuda:0 --feed-rate 400 --fill 1.0 \
            --steps 2000 --repeats 3 --beside-pairs $v 2>&1 | grep -v "^Module" | tail -2 | tee -a "$out/beside_ab.log"
    done
fi
if on "${T_SKIN:-0}"; then
    for skin in ${SKIN_VALUES:-0.4 0.8 1.2 0.4 0.8 1.2}; do
        echo "== trial, neighbor_skin $skin R_min" | tee -a "$out/skin.log"
        timeout "$T_SKIN" python3 benchmarks/bench_trial_transfer.py --device cuda:0 --feed-rate 400 --fill 1.0 \
            --steps 2000 --repeats 3 --neighbor-skin "$skin" 2>&1 | grep -v "^Module" | tail -4 | tee -a "$out/skin.log"
    done
fi
if on "${T_MESH:-60}"; then
    timeout "${T_MESH:-60}" python3 benchmarks/bench_mesh_kernel.py --device cuda:0 --fill 1.0 --feed-rate 400 \
        --cache /tmp/mesh_cache --block-dims 32 128 256 2>&1 | grep -v "^Module" | tail -9 | tee "$out/bench_mesh_cuda.log"
fi
if on "${T_PROBE:-0}"; then
    python3 benchmarks/mesh_stage_clocks/make_probe_copy.py /tmp/warpdem_probe > /dev/null \
        && (cd /tmp/warpdem_probe && WARPDEM_PROBE=1 CACHE=/tmp/mesh_cache PYTHONPATH=$PWD:$PYTHONPATH \
            timeout "$T_PROBE" python3 benchmarks/mesh_stage_clocks/probe_mesh.py 2>&1 | grep -v "^Module" | tail -6) \
        | tee "$out/probe_mesh_cuda.log"
fi
if on "${T_LAUNCH:-0}"; then
    timeout "$T_LAUNCH" python3 benchmarks/bench_launch_params.py --device cuda:0 2>&1 | grep -v "^Module" \
        | tee "$out/bench_launch_cuda.log"
fi
if on "${T_SETTLE:-160}"; then
    timeout "${T_SETTLE:-160}" python3 benchmarks/bench_settling.py --device cuda:0 --sizes ${SIZES:-10000 1000000} \
        --skins ${SKINS:-0 0.4} ${SETTLE_ARGS:---settle-steps 100 --steps 200 --repeats 3 --stage-steps 10 --baseline-frames 10} \
        --json "$out/bench_settling_cuda.json" 2>&1 | grep -v "^Module\|^step took" | tee "$out/bench_settling_cuda.log" | tail -12
fi
if on "${T_EFFECTS:-0}"; then
    only=()
    if [ -n "${EFFECTS_ONLY:-}" ]; then IFS=';' read -ra names <<< "$EFFECTS_ONLY"; only=(--only "${names[@]}"); fi
    timeout "$T_EFFECTS" python3 benchmarks/bench_effects.py --device cuda:0 --count ${EFFECTS_N:-1000000} --skin 0.4 \
        --settle-steps 50 --steps 100 --repeats 5 "${only[@]}" ${EFFECTS_FUSED:+--fused-kicks $EFFECTS_FUSED} \
        --json "$out/bench_effects_cuda.json" 2>&1 | grep -v "^Module" | tail -12 | tee "$out/bench_effects_cuda.log"
fi
if on "${T_STALLS:-0}"; then
    timeout "$T_STALLS" ncu --kernel-name regex:contact_kernel --launch-skip 2 --launch-count 1 --section SpeedOfLight \
        --section Occupancy --section WarpStateStats --section SchedulerStats --section MemoryWorkloadAnalysis \
        --section SourceCounters python3 benchmarks/ncu_step.py --scene settling --count ${NCU_N:-1000000} \
        --rolling-model constant --no-ledger --warmup 20 --steps 3 > "$out/ncu_stalls.txt" 2>&1
    grep -E "Duration|Stall|stall|Warp Cycles|Achieved Occupancy|Hit Rate|Mem Busy|Issued Ipc" "$out/ncu_stalls.txt" | head -40
fi
if on "${T_NCU:-0}"; then
    # Nsight Compute: each kernel's duration, DRAM and SM throughput, registers, achieved occupancy
    # and local-memory loads, over eager steps of the trial scene and of the 1M dense block
    metrics=gpu__time_duration.sum,dram__throughput.avg.pct_of_peak_sustained_elapsed,sm__throughput.avg.pct_of_peak_sustained_elapsed
    metrics=$metrics,launch__registers_per_thread,sm__warps_active.avg.pct_of_peak_sustained_active
    metrics=$metrics,l1tex__t_sectors_pipe_lsu_mem_local_op_ld.sum
    timeout "$T_NCU" ncu --csv --metrics $metrics --launch-skip 40 --launch-count 80 python3 benchmarks/ncu_step.py \
        --scene trial --cache /tmp/mesh_cache --warmup 3 --steps 6 > "$out/ncu_trial.csv" 2> "$out/ncu_trial.err"
    python3 benchmarks/ncu_summary.py "$out/ncu_trial.csv" | tee "$out/ncu_trial_summary.txt"
    timeout "$T_NCU" ncu --csv --metrics $metrics --launch-skip 10 --launch-count 40 python3 benchmarks/ncu_step.py \
        --count ${NCU_N:-1000000} --warmup 3 --steps 3 > "$out/ncu_dense.csv" 2> "$out/ncu_dense.err"
    python3 benchmarks/ncu_summary.py "$out/ncu_dense.csv" | tee "$out/ncu_dense_summary.txt"
fi
if on "${T_STAGES:-0}"; then
    timeout "$T_STAGES" python3 benchmarks/bench_trial_stages.py --device cuda:0 --fill 1.0 --replays 30 --repeats 5 \
        --json "$out/trial_stages_cuda.json" 2>&1 | grep -v "^Module" | tail -14 | tee "$out/trial_stages_cuda.log"
fi
if on "${T_FETCH:-0}"; then
    timeout "$T_FETCH" python3 benchmarks/bench_code_fetch.py --device cuda:0 --json "$out/code_fetch_cuda.json" 2>&1 \
        | grep -v "^Module" | tail -10 | tee "$out/code_fetch_cuda.log"
fi
tar czf "$out/logs.tgz" -C "$out" --exclude logs.tgz . 2>/dev/null
