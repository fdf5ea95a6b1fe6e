"""Benchmark: the neighbour rows from Warp's hash grid (the search before issue 8) against the
hashed cell list of warpdem.kernels.neighbors, on the same positions and the same device.

Two layouts: the dense block of bench_settling.py (a slightly compressed cubic packing, cell =
2 R), and a sparse "belt" (particles strewn along a 2 m line inside a 4 m x 5.5 m x 2.7 m
domain, half of the slots inactive and parked far away, as in the trial transfer scene). Each
method's rows are checked equal before timing. Prints device, N, layout, microseconds per
rebuild (median of ``--repeats``, each closed by a device synchronisation) for: Warp's grid
(build + rows kernel), the cell list as a standalone rebuild (insert, rows, clear), and the
rows kernel alone (what a step without a skin launches: the drift inserts, the kick clears).

    python benchmarks/bench_neighbors.py --device cuda --sizes 1000 100000 1000000
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

import numpy as np
import warp as wp

import warpdem as wd
from warpdem.kernels.alarms import ALARM_COUNT
from warpdem.kernels.insertion import PARK_OFFSET
from warpdem.solver import NeighborSearch

RADIUS = 0.005  # [m]


@wp.kernel(enable_backward=False)
def hash_grid_rows(
    grid: wp.uint64,
    positions: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    active: wp.array(dtype=wp.int32),
    max_radius: float,
    neighbors: wp.array2d(dtype=wp.int32),
    neighbor_count: wp.array(dtype=wp.int32),
):
    """The rows kernel of warpdem before issue 8 (Warp's hash-grid query), without clumps or skin."""
    tid = wp.tid()
    i = wp.hash_grid_point_id(grid, tid)
    if active[i] == 0:
        neighbor_count[i] = 0
        return
    xi = positions[i]
    ri = radius[i]
    capacity = neighbors.shape[1]
    count = int(0)
    query = wp.hash_grid_query(grid, xi, ri + max_radius)
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if j != i and active[j] != 0:
            reach = ri + radius[j]
            d = positions[j] - xi
            if wp.dot(d, d) < reach * reach:
                if count < capacity:
                    neighbors[i, count] = j
                count += 1
    neighbor_count[i] = wp.min(count, capacity)


def layout(kind: str, count: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Centres [m] (count, 3) and active flags of the ``dense`` block or the sparse ``belt``."""
    if kind == "dense":
        side = max(1, int(round((count / 2.0) ** (1.0 / 3.0))))
        idx = np.arange(count)
        x = np.stack([idx % side, (idx // side) % side, idx // side**2], axis=1) * (1.998 * RADIUS) + RADIUS
        return x + rng.uniform(-5e-4, 5e-4, x.shape) * RADIUS, np.ones(count, dtype=bool)
    live = np.arange(count) % 2 == 0
    x = np.empty((count, 3))
    n = int(live.sum())
    x[live] = np.stack([rng.uniform(-2.0, 0.5, n), rng.uniform(-0.1, 0.1, n), rng.uniform(1.5, 1.55, n)], axis=1)
    slots = np.flatnonzero(~live)
    x[~live] = PARK_OFFSET + 4.0 * RADIUS * np.stack([slots % 64, (slots // 64) % 64, slots // 4096], axis=1)
    return x, live


def median_time(fn, device, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        fn()
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 20000])
    parser.add_argument("--layouts", nargs="+", default=["dense", "belt"], choices=["dense", "belt"])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--capacity", type=int, default=16)
    args = parser.parse_args(argv)
    wp.init()
    device = wp.get_device(args.device)
    name = device.name if device.is_cuda else "CPU (1 thread)"
    print(f"neighbour rows, device {name}, warp {wp.__version__}, cell 2 R = {2 * RADIUS:g} m")
    print(f"{'N':>9} {'layout':>6} {'live':>9} {'hash grid us':>13} {'cell list us':>13} {'rows only us':>13}")
    rng = np.random.default_rng(1)
    for count in args.sizes:
        for kind in args.layouts:
            x, live = layout(kind, count, rng)
            scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
            scene.add_spheres(x, RADIUS, wd.Material(density=2500.0, shear_modulus=1e8, poisson_ratio=0.25))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                model, state = scene.finalize(device=device)
            model.particle_active.assign(live.astype(np.int32))
            alarms = wp.zeros(ALARM_COUNT, dtype=wp.int32, device=device)
            search = NeighborSearch(model, cell_size=2.0 * RADIUS, capacity=args.capacity)
            dim = int(min(256, max(8, round((2.0 * count) ** (1.0 / 3.0)))))
            grid = wp.HashGrid(dim, dim, dim, device=device)
            grid.reserve(count)
            rows = wp.zeros((count, args.capacity), dtype=wp.int32, device=device)
            counts = wp.zeros(count, dtype=wp.int32, device=device)

            def by_grid():
                grid.build(state.positions, 2.0 * RADIUS)
                wp.launch(hash_grid_rows, dim=count, device=device, inputs=[
                    grid.id, state.positions, model.particle_radius, model.particle_active, RADIUS, rows, counts])

            def by_cell_list():
                search.rebuild(state, alarms)

            inserted = {"done": False}

            def rows_only():
                if not inserted["done"]:  # fill the cell list once; the rows kernel does not change it
                    wp.launch(wd.solver.insert_cells, dim=count, device=device, inputs=[
                        state.positions, model.particle_active, 1.0 / search.cell_size, search.cell_head,
                        search.cell_next, search.reference_positions, search.rebuild_flag])
                    inserted["done"] = True
                search.list_inserted(state, alarms)

            by_grid()
            by_cell_list()
            a_rows, a_counts = rows.numpy(), counts.numpy()
            b_rows, b_counts = search.neighbors.numpy(), search.row_counts()
            assert np.array_equal(a_counts, b_counts), "the two searches disagree"
            assert all(sorted(a_rows[i, :c]) == b_rows[i, :c].tolist() for i, c in enumerate(a_counts))
            t_grid = median_time(by_grid, device, args.repeats)
            t_list = median_time(by_cell_list, device, args.repeats)
            t_rows = median_time(rows_only, device, args.repeats)
            search.clear()
            print(f"{count:>9} {kind:>6} {int(live.sum()):>9} {t_grid * 1e6:>13.1f} {t_list * 1e6:>13.1f} "
                  f"{t_rows * 1e6:>13.1f}", flush=True)


if __name__ == "__main__":
    main()
