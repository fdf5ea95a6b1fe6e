"""Eager steps of a benchmark scene, for a kernel profiler (Nsight Compute) to sample.

Builds the dense settling block (``--scene settling --count N``, bench_settling.build with a skin of
0.4 R_min) or the filled trial transfer scene (``--scene trial``, bench_mesh_kernel.build, its
cached state), runs ``--warmup`` steps, then ``--steps`` steps one stage at a time (no graph), so that
a profiler filtering by kernel name sees each kernel launched on a realistic state:

    ncu --kernel-name regex:contact_kernel --launch-skip 2 --launch-count 1 \\
        --section SpeedOfLight --section Occupancy --section WarpStateStats \\
        python benchmarks/ncu_step.py --scene settling --count 1000000

Prints nothing of its own but the scene's size (the profiler prints its report).
"""

from __future__ import annotations

import argparse
import os
import sys

import warp as wp

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--scene", choices=["settling", "trial"], default="settling")
    parser.add_argument("--count", type=int, default=1_000_000, help="spheres of the settling block")
    parser.add_argument("--rolling-model", default="epsd", choices=["epsd", "constant", "none"])
    parser.add_argument("--no-ledger", action="store_true", help="settling block without the energy ledger")
    parser.add_argument("--cache", default="/tmp/mesh_cache", help="trial scene: where its filled state is cached")
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--max-registers", type=int, default=None, help="cap the contact kernel's registers")
    parser.add_argument("--smem-spilling", action="store_true", help="the contact kernel spills to shared memory")
    args = parser.parse_args(argv)
    from bench_settling import set_contact_cuda_options

    set_contact_cuda_options(args)
    wp.config.quiet = True
    wp.init()
    if args.scene == "settling":
        import bench_settling

        rolling = {"rolling_friction": 0.0} if args.rolling_model == "none" else {"rolling_model": args.rolling_model}
        sim = bench_settling.build(args.count, args.device, 0.4, track_energy=not args.no_ledger, **rolling)
    else:
        import bench_mesh_kernel

        sim = bench_mesh_kernel.build(argparse.Namespace(neighbor_skin=None, device=args.device,
                                                         feed_rate=400.0, fill=1.0, cache=args.cache))
    sim.step(args.warmup)
    wp.synchronize_device(args.device)
    s, state, dt = sim.solver, sim.state, sim.dt
    for _ in range(args.steps):
        s.integrate_kick_drift(state, dt)
        s.search.update(state, s.alarms)
        s.eval_contact_forces(state, sim.contacts_history, dt)
        s.integrate_kick(state, dt)
    wp.synchronize_device(args.device)
    print(f"{args.scene}: {sim.model.particle_count} slots, {args.steps} eager steps after {args.warmup}")


if __name__ == "__main__":
    main()
