"""Benchmark: which stages set the trial transfer scene's graph step (its critical path).

Fills the chute for ``--fill`` simulated seconds, then replays a captured graph of
``warpdem.simulation.GRAPH_STEPS`` steps with stages of the step left out, one variant after
another, the whole step first and last (its drift over the run shows the noise):

* ``whole``: the step as ``Simulation.step`` runs it;
* ``no mesh stage``: neither the row candidates nor the mesh contact kernel;
* ``no row candidates``: the mesh kernel reads the candidates the last evaluation left;
* ``no pair stage``: neither the shares nor the particle contact kernel;
* ``no shares``: no launch of the rolling caps' shares (where the kick-drift does not copy them, the
  contact kernel reads the records' stale ones);
* ``no rebuild test``: no conditional rebuild node (the rows of the fill are kept);
* ``mesh after pairs``: one stream (the mesh stage after the particle contacts, not beside them);
* ``pairs only``, ``mesh only``: the one contact stage, no rebuild test;
* ``pairs only, idle rebuild test``: the particle contacts after a conditional rebuild node whose
  flag is never raised (the node's own cost, no rebuild);
* ``integration only``: kick-drift and kick.

A left-out stage changes the physics (a variant's few hundred steps are not a simulation to
trust): this is a timing of graph shapes, for the question which launch the step waits on. The
variants run in one process, each from the filled state (copied once, put back with the
neighbour rows rebuilt before each); each is captured, replayed once to warm up, then timed
``--repeats`` times over ``--replays`` replays (median).

    python benchmarks/bench_trial_stages.py --device cuda:0 --fill 1.0
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import warp as wp

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from bench_trial_transfer import load_scene  # noqa: E402
from graph_timing import seconds_per_replay  # noqa: E402


def variants(sim):
    """Name -> a function that patches ``sim``'s solver for the variant and returns an undo."""
    solver = sim.solver
    search = solver.search

    def patch(*pairs):
        """pairs of (object, attribute, replacement): set on the instance; returns the undo."""
        for owner, attribute, replacement in pairs:
            setattr(owner, attribute, replacement)

        def undo():
            for owner, attribute, _ in pairs:
                owner.__dict__.pop(attribute, None)
        return undo

    def noop(*args, **kwargs):
        return None

    def stream_apart():
        saved = solver._mesh_stream
        solver._mesh_stream = None

        def undo():
            solver._mesh_stream = saved
        return undo

    never = wp.zeros(1, dtype=wp.int32, device=sim.model.device)

    def idle_rebuild_test(state, alarms):
        search.flag_moves(state)
        wp.capture_if(never, on_true=search.rebuild, state=state, alarms=alarms)

    table = {
        "whole": lambda: patch(),
        "no mesh stage": lambda: patch((solver, "eval_mesh_contacts", noop)),
        "no pair stage": lambda: patch((solver, "eval_pair_contacts", noop)),
        "no shares": lambda: patch((solver, "count_shares", lambda contacts: None)),
        "no rebuild test": lambda: patch((search, "update", noop)),
        "mesh after pairs": stream_apart,
        "pairs only": lambda: patch((solver, "eval_mesh_contacts", noop), (search, "update", noop)),
        "pairs only, idle rebuild test": lambda: patch((solver, "eval_mesh_contacts", noop),
                                                      (search, "update", idle_rebuild_test)),
        "mesh only": lambda: patch((solver, "eval_pair_contacts", noop), (search, "update", noop)),
        "integration only": lambda: patch((solver, "eval_mesh_contacts", noop), (solver, "eval_pair_contacts", noop),
                                          (search, "update", noop)),
    }
    if solver.mesh_rows is not None and solver.mesh_rows.evaluated_first:
        table["no row candidates"] = lambda: patch((solver.mesh_rows, "evaluate", noop))
    return table


def time_variant(sim, steps: int, replays: int, repeats: int) -> float:
    """Median wall time per step [s] of replays of a graph of ``steps`` steps."""
    return seconds_per_replay(sim.model.device,
                              lambda: sim.solver.steps(sim.state, sim.contacts_history, sim.dt, steps),
                              replays, repeats) / steps


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None)
    parser.add_argument("--feed-rate", type=float, default=400.0)
    parser.add_argument("--fill", type=float, default=1.0, help="simulated seconds before timing")
    parser.add_argument("--replays", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--only", nargs="*", default=None, help="variant names (default: all)")
    parser.add_argument("--json")
    args = parser.parse_args(argv)
    wp.init()
    from warpdem.simulation import GRAPH_STEPS

    sim = load_scene().build(device=args.device, feed_rate=args.feed_rate, duration_hint=args.fill + 1.0)
    sim.run(args.fill)
    active = int(sim.active().sum())
    table = variants(sim)
    names = [n for n in table if args.only is None or n in args.only]
    if "whole" in names:
        names = ["whole"] + [n for n in names if n != "whole"] + ["whole"]
    device = sim.model.device
    label = device.name if device.is_cuda else "CPU (1 thread)"
    print(f"trial transfer, device {label}: {active} particles after {args.fill:g} s, graph of {GRAPH_STEPS} steps, "
          f"{args.replays} replays x {args.repeats}")
    print(f"{'variant':>20} {'us/step':>9}")
    from warpdem.watchdog import LastGoodState

    filled = LastGoodState()
    filled.capture(sim)
    rows = []
    for name in names:
        filled.restore(sim)
        sim.solver.update_neighbors(sim.state)
        undo = table[name]()
        try:
            per_step = time_variant(sim, GRAPH_STEPS, args.replays, args.repeats)
        finally:
            undo()
        rows.append({"variant": name, "us_per_step": per_step * 1e6})
        print(f"{name:>20} {per_step * 1e6:>9.1f}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": label, "particles": active, "graph_steps": GRAPH_STEPS, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
