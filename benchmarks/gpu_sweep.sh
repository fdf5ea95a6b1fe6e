#!/usr/bin/env bash
# One device call: the accuracy-against-cost sweep on the GPU machine through Dask (one or more
# workers pinned to each GPU). Assumes PYTHONPATH holds warp and trimesh (../shared/gpu/README.md)
# and the Dask wheels in .gpu/dask (same README). Results and reports go to $OUT.
#   WPG="1 8" ARGS="--axis grid_cell=20.5 --seeds 1" SMALL=--small bash benchmarks/gpu_sweep.sh
set -u
out="${OUT:-/tmp/out}"
mkdir -p "$out"
python3 -m pip install -q --no-index --no-deps --target /root/site .gpu/dask/*.whl 2>&1 | tail -1
python3 -c "import dask, distributed; print('dask', dask.__version__)"
gpus="${GPUS:-1}"
for w in ${WPG:-8}; do
    dir="$out/study_w$w"
    start=$(date +%s.%N)
    timeout "${LIMIT:-3000}" python3 -m warpdem.cli sweep scenes/trial_transfer.py ${SMALL:-} --out "$dir" \
        --gpus "$gpus" --workers-per-gpu "$w" ${ARGS:-} --title "${TITLE:-Accuracy against cost (GPU)}" 2> "$dir.log"
    # cut short by LIMIT: the report of the runs that finished (whole seeds first)
    test -f "$dir/report.md" || python3 -m warpdem.cli sweep scenes/trial_transfer.py ${SMALL:-} --out "$dir" \
        ${ARGS:-} --report-only --title "${TITLE:-Accuracy against cost (GPU)} (cut short)" 2>> "$dir.log"
    end=$(date +%s.%N)
    echo "workers per GPU $w, GPUs $gpus: $(python3 -c "print(f'{$end - $start:.1f}')") s wall; $(grep -c ' ok ' "$dir.log") ok, $(grep -c 'unstable\|failed' "$dir.log") not ok"
    tail -2 "$dir.log"
    tar czf "$out/study_w$w.tgz" -C "$out" "study_w$w" "study_w$w.log"
done
