"""Plot: particle-steps per second against N from ``bench_settling.py --json`` files, one line
per device and skin, log-log, with the memory-bound ceiling issue 8 quotes for an H100 (about
6e9: 3 TB/s over a few hundred bytes a particle-step) for scale. Prints the table it plots.

    python benchmarks/bench_settling.py --device cuda:0 --scaling --skins 0.4 --json scaling.json
    python benchmarks/plot_scaling.py scaling.json --out benchmarks/scaling.svg
"""

from __future__ import annotations

import argparse
import json

CEILING = 6.0e9
"""Memory-bound ceiling of the dense step on an H100 as issue 8 estimates it [particle-steps/s]."""


def series(paths: list[str]) -> dict:
    """{(device, skin, label): [(N, particle-steps/s), ...]} from bench_settling JSON files
    (rows that were skipped, e.g. for memory, are left out)."""
    out = {}
    for path in paths:
        with open(path) as f:
            data = json.load(f)
        label = data.get("label") or f"commit {data.get('commit') or '?'}"
        for row in data["rows"]:
            if "skipped" in row:
                continue
            key = (row.get("device", data.get("device", "?")), float(row["skin"]), label)
            out.setdefault(key, []).append((int(row["N"]), float(row["particle_steps_per_s"])))
    return {key: sorted(points) for key, points in out.items()}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("json", nargs="+", help="bench_settling.py --json outputs")
    parser.add_argument("--out", required=True, help="image to write (.svg, .png, ...)")
    args = parser.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = series(args.json)
    if not lines:
        raise SystemExit("no timed rows in " + ", ".join(args.json))
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    print(f"{'device':<28} {'skin':>5} {'N':>12} {'p-steps/s':>10}  source")
    for (device, skin, label), points in sorted(lines.items()):
        n = [p[0] for p in points]
        rate = [p[1] for p in points]
        ax.loglog(n, rate, "o-", label=f"{device}, skin {skin:g} R_min ({label})")
        for count, value in points:
            print(f"{device:<28} {skin:>5.2f} {count:>12,d} {value:>10.3g}  {label}")
    ax.axhline(CEILING, color="grey", ls="--", lw=1, label="memory-bound ceiling (H100, issue 8)")
    ax.set_xlabel("spheres N")
    ax.set_ylabel("particle-steps per second")
    ax.set_title("Dense settling block: Hertz-Mindlin, EPSD rolling, energy ledger")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
