"""Benchmark: the particle contact stage alone on Warp's CPU device, replayed from a CPU graph, to
resolve changes of a few per cent that the whole-run comparison with LAMMPS (bench_lammps.py,
whose two codes' rates swing by up to 1.3x between runs on a shared machine) cannot.

Builds the dense block of bench_settling.py (``--count`` spheres, skin 0.4 R_min, ``--rolling``
mu_r, the ledger off unless ``--ledger``), settles it ``--settle-steps`` steps, then captures
``--replays`` evaluations of ``Solver.eval_contact_forces`` (the share counts, the zeroing and the
contact kernel) in one CPU graph and replays it ``--rounds`` times. Each evaluation sees the same
positions; the contact rows advance in place as in a step, which leaves the work per evaluation
the same. Prints the minimum and the median over the rounds, in µs per evaluation, and a checksum
of the forces after the first evaluation (two trees that should agree to the bit print the same).

    python benchmarks/bench_cpu_eval.py --count 10000
    PYTHONPATH=/path/to/other/tree python /path/to/other/tree/benchmarks/bench_cpu_eval.py --count 10000

Alternate two trees a few times: the minimum is the steadiest figure on a busy machine.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
import warnings

import numpy as np
import warp as wp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from bench_settling import build  # noqa: E402


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--count", type=int, default=10000)
    parser.add_argument("--rolling", type=float, default=0.0, help="rolling friction mu_r (0: none compiled in)")
    parser.add_argument("--ledger", action="store_true", help="with the energy ledger")
    parser.add_argument("--settle-steps", type=int, default=200)
    parser.add_argument("--replays", type=int, default=100, help="evaluations in the graph")
    parser.add_argument("--rounds", type=int, default=7)
    args = parser.parse_args(argv)
    wp.config.quiet = True
    wp.init()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = build(args.count, "cpu", 0.4, rolling_friction=args.rolling, track_energy=args.ledger)
    sim.step(args.settle_steps)
    solver, state, contacts, dt = sim.solver, sim.state, sim.contacts_history, sim.dt
    solver.eval_contact_forces(state, contacts, dt)
    checksum = float(np.abs(state.forces.numpy()).astype(np.float64).sum())
    with wp.ScopedCapture(device="cpu") as capture:
        for _ in range(args.replays):
            solver.eval_contact_forces(state, contacts, dt)
    per_eval = []
    for _ in range(args.rounds):
        t0 = time.perf_counter()
        wp.capture_launch(capture.graph)
        per_eval.append((time.perf_counter() - t0) / args.replays)
    print(f"{args.count} spheres, rolling {args.rolling:g}, ledger {'on' if args.ledger else 'off'}: contact stage "
          f"min {min(per_eval) * 1e6:.1f} us, median {statistics.median(per_eval) * 1e6:.1f} us per evaluation "
          f"({args.rounds} rounds of {args.replays}); sum |F| after one evaluation {checksum:.7g} N")


if __name__ == "__main__":
    main()
