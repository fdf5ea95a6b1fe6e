"""Profile: CUDA time of every kernel and memory copy in a step, for the trial transfer scene and
the dense settling block (Warp's activity timing, eager launches, no graph).

Prints, per scene, each kernel's launches and device microseconds per step, sorted by time, and
the device memory the simulation holds per sphere (bytes).

    python benchmarks/profile_kernels.py --device cuda:0 --dense 1000000 --feed-rate 400 --fill 1.0
"""

from __future__ import annotations

import argparse
import collections
import os
import sys

import warp as wp

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)


def profile(step, steps: int, device) -> list[tuple[str, int, float]]:
    """[(kernel name, launches per step, device µs per step)], largest first."""
    step()  # compile and warm up
    wp.synchronize_device(device)
    wp.timing_begin(cuda_filter=wp.TIMING_ALL)
    for _ in range(steps):
        step()
    results = wp.timing_end()
    launches = collections.Counter()
    elapsed = collections.Counter()
    for r in results:
        launches[r.name] += 1
        elapsed[r.name] += r.elapsed  # ms
    rows = [(name, launches[name] / steps, 1e3 * elapsed[name] / steps) for name in elapsed]
    return sorted(rows, key=lambda row: -row[2])


def print_rows(title: str, rows, wall_us: float | None = None):
    total = sum(r[2] for r in rows)
    print(f"\n{title}: {sum(r[1] for r in rows):.0f} launches/step, {total:.1f} device µs/step"
          + (f", {wall_us:.1f} wall µs/step (graph)" if wall_us else ""))
    for name, count, us in rows:
        print(f"  {us:9.2f} µs  {count:5.1f}x  {name[:90]}")


def array_bytes(*roots) -> int:
    """Bytes of every distinct Warp array reachable from ``roots`` through attributes, dicts,
    lists and tuples (the simulation's device memory, hash grid excluded)."""
    seen_objects, seen_arrays, total = set(), set(), 0
    stack = list(roots)
    while stack:
        obj = stack.pop()
        if id(obj) in seen_objects or obj is None or isinstance(obj, (int, float, str, bytes, bool)):
            continue
        seen_objects.add(id(obj))
        if isinstance(obj, wp.array):
            if obj.ptr is not None and obj.ptr not in seen_arrays:
                seen_arrays.add(obj.ptr)
                total += obj.capacity if obj.capacity else obj.size * wp.types.type_size_in_bytes(obj.dtype)
            continue
        if isinstance(obj, dict):
            stack.extend(obj.values())
        elif isinstance(obj, (list, tuple)):
            stack.extend(obj)
        elif hasattr(obj, "__dict__") and type(obj).__module__.startswith(("warpdem", "kernels")):
            stack.extend(vars(obj).values())
    return total


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--dense", type=int, nargs="*", default=[1000000])
    parser.add_argument("--feed-rate", type=float, default=400.0)
    parser.add_argument("--fill", type=float, default=1.0)
    parser.add_argument("--steps", type=int, default=20)
    args = parser.parse_args(argv)
    wp.init()
    device = wp.get_device(args.device)
    import time

    import bench_settling
    import bench_trial_transfer

    scene = bench_trial_transfer.load_scene()
    sim = scene.build(device=args.device, feed_rate=args.feed_rate, duration_hint=args.fill + 1.0)
    sim.run(args.fill)
    n = int(sim.active().sum())
    rows = profile(lambda: sim.solver.step(sim.state, sim.contacts_history, sim.dt), args.steps, device)
    graph = sim._graph()
    wp.synchronize_device(device)
    t0 = time.perf_counter()
    for _ in range(500):
        wp.capture_launch(graph)
    wp.synchronize_device(device)
    print_rows(f"trial transfer, {n} particles, {device.name}", rows, (time.perf_counter() - t0) / 1000 * 1e6)
    for count in args.dense:
        for skin in (0.0, 0.4):
            sim = bench_settling.build(count, args.device, skin=skin)
            sim.step(20)
            held = array_bytes(sim.model, sim.state, sim.contacts_history, sim.solver)
            rows = profile(lambda: sim.solver.step(sim.state, sim.contacts_history, sim.dt), args.steps, device)
            print_rows(f"dense block, {count} spheres, skin {skin} R_min, {device.name}, "
                       f"{held / count:.0f} bytes/sphere held", rows)
            del sim


if __name__ == "__main__":
    main()
