"""Benchmark: the same study run with different numbers of Dask workers (CPU worker processes, or
workers pinned to GPUs), each into a fresh folder, in one process on one machine. Prints, per
layout, the wall time of the whole sweep, the speed-up and parallel efficiency against the first
layout, and the largest difference of any run's metrics from the first layout's run of the same
key (same configuration and seed: the results must not depend on where a run ran).

    python benchmarks/sweep_scaling.py --out /tmp/scaling --workers 1 2 -- --small --axis grid_cell=20.5
    python benchmarks/sweep_scaling.py --out $OUT/scaling --gpus 1 --workers-per-gpu 1 4 -- --small
    python benchmarks/sweep_scaling.py --out $OUT/scaling --gpu-counts 1 2 4 -- ...  # one worker per GPU
Arguments after ``--`` go to ``warpdem sweep`` (scene options, axes, seeds).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
TRIAL = os.path.join(HERE, "..", "scenes", "trial_transfer.py")


def largest_difference(a: dict, b: dict) -> float:
    """Largest relative difference between two runs' metrics (0 when identical)."""
    worst = 0.0
    for name, x in a["metrics"].items():
        y = b["metrics"].get(name, math.nan)
        if isinstance(x, float) and math.isnan(x) and isinstance(y, float) and math.isnan(y):
            continue
        scale = max(abs(x), abs(y), 1e-300)
        worst = max(worst, abs(x - y) / scale if math.isfinite(x) and math.isfinite(y) else math.inf)
    return worst


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    sweep_args = argv[argv.index("--") + 1:] if "--" in argv else []
    own = argv[:argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--scene", default=TRIAL)
    p.add_argument("--workers", type=int, nargs="*", default=[], help="CPU worker counts")
    p.add_argument("--gpus", type=int, default=None, help="with --workers-per-gpu: GPUs used")
    p.add_argument("--workers-per-gpu", type=int, nargs="*", default=[])
    p.add_argument("--gpu-counts", type=int, nargs="*", default=[], help="GPU counts, one worker each")
    p.add_argument("--json")
    args = p.parse_args(own)
    from warpdem import cli
    from warpdem.study import load_records

    layouts = [(f"{w} CPU workers", ["--workers", str(w), "--device", "cpu"], w) for w in args.workers]
    layouts += [(f"{args.gpus or 1} GPU x {w} workers", ["--gpus", str(args.gpus or 1), "--workers-per-gpu", str(w)],
                 (args.gpus or 1) * w) for w in args.workers_per_gpu]
    layouts += [(f"{g} GPUs x 1 worker", ["--gpus", str(g)], g) for g in args.gpu_counts]
    rows = []
    base = None
    for name, options, parallel in layouts:
        folder = os.path.join(args.out, name.replace(" ", "_"))
        t0 = time.perf_counter()
        code = cli.main(["sweep", args.scene, "--out", folder, "--quiet", *options, *sweep_args])
        wall = time.perf_counter() - t0
        records = {r["key"]: r for r in load_records(folder)}
        ok = sum(r["status"] == "ok" for r in records.values())
        if base is None:
            base = (wall, records, parallel)
        common = [k for k in records if k in base[1] and records[k]["status"] == base[1][k]["status"] == "ok"]
        diff = max((largest_difference(records[k], base[1][k]) for k in common), default=math.nan)
        speedup = base[0] / wall
        rows.append({"layout": name, "exit": code, "runs": len(records), "ok": ok, "wall_s": wall, "speedup": speedup,
                     "efficiency": speedup / (parallel / base[2]), "largest_difference": diff,
                     "devices": sorted({r.get("device", "?") for r in records.values()})})
    print(f"\n{'layout':>22} {'runs':>5} {'ok':>4} {'wall s':>8} {'speed-up':>9} {'efficiency':>10} {'max diff':>9}  device")
    for r in rows:
        print(f"{r['layout']:>22} {r['runs']:>5} {r['ok']:>4} {r['wall_s']:>8.1f} {r['speedup']:>9.2f} "
              f"{r['efficiency']:>10.2f} {r['largest_difference']:>9.1e}  {', '.join(r['devices'])}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
