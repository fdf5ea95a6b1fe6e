"""Summarise an Nsight Compute CSV (``ncu --csv --metrics ...``) per kernel: the median of each
metric over the kernel's profiled launches, kernels sorted by their summed duration.

    ncu --csv --metrics gpu__time_duration.sum,launch__registers_per_thread --launch-count 60 \\
        python benchmarks/ncu_step.py --scene trial > trial.csv
    python benchmarks/ncu_summary.py trial.csv

The kernel names are cut before Warp's ``_<hash>_cuda_kernel_forward`` suffix.
"""

from __future__ import annotations

import argparse
import collections
import csv
import re
import statistics

SHORT = {
    "gpu__time_duration.sum": "time",
    "dram__throughput.avg.pct_of_peak_sustained_elapsed": "dram%",
    "sm__throughput.avg.pct_of_peak_sustained_elapsed": "sm%",
    "launch__registers_per_thread": "regs",
    "sm__warps_active.avg.pct_of_peak_sustained_active": "occ%",
    "l1tex__t_sectors_pipe_lsu_mem_local_op_ld.sum": "local ld sectors",
    "launch__grid_size": "blocks",
}


def kernel_label(name: str) -> str:
    return re.split(r"_[0-9a-f]{6,}_cuda_kernel|_cuda_kernel", name)[0]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("csv")
    args = parser.parse_args(argv)
    with open(args.csv, newline="") as handle:
        rows = [r for r in csv.reader(handle) if len(r) > 8]
    if not rows:
        print("no ncu rows (see the profiler's stderr)")
        return
    head = rows[0]
    col = {name: head.index(name) for name in ("ID", "Kernel Name", "Metric Name", "Metric Unit", "Metric Value")}
    values = collections.defaultdict(lambda: collections.defaultdict(list))
    units = {}
    launches = collections.defaultdict(set)
    for r in rows[1:]:
        kernel = kernel_label(r[col["Kernel Name"]])
        metric = r[col["Metric Name"]]
        try:
            value = float(r[col["Metric Value"]].replace(",", ""))
        except ValueError:
            continue
        values[kernel][metric].append(value)
        units[metric] = r[col["Metric Unit"]]
        launches[kernel].add(r[col["ID"]])
    metrics = sorted({m for per in values.values() for m in per}, key=lambda m: (m != "gpu__time_duration.sum", m))
    header = f"{'kernel':<44} {'launches':>8} " + " ".join(
        f"{SHORT.get(m, m)[:16] + (' [' + units[m] + ']' if units[m] and m == 'gpu__time_duration.sum' else ''):>18}"
        for m in metrics)
    print(header)
    order = sorted(values, key=lambda k: -sum(values[k].get("gpu__time_duration.sum", [0.0])))
    for kernel in order:
        cells = " ".join(f"{statistics.median(values[kernel][m]) if values[kernel][m] else float('nan'):>18.1f}"
                         for m in metrics)
        print(f"{kernel[:44]:<44} {len(launches[kernel]):>8} {cells}")


if __name__ == "__main__":
    main()
