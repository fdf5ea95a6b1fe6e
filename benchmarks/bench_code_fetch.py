"""Benchmark: what a GPU thread's code size costs when few threads run (small scenes).

A small scene's kernels run a handful of threads each, so a launch lasts as long as one
thread's chain of instructions. This times that chain two ways for the same arithmetic: the
same ``--ops`` independent fused multiply-adds (eight accumulators) written out straight
(``wp.static`` unrolled: ``ops`` instructions of machine code, about 16 bytes each) and as a
loop of eight a pass (a few hundred bytes of code, fetched once). If the straight code takes
longer than the loop, a thread's chain is bound by fetching its instructions, and the step's
large kernels (the mesh contact kernel's 111 KB) pay for their size, not only for their loads.
NVRTC for sm_90 makes the straight kernels 19, 68 and 134 KB of machine code at 1,024, 4,096 and
8,192 multiply-adds (``cuda_resources.compile_resources``), the loop 4.6 KB.

Each kernel is launched over ``--threads`` threads, ``--launches`` times in a CUDA graph, alone
and alternated with an evicting kernel (straight code of the largest size) that stands in for
the step's other kernels; the table gives microseconds a launch (median of ``--repeats``), the
evicting kernel's own time subtracted from the alternated column.

    python benchmarks/bench_code_fetch.py --device cuda:0
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys

import warp as wp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from graph_timing import seconds_per_replay  # noqa: E402

LANES = 8  # independent accumulators: the arithmetic is not one dependent chain
Accumulators = wp.types.vector(length=LANES, dtype=float)


@wp.func
def start_accumulators(s: float) -> Accumulators:
    return Accumulators(s, s + 1.0, s + 2.0, s + 3.0, s + 4.0, s + 5.0, s + 6.0, s + 7.0)


@wp.func
def multiply_add_pass(a: Accumulators, k: int, s: float) -> Accumulators:
    """One pass: LANES independent multiply-adds (one FFMA each on a GPU)."""
    c = float(k) * 1.0e-6 + 0.999
    return a * c + Accumulators(s)


@functools.cache
def straight_kernel(ops: int):
    """``ops`` multiply-adds written out (machine code grows with ``ops``)."""
    passes = ops // LANES

    @wp.kernel(enable_backward=False, module="unique")
    def straight(scale: wp.array(dtype=float), out: wp.array(dtype=float)):
        i = wp.tid()
        s = scale[i]
        a = start_accumulators(s)
        for k in range(wp.static(passes)):
            # wp.static in the body: Warp unrolls the loop whatever its length (the compiler would
            # keep a loop of more than about 128 passes)
            a = multiply_add_pass(a, wp.static(k), s)
        out[i] = wp.dot(a, Accumulators(1.0))

    return straight


@wp.kernel(enable_backward=False)
def looped(scale: wp.array(dtype=float), passes: int, out: wp.array(dtype=float)):
    """The same multiply-adds as :func:`straight_kernel`'s, in a loop (small code)."""
    i = wp.tid()
    s = scale[i]
    a = start_accumulators(s)
    for k in range(passes):
        a = multiply_add_pass(a, k, s)
    out[i] = wp.dot(a, Accumulators(1.0))


def time_graph(device, launches, repeats) -> float:
    """Median seconds per replay of a graph of the ``launches`` callables (10 replays a run)."""
    def record():
        for launch in launches:
            launch()
    return seconds_per_replay(device, record, 10, repeats)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--ops", type=int, nargs="*", default=[0, 1024, 4096, 8192])
    parser.add_argument("--threads", type=int, nargs="*", default=[1, 864])
    parser.add_argument("--launches", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json")
    args = parser.parse_args(argv)
    wp.init()
    device = wp.get_device(args.device)
    largest = max(args.ops)
    rows = []
    print(f"device {device.name}: {args.launches} launches a graph, microseconds a launch")
    print(f"{'threads':>8} {'ops':>6} {'straight':>9} {'looped':>8} {'straight, evicted':>18} {'looped, evicted':>16}")
    for threads in args.threads:
        scale = wp.full(threads, 1.0, dtype=float, device=device)
        out = wp.zeros(threads, dtype=float, device=device)

        def launch_straight(ops):
            return lambda: wp.launch(straight_kernel(ops), dim=threads, inputs=[scale, out], device=device)

        def launch_looped(ops):
            return lambda: wp.launch(looped, dim=threads, inputs=[scale, ops // LANES, out], device=device)

        evict = launch_straight(largest)
        evict_alone = time_graph(device, [evict] * args.launches, args.repeats) / args.launches
        for ops in args.ops:
            row = {"threads": threads, "ops": ops}
            for name, make in (("straight", launch_straight), ("looped", launch_looped)):
                kernel = make(ops)
                row[name] = time_graph(device, [kernel] * args.launches, args.repeats) / args.launches * 1e6
                pair = time_graph(device, [kernel, evict] * args.launches, args.repeats) / args.launches
                row[name + "_evicted"] = (pair - evict_alone) * 1e6
            rows.append(row)
            print(f"{threads:>8} {ops:>6} {row['straight']:>9.2f} {row['looped']:>8.2f} {row['straight_evicted']:>18.2f} "
                  f"{row['looped_evicted']:>16.2f}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": device.name, "launches": args.launches, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
