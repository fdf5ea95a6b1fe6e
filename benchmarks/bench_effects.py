"""Benchmark: what each optional effect costs, by switching it on and off (issue 8).

The dense settling block of bench_settling.py (Hertz-Mindlin with tangential history, planes of a
box, gravity) runs in several configurations that differ by one effect each:

==================  ==========================================================================
bare                no rolling resistance (mu_r = 0: the rolling path is compiled out), no ledger
+ ledger            the energy ledger on (loss terms per contact, one booking launch a step)
+ rolling, const    mu_r = 0.05, the constant torque (EDEM type A): no rolling history
+ rolling, EPSD     mu_r = 0.05, the EPSD spring-dashpot (Ai et al. 2011): rolling history rows
default             EPSD rolling and the ledger, as ``warpdem.Simulation`` runs by default
const, no orient.   ``+ rolling, const`` without the spheres' orientations integrated
                    (``Simulation(sphere_orientations=False)``)
==================  ==========================================================================

Each configuration is built once (kernels compiled, block settled for ``--settle-steps``), then
the configurations are timed in turn, ``--repeats`` rounds of ``--steps`` steps each, so that a
machine whose speed drifts (other work, clocks) disturbs every configuration alike; the table
gives the median particle-steps per second, the cost relative to ``bare`` and the device bytes
per sphere each configuration holds. Kernels are specialised with ``wp.static`` on these
features, so ``bare`` runs code with no rolling or ledger instructions at all.

    python benchmarks/bench_effects.py --device cpu --count 10000
    python benchmarks/bench_effects.py --device cuda:0 --count 1000000 --skin 0.4
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import statistics
import sys
import time
import warnings

import warp as wp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_settling import array_bytes, build, device_name, set_contact_cuda_options  # noqa: E402

CONFIGURATIONS = {
    "bare": dict(rolling_friction=0.0, track_energy=False),
    "+ ledger": dict(rolling_friction=0.0, track_energy=True),
    "+ rolling, const": dict(rolling_friction=0.05, rolling_model="constant", track_energy=False),
    "+ rolling, EPSD": dict(rolling_friction=0.05, rolling_model="epsd", track_energy=False),
    "default": dict(rolling_friction=0.05, rolling_model="epsd", track_energy=True),
    "const, no orient.": dict(rolling_friction=0.05, rolling_model="constant", track_energy=False,
                              sphere_orientations=False),
}


PAIR_LOOPS = {"plain": ("never", False), "screen": ("always", False), "quad": ("never", True),
              "screen quad": ("always", True)}
"""``--pair-loop`` choices: (``SCREEN_PARTNERS``, ``QUAD_ROWS``) of :mod:`warpdem.solver` (the partner
screen, the neighbour rows read four entries a load)."""


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None)
    parser.add_argument("--count", type=int, default=10000, help="spheres in the block")
    parser.add_argument("--skin", type=float, default=0.0, help="neighbour skin [R_min]")
    parser.add_argument("--settle-steps", type=int, default=200)
    parser.add_argument("--steps", type=int, default=200, help="steps per timed round")
    parser.add_argument("--repeats", type=int, default=5, help="timed rounds per configuration")
    parser.add_argument("--only", nargs="+", choices=list(CONFIGURATIONS), help="a subset of the configurations")
    parser.add_argument("--max-registers", type=int, default=None,
                        help="CUDA: cap the contact kernel's registers a thread (warpdem.solver.CONTACT_CUDA_OPTIONS)")
    parser.add_argument("--smem-spilling", action="store_true",
                        help="CUDA: the contact kernel spills registers to shared memory (launch bounds 256)")
    parser.add_argument("--block-dim", type=int, default=None,
                        help="threads per block of the per-particle launches (warpdem.solver.PARTICLE_BLOCK_DIM)")
    parser.add_argument("--fused-kicks", choices=("yes", "no", "both"), default=None,
                        help="each step's second half kick in the next step's kick-drift launch "
                             "(warpdem.solver.FUSE_KICKS; default: on); both: each configuration both ways, timed in turn")
    parser.add_argument("--pair-loop", nargs="+", choices=list(PAIR_LOOPS), default=None,
                        help="the contact kernel's pair loop (warpdem.solver.SCREEN_PARTNERS and QUAD_ROWS; "
                             "default: the library's, the screen with rolling friction on CUDA, quad rows); "
                             "several: each configuration each way, timed in turn")
    parser.add_argument("--radius-argument", choices=("yes", "no", "both"), default=None,
                        help="a scene of one particle radius passes it to the contact kernels (warpdem.solver."
                             "ONE_RADIUS_ARGUMENT; default: on); both: each configuration both ways, timed in turn")
    parser.add_argument("--kind-arguments", choices=("yes", "no", "both"), default=None,
                        help="a scene of one kind of particle passes its mass and 1/I to the contact kernels "
                             "(warpdem.solver.ONE_KIND_ARGUMENTS; default: on); both: each configuration both ways")
    parser.add_argument("--json")
    args = parser.parse_args(argv)
    if args.block_dim is not None:
        import warpdem.solver

        warpdem.solver.PARTICLE_BLOCK_DIM = args.block_dim
    set_contact_cuda_options(args)
    wp.init()
    device = str(wp.get_device(args.device))
    import warpdem.solver

    fusings = {None: [None], "yes": [True], "no": [False], "both": [False, True]}[args.fused_kicks]
    loops = args.pair_loop or [None]
    radii = {None: [None], "yes": [True], "no": [False], "both": [False, True]}[args.radius_argument]
    kinds = {None: [None], "yes": [True], "no": [False], "both": [False, True]}[args.kind_arguments]
    runs = {}  # label: (configuration, FUSE_KICKS, pair loop, ONE_RADIUS_ARGUMENT, ONE_KIND_ARGUMENTS)
    for name in args.only or list(CONFIGURATIONS):
        for fused, loop, radius, kind in itertools.product(fusings, loops, radii, kinds):
            label = name if len(fusings) == 1 else f"{name}, {'fused' if fused else 'kick apart'}"
            if len(loops) > 1:
                label = f"{label}, {loop}"
            if len(radii) > 1:
                label = f"{label}, {'r arg.' if radius else 'r loaded'}"
            if len(kinds) > 1:
                label = f"{label}, {'kind arg.' if kind else 'kind loaded'}"
            runs[label] = (name, fused, loop, radius, kind)
    names = list(runs)
    sims = {}
    for label, (name, fused, loop, radius, kind) in runs.items():
        if fused is not None:
            warpdem.solver.FUSE_KICKS = fused
        if loop is not None:
            screen, warpdem.solver.QUAD_ROWS = PAIR_LOOPS[loop]
            warpdem.solver.SCREEN_PARTNERS.update(cpu=screen, cuda=screen)
        if radius is not None:
            warpdem.solver.ONE_RADIUS_ARGUMENT = radius
        if kind is not None:
            warpdem.solver.ONE_KIND_ARGUMENTS = kind
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sim = build(args.count, device, args.skin, **CONFIGURATIONS[name])
        sim.step(args.settle_steps)
        sims[label] = sim
    samples = {name: [] for name in names}
    rebuilds = {name: sims[name].solver.search.rebuild_count for name in names}  # neighbour rows rebuilt
    for _ in range(args.repeats):
        for name in names:
            sim = sims[name]
            wp.synchronize_device(device)
            t0 = time.perf_counter()
            sim.step(args.steps)
            wp.synchronize_device(device)
            samples[name].append((time.perf_counter() - t0) / args.steps)
    rows = []
    timed_steps = args.repeats * args.steps
    for name in names:
        per_step = statistics.median(samples[name])
        held = sum(b for _, b, _ in array_bytes(sims[name]))
        rows.append({"configuration": name, **CONFIGURATIONS[runs[name][0]], "fused_kicks": runs[name][1],
                     "pair_loop": runs[name][2], "radius_argument": runs[name][3], "kind_arguments": runs[name][4],
                     "seconds_per_step": per_step,
                     "particle_steps_per_s": args.count / per_step, "bytes_per_sphere": held / args.count,
                     "spread": (max(samples[name]) - min(samples[name])) / per_step,
                     "rebuilds_per_100_steps": 100.0 * (sims[name].solver.search.rebuild_count - rebuilds[name])
                     / timed_steps})
    bare = {runs[r["configuration"]][1:]: r["seconds_per_step"] for r in rows if runs[r["configuration"]][0] == "bare"}
    print(f"device {device_name(device)}, {args.count} spheres, skin {args.skin:g} R_min, "
          f"{args.repeats} x {args.steps} steps per configuration (interleaved)")
    print(f"{'configuration':<30} {'p-steps/s':>10} {'us/step':>9} {'vs bare':>8} {'B/sphere':>9} {'spread':>7} "
          f"{'rebuilds/100':>12}")
    for r in rows:
        base = bare.get(runs[r["configuration"]][1:])
        ratio = f"{r['seconds_per_step'] / base:>8.2f}" if base else f"{'-':>8}"
        print(f"{r['configuration']:<30} {r['particle_steps_per_s']:>10.3g} {r['seconds_per_step'] * 1e6:>9.1f} "
              f"{ratio} {r['bytes_per_sphere']:>9.0f} {r['spread']:>7.1%} {r['rebuilds_per_100_steps']:>12.1f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": device_name(device), "count": args.count, "skin": args.skin, "rows": rows}, f,
                      indent=2)


if __name__ == "__main__":
    main()
