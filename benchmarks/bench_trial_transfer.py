"""Benchmark: the seed's trial transfer scene (belts, CAD chute mesh, factory) at its real size.

Fills the chute for ``--fill`` simulated seconds, then times ``--steps`` steps two ways: the
whole loop as a run does it (factory insertion on the host every insertion interval included),
and the steps alone between insertions (replays of the captured graph of
``warpdem.simulation.GRAPH_STEPS`` steps, or on a CPU of two cores the step on two host threads,
``warpdem.solver.CPU_MESH_LANE``). Prints device, particles, steps, microseconds per step and
particle-steps per second, and the loop's host parts.

    python benchmarks/bench_trial_transfer.py --device cuda --feed-rate 400 --fill 2.0
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import warp as wp

HERE = os.path.dirname(os.path.abspath(__file__))


def load_scene():
    """scenes/trial_transfer.py as a module (the command line's scene loader)."""
    from warpdem.cli import load_scene as load_scene_file

    return load_scene_file(os.path.join(HERE, "..", "scenes", "trial_transfer.py"))


class HostParts:
    """Times (host clock) the parts of ``Simulation.step`` that run on the host between chunks of
    steps, while in its ``with`` block: the factories' insertion, the last good state's copy, the
    alarms' read, and the capture of new step graphs (after the launch span grew). Each part is a
    method wrapped on its instance; leaving the block removes the wrappers."""

    def __init__(self, sim):
        self.parts = {"insertion": (sim.factories, "insert_due"), "last good state": (sim.last_good, "capture"),
                      "alarms": (sim.solver, "read_alarms"), "graph capture": (sim, "_graph")}
        self.seconds = {name: 0.0 for name in self.parts}
        self.calls = {name: 0 for name in self.parts}
        self._graphs = sim._graphs

    def __enter__(self):
        for name, (owner, attribute) in self.parts.items():
            setattr(owner, attribute, self._timed(name, getattr(owner, attribute)))
        return self

    def __exit__(self, *exc):
        for owner, attribute in self.parts.values():
            owner.__dict__.pop(attribute, None)  # back to the class's method

    def _timed(self, name, function):
        def timed(*args, **kwargs):
            if name == "graph capture" and (args[0] if args else kwargs.get("steps", 2)) in self._graphs:
                return function(*args, **kwargs)  # a cached graph: no capture to time
            t0 = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                self.seconds[name] += time.perf_counter() - t0
                self.calls[name] += 1
        return timed


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None)
    parser.add_argument("--feed-rate", type=float, default=400.0)
    parser.add_argument("--fill", type=float, default=2.0, help="simulated seconds before timing")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--neighbor-skin", type=float, default=None,
                        help="the scene's neighbor_skin [R_min] (default: the scene's; 0: neighbour rows and "
                             "the walls' BVH searches every step)")
    parser.add_argument("--json")
    parser.add_argument("--block-dim", type=int, default=None,
                        help="threads per block of the per-particle launches other than the mesh kernel "
                             "(warpdem.solver.PARTICLE_BLOCK_DIM)")
    parser.add_argument("--mesh-block-dim", type=int, default=None,
                        help="threads per block of the mesh stage's launches (warpdem.solver.MESH_BLOCK_DIM, a "
                             "multiple of 32)")
    parser.add_argument("--row-candidates-first", choices=("yes", "no"), default=None,
                        help="mesh row candidates computed in a launch of their own first, or in the mesh "
                             "kernel (warpdem.solver.ROW_CANDIDATES_FIRST; default: the device's choice)")
    parser.add_argument("--beside-pairs", choices=("yes", "no"), default=None,
                        help="the mesh stage into rows of its own, on a CUDA stream of its own beside the particle "
                             "contacts (warpdem.solver.MESH_BESIDE_PAIRS; default: the device's choice)")
    args = parser.parse_args(argv)
    if args.beside_pairs is not None:
        import warpdem.solver

        for kind in ("cpu", "cuda"):
            warpdem.solver.MESH_BESIDE_PAIRS[kind] = args.beside_pairs == "yes"
    if args.row_candidates_first is not None:
        import warpdem.solver

        for kind in ("cpu", "cuda"):
            warpdem.solver.ROW_CANDIDATES_FIRST[kind] = args.row_candidates_first == "yes"
    if args.mesh_block_dim is not None:
        import warpdem.solver

        warpdem.solver.MESH_BLOCK_DIM = args.mesh_block_dim
    if args.block_dim is not None:
        import warpdem.solver

        warpdem.solver.PARTICLE_BLOCK_DIM = args.block_dim
    scene = load_scene()
    wp.init()
    skin = {} if args.neighbor_skin is None else {"neighbor_skin": args.neighbor_skin}
    sim = scene.build(device=args.device, feed_rate=args.feed_rate, duration_hint=args.fill + 1.0, **skin)
    device = sim.model.device
    sim.run(args.fill)
    active = int(sim.active().sum())
    # whole loop, insertion included; the host's share of it timed by part (each part's own
    # waits for the device included: the insertion's reads, the alarms' read)
    host = HostParts(sim)
    wp.synchronize_device(device)
    rebuilds = sim.solver.search.rebuild_count
    t0 = time.perf_counter()
    with host:
        sim.step(args.steps)
        wp.synchronize_device(device)
    loop = (time.perf_counter() - t0) / args.steps
    rebuilds = sim.solver.search.rebuild_count - rebuilds  # neighbour rows rebuilt in the loop
    # steps alone (no factory stop), as Simulation.step runs them between its stops: replays of the
    # long step graph (or, on a CPU of two cores or more, the step on two host threads)
    from warpdem.simulation import GRAPH_STEPS

    sim._steps(GRAPH_STEPS)  # captured before the timing
    replays = max(1, args.steps // GRAPH_STEPS)
    per_step = []
    for _ in range(args.repeats):
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        sim._steps(GRAPH_STEPS * replays)
        wp.synchronize_device(device)
        per_step.append((time.perf_counter() - t0) / (GRAPH_STEPS * replays))
    steps_only = statistics.median(per_step)
    lanes = "lanes" in sim._graphs
    name = device.name if device.is_cuda else "CPU (1 thread)"
    print(f"trial transfer, {args.feed_rate:g} particles/s, device {name}: {active} particles after {args.fill:g} s, "
          f"neighbor_skin {sim.solver.search.skin / sim.model.min_radius:g} R_min"
          f"{' (mesh candidate rows)' if sim.solver.mesh_rows is not None else ''}, "
          f"rows rebuilt every {args.steps / max(rebuilds, 1):.1f} steps in the loop")
    print(f"{'mode':>22} {'us/step':>9} {'p-steps/s':>10}")
    print(f"{'loop with insertion':>22} {loop * 1e6:>9.1f} {active / loop:>10.3g}")
    label = "steps (two threads)" if lanes else f"steps (graph of {GRAPH_STEPS})"
    print(f"{label:>22} {steps_only * 1e6:>9.1f} {active / steps_only:>10.3g}")
    print("loop's host parts [us/step]: " + ", ".join(
        f"{name} {seconds / args.steps * 1e6:.1f} ({host.calls[name]} calls)" for name, seconds in host.seconds.items()))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": name, "feed_rate": args.feed_rate, "particles": active, "dt": sim.dt,
                       "neighbor_skin": sim.solver.search.skin / sim.model.min_radius,
                       "loop_us_per_step": loop * 1e6, "graph_us_per_step": steps_only * 1e6,
                       "two_host_threads": lanes,
                       "loop_rebuilds": rebuilds, "loop_steps": args.steps,
                       "loop_host_us_per_step": {name: seconds / args.steps * 1e6
                                                 for name, seconds in host.seconds.items()},
                       "loop_host_calls": host.calls}, f, indent=2)


if __name__ == "__main__":
    main()
