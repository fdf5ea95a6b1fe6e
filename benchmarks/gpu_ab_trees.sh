#!/usr/bin/env bash
# This tree against a baseline tree on the same GPU in the same call: the mesh kernel alone and the
# trial step, the two trees alternated for ROUNDS rounds, each tree with its own filled-state cache.
#   BASE=/root/base (a `git archive` of the baseline commit, unpacked), ROUNDS=2,
#   T_MESH=60 T_TRIAL=60 (seconds a run), FILLS="1.0" (simulated seconds of filling; 3.0 is the
#   scene's steady size of about 1,050 particles)
# Assumes warp and trimesh under /root/site (../shared/gpu/README.md). Logs go to $OUT/ab_trees.log.
set -u
out="${OUT:-/tmp/out}"
base="${BASE:?BASE must name the baseline tree}"
here="$PWD"
mkdir -p "$out"
log="$out/ab_trees.log"
for round in $(seq "${ROUNDS:-2}"); do
    for tree in "$here" "$base"; do
        if [ "$tree" = "$here" ]; then name=this; else name=base; fi
        (
            cd "$tree" || exit 1
            export PYTHONPATH="/root/site:$tree"
            echo "== $name tree ($tree), round $round" | tee -a "$log"
            timeout "${T_MESH:-60}" python3 benchmarks/bench_mesh_kernel.py --device cuda:0 --fill 1.0 \
                --feed-rate 400 --cache "/tmp/mesh_cache_$name" 2>&1 | grep -v "^Module" | tail -6 | tee -a "$log"
            for fill in ${FILLS:-1.0}; do
                echo "-- trial, fill $fill s" | tee -a "$log"
                timeout "${T_TRIAL:-60}" python3 benchmarks/bench_trial_transfer.py --device cuda:0 --feed-rate 400 \
                    --fill "$fill" --steps 2000 --repeats 3 2>&1 | grep -v "^Module" | tail -3 | tee -a "$log"
            done
        )
    done
done
