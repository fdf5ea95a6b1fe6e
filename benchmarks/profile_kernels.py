"""Profile one step: launches per step, time per kernel, and device memory per array.

Profiles the trial transfer scene (``--scene trial``), the dense settling block of
bench_settling.py (``--scene settling``, each of ``--dense`` counts with skins 0 and 0.4 R_min
unless ``--skin`` is given), or both (``--scene all``, the default). For each it

* counts what one step launches (kernels, memsets, copies), by wrapping Warp's entry points
  while the step runs eagerly;
* times each kernel: on CUDA with Warp's activity timing (``wp.timing_begin``, device time of
  every kernel, memset and memcpy of ``--steps`` eager steps); on the CPU, where launches are
  synchronous, with a wall clock around each launch; and the wall time per step replaying the
  simulation's long step graph;
* lists every device array the simulation holds (model, state, contact history, solver,
  neighbour search), its bytes and bytes per particle slot (``bench_settling.array_bytes``), and
  the watchdog's copy of the last good state (host memory);
* for the neighbour search, what one query visits (cells, list entries walked, neighbours).

    python benchmarks/profile_kernels.py --device cuda:0 --dense 1000000 --feed-rate 400 --fill 1.0
    python benchmarks/profile_kernels.py --device cpu --scene settling --dense 20000 --skin 0.4
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
import time
import warnings

import warp as wp

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import bench_settling  # noqa: E402
from bench_settling import array_bytes  # noqa: E402

import warpdem as wd  # noqa: E402
from warpdem.kernels.neighbors import (cell_bucket, cell_coordinate, coordinate_scale, insert_cells,  # noqa: E402
                                       query_half_width, within_reach)


def load_trial_scene():
    """scenes/trial_transfer.py as a module (the command line's scene loader)."""
    from warpdem.cli import load_scene

    return load_scene(os.path.join(HERE, "..", "scenes", "trial_transfer.py"))


def build_trial(args) -> wd.Simulation:
    sim = load_trial_scene().build(device=args.device, feed_rate=args.feed_rate, duration_hint=args.fill + 1.0)
    sim.run(args.fill)
    return sim


def build_settling(args, count: int, skin: float) -> wd.Simulation:
    sim = bench_settling.build(count, args.device, skin, rolling_friction=args.rolling_friction,
                               rolling_model=args.rolling_model, track_energy=not args.no_ledger)
    sim.step(args.settle_steps)
    return sim


# -- neighbour queries ---------------------------------------------------------------------------
@wp.kernel(enable_backward=False)
def _query_statistics(
    positions: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    active: wp.array(dtype=wp.int32),
    cell_head: wp.array(dtype=wp.int32),
    cell_next: wp.array(dtype=wp.int32),
    inv_cell: float,
    max_radius: float,
    skin: float,
    stats: wp.array2d(dtype=wp.int32),
):
    """Per active particle: cells visited, list entries walked, entries of the visited cell
    itself, neighbours found (the walk of kernels/neighbors.py, with its reach test, counted)."""
    i = wp.tid()
    if active[i] == 0:
        return
    xi = positions[i]
    ri = radius[i]
    scale = coordinate_scale(xi)
    q = query_half_width(ri, max_radius, skin, scale)
    lo = wp.vec3i(cell_coordinate((xi[0] - q) * inv_cell), cell_coordinate((xi[1] - q) * inv_cell),
                  cell_coordinate((xi[2] - q) * inv_cell))
    hi = wp.vec3i(cell_coordinate((xi[0] + q) * inv_cell), cell_coordinate((xi[1] + q) * inv_cell),
                  cell_coordinate((xi[2] + q) * inv_cell))
    cells = int(0)
    walked = int(0)
    own = int(0)
    found = int(0)
    mask = cell_head.shape[0] - 1
    for cz in range(lo[2], hi[2] + 1):
        for cy in range(lo[1], hi[1] + 1):
            for cx in range(lo[0], hi[0] + 1):
                cells += 1
                j = cell_head[cell_bucket(cx, cy, cz, mask)]
                while j >= 0:
                    walked += 1
                    xj = positions[j]
                    if (cell_coordinate(xj[0] * inv_cell) == cx and cell_coordinate(xj[1] * inv_cell) == cy
                            and cell_coordinate(xj[2] * inv_cell) == cz):
                        own += 1
                        if j != i and within_reach(xj - xi, ri + radius[j] + skin, scale):
                            found += 1
                    j = cell_next[j]
    stats[i, 0] = cells
    stats[i, 1] = walked
    stats[i, 2] = own
    stats[i, 3] = found


def query_statistics(sim: wd.Simulation) -> dict[str, tuple[float, int]]:
    """(mean, max) over active particles of what one neighbour query visits (rebuilds the rows)."""
    search, m = sim.solver.search, sim.model
    sim.solver.update_neighbors(sim.state)
    stats = wp.zeros((m.particle_count, 4), dtype=wp.int32, device=m.device)
    wp.launch(insert_cells, dim=m.particle_count, device=m.device, inputs=[  # the buckets are empty between builds
        sim.state.positions, m.particle_active, 1.0 / search.cell_size, search.cell_head, search.cell_next,
        search.reference_positions, search.rebuild_flag])
    wp.launch(_query_statistics, dim=m.particle_count, device=m.device, inputs=[
        sim.state.positions, m.particle_radius, m.particle_active, search.cell_head, search.cell_next,
        1.0 / search.cell_size, m.max_radius, search.skin, stats])
    search.clear()
    rows = stats.numpy()[sim.active()]
    names = ["cells visited", "entries walked", "entries in their own cell", "neighbours"]
    return {name: (float(rows[:, k].mean()), int(rows[:, k].max())) for k, name in enumerate(names)}


# -- launches ----------------------------------------------------------------------------------
class LaunchRecorder:
    """Wraps wp.launch, wp.copy, array.fill_ and array.zero_ while active; on the CPU also
    times each launch (CPU launches run synchronously)."""

    def __init__(self, time_launches: bool):
        self.time_launches = time_launches
        self.events = []  # (kind, name, seconds or None)

    def __enter__(self):
        self._launch, self._copy = wp.launch, wp.copy
        self._fill, self._zero = wp.array.fill_, wp.array.zero_
        recorder = self

        def launch(kernel, *args, **kwargs):
            t0 = time.perf_counter()
            out = recorder._launch(kernel, *args, **kwargs)
            recorder.events.append(("kernel", kernel.key, time.perf_counter() - t0 if recorder.time_launches else None))
            return out

        def copy(*args, **kwargs):
            recorder.events.append(("copy", "wp.copy", None))
            return recorder._copy(*args, **kwargs)

        def fill(self, *args, **kwargs):
            recorder.events.append(("memset", "array.fill_", None))
            return recorder._fill(self, *args, **kwargs)

        def zero(self, *args, **kwargs):
            recorder.events.append(("memset", "array.zero_", None))
            return recorder._zero(self, *args, **kwargs)

        wp.launch, wp.copy = launch, copy
        wp.array.fill_, wp.array.zero_ = fill, zero
        return self

    def __exit__(self, *exc):
        wp.launch, wp.copy = self._launch, self._copy
        wp.array.fill_, wp.array.zero_ = self._fill, self._zero


def eager_steps(sim: wd.Simulation, steps: int):
    for _ in range(steps):
        sim.solver.step(sim.state, sim.contacts_history, sim.dt)


def graph_wall_time(sim: wd.Simulation, replays: int) -> float:
    """Wall seconds per step replaying the simulation's long step graph."""
    from warpdem.simulation import GRAPH_STEPS

    graph = sim._graph(GRAPH_STEPS)
    wp.capture_launch(graph)
    wp.synchronize_device(sim.model.device)
    t0 = time.perf_counter()
    for _ in range(replays):
        wp.capture_launch(graph)
    wp.synchronize_device(sim.model.device)
    return (time.perf_counter() - t0) / (replays * GRAPH_STEPS)


def report(sim: wd.Simulation, title: str, steps: int):
    device = sim.model.device
    n = sim.model.particle_count
    live = int(sim.active().sum())
    name = device.name if device.is_cuda else "CPU (1 thread)"
    search = sim.solver.search
    print(f"\n== {title}, device {name}: {live} particles in {n} slots, skin "
          f"{search.skin / sim.model.min_radius:g} R_min, cell {search.cell_size:.4g} m, "
          f"{search.cell_head.shape[0]} buckets")
    print("one neighbour query, mean (max) per active particle: " + ", ".join(
        f"{key} {mean:.1f} ({peak})" for key, (mean, peak) in query_statistics(sim).items()))

    eager_steps(sim, 2)  # compile everything a step launches
    wp.synchronize_device(device)
    with LaunchRecorder(time_launches=not device.is_cuda) as one:
        eager_steps(sim, 1)
    kinds = collections.Counter(kind for kind, _, _ in one.events)
    print(f"launches in one step: {len(one.events)} ({', '.join(f'{v} {k}' for k, v in kinds.items())}): "
          + ", ".join(key for _, key, _ in one.events))

    per_kernel = collections.defaultdict(list)
    if device.is_cuda:
        wp.synchronize_device(device)
        wp.timing_begin(cuda_filter=wp.TIMING_ALL)
        eager_steps(sim, steps)
        wp.synchronize_device(device)
        for r in wp.timing_end():
            per_kernel[r.name].append(r.elapsed * 1e-3)  # ms -> s
        source = "device time (CUDA activity timing)"
    else:
        with LaunchRecorder(time_launches=True) as rec:
            eager_steps(sim, steps)
        for _, key, seconds in rec.events:
            if seconds is not None:
                per_kernel[key].append(seconds)
        source = "wall time per launch (synchronous CPU launches)"
    total = sum(sum(v) for v in per_kernel.values()) / steps
    wall = graph_wall_time(sim, max(1, 2000 // (16 * max(1, n // 1000))))
    print(f"per step over {steps} eager steps, {source}: {total * 1e6:.1f} us; "
          f"replaying the step graph: {wall * 1e6:.1f} wall us/step")
    print(f"{'kernel':>60} {'calls/step':>10} {'us/step':>9}")
    for key, v in sorted(per_kernel.items(), key=lambda kv: -sum(kv[1])):
        print(f"{key[:60]:>60} {len(v) / steps:>10.2f} {sum(v) / steps * 1e6:>9.1f}")

    rows = array_bytes(sim)
    total_bytes = sum(b for _, b, _ in rows)
    print(f"device memory: {total_bytes / 2**20:.1f} MiB, {total_bytes / n:.1f} bytes per particle slot")
    print(f"{'array':>50} {'shape':>16} {'MiB':>9} {'B/slot':>8}")
    for array_name, b, shape in rows[:40]:
        if b / n >= 1.0:
            print(f"{array_name[:50]:>50} {str(shape):>16} {b / 2**20:>9.2f} {b / n:>8.1f}")
    groups = collections.defaultdict(int)
    for array_name, b, _ in rows:
        groups[array_name.split(".")[0].split("[")[0]] += b
    print("by owner: " + ", ".join(f"{k} {v / n:.1f} B/slot" for k, v in sorted(groups.items(), key=lambda kv: -kv[1])))
    host = sum(b for _, b, _ in array_bytes(sim, host_copies=True))
    print(f"watchdog's last good state (host memory{', pinned' if device.is_cuda else ''}): {host / n:.1f} bytes per slot")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--scene", choices=["all", "trial", "settling"], default="all")
    parser.add_argument("--dense", type=int, nargs="*", default=[1000000], help="settling: sphere counts")
    parser.add_argument("--skin", type=float, default=None,
                        help="settling: neighbour skin [R_min] (default: 0 and 0.4)")
    parser.add_argument("--settle-steps", type=int, default=20, help="settling: steps run before profiling")
    parser.add_argument("--rolling-friction", type=float, default=0.05,
                        help="settling: mu_r (0 compiles rolling friction out)")
    parser.add_argument("--no-ledger", action="store_true", help="settling: energy ledger off")
    parser.add_argument("--rolling-model", choices=("epsd", "constant"), default="epsd",
                        help="settling: the rolling-resistance law (with --rolling-friction above 0)")
    parser.add_argument("--feed-rate", type=float, default=400.0, help="trial: particles/s")
    parser.add_argument("--fill", type=float, default=1.0, help="trial: simulated seconds before profiling")
    parser.add_argument("--steps", type=int, default=20, help="eager steps profiled")
    args = parser.parse_args(argv)
    wp.init()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if args.scene in ("all", "trial"):
            report(build_trial(args), f"trial transfer, {args.feed_rate:g} particles/s", args.steps)
        if args.scene in ("all", "settling"):
            for count in args.dense:
                for skin in ([args.skin] if args.skin is not None else [0.0, 0.4]):
                    sim = build_settling(args, count, skin)
                    report(sim, f"dense block, {count} spheres", args.steps)
                    del sim


if __name__ == "__main__":
    main()
