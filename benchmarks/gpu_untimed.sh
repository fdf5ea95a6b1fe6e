#!/usr/bin/env bash
# One device call for the changes no GPU has timed yet (sessions 13-15), in order of what they
# decide, each part under its own limit; logs to $OUT (card and commit in $OUT/card.txt):
#   1. the trial step, this tree with the mesh stage beside the particle contacts or not
#      (MESH_BESIDE_PAIRS, --beside-pairs no|yes), against the BASE tree (a `git archive` of
#      2d6f6f0, the last GPU timing, unpacked), alternated for ROUNDS rounds (T_TRIAL s a run);
#   2. the 1M dense block's effect costs: bare, constant rolling, the default (T_EFFECTS s);
#   3. the CUDA tests of the untimed code paths (T_TESTS s; XDIST workers, pytest-xdist staged).
# Assumes warp and trimesh under /root/site (../shared/gpu/README.md).
#   BASE=/root/base ROUNDS=2 T_TRIAL=55 T_EFFECTS=120 T_TESTS=80 XDIST=12 (DEVICE=cpu EFFECTS_N=2000: a dry run here)
set -u
out="${OUT:-/tmp/out}"
mkdir -p "$out"
base="${BASE:?BASE must name the baseline tree}"
python3 -c "import warp as wp; wp.init(); print(wp.get_device('${DEVICE:-cuda:0}').name)" 2>&1 | tail -1 | tee "$out/card.txt"
git log -1 --format=%h 2>/dev/null | tee -a "$out/card.txt"
trial() {  # tree, then bench_trial_transfer's extra arguments
    local tree="$1"; shift
    (cd "$tree" && PYTHONPATH="/root/site:$tree" timeout "${T_TRIAL:-55}" python3 benchmarks/bench_trial_transfer.py \
        --device "${DEVICE:-cuda:0}" --feed-rate 400 --fill 1.0 --steps 2000 --repeats 3 "$@" 2>&1 | grep -v "^Module" | tail -4)
}
for round in $(seq "${ROUNDS:-2}"); do
    for v in no yes; do
        echo "== this tree, beside pairs $v, round $round" | tee -a "$out/trial_ab.log"
        trial "$PWD" --beside-pairs "$v" | tee -a "$out/trial_ab.log"
    done
    echo "== base tree ($base), round $round" | tee -a "$out/trial_ab.log"
    trial "$base" | tee -a "$out/trial_ab.log"
done
timeout "${T_EFFECTS:-120}" python3 benchmarks/bench_effects.py --device "${DEVICE:-cuda:0}" --count "${EFFECTS_N:-1000000}" --skin 0.4 \
    --settle-steps 50 --steps 100 --repeats 5 --only bare "+ rolling, const" default --json "$out/effects.json" 2>&1 \
    | grep -v "^Module" | tail -7 | tee "$out/effects.log"
workers=""
if [ "${XDIST:-12}" -gt 0 ]; then workers="-n ${XDIST:-12}"; fi
timeout -s INT "${T_TESTS:-80}" python3 -m pytest -v -rfExX -p no:cacheprovider $workers \
    -k "cuda and (beside or sort or ascending or evaluated or book_the_energy or rows)" tests/ > "$out/pytest_cuda.log" 2>&1
grep -E "FAILED|ERROR|XPASS|passed|failed" "$out/pytest_cuda.log" | grep -v PASSED | tail -12
