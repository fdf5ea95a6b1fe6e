"""Benchmark: the mesh-wall contact kernel alone, on a filled trial transfer scene.

Fills the trial transfer scene for ``--fill`` simulated seconds (saved as a checkpoint in
``--cache`` so later runs, e.g. of another kernel version, start from the same state), then
launches the mesh contact kernel ``--launches`` times on that state (it reads the state and
writes the next contact rows, so every launch does the same work; with a neighbour skin, the
scene's default, it reads the mesh candidate rows that loading the state built and walks no
static wall's BVH: ``--neighbor-skin 0`` times the walk every step) and prints the time per
launch (wall, and the launching thread's CPU time, which a busy machine disturbs less). ``--dump`` writes the kernel's outputs (rows, counts, forces) to an .npz for comparing
two kernel versions exactly (``--compare`` another dump). On the CPU (one thread per particle,
run serially) the time is the kernel's total work; on CUDA with ~400 threads it follows the
longest thread's chain.

    python benchmarks/bench_mesh_kernel.py --device cpu --fill 1.0 --feed-rate 400
    python benchmarks/bench_mesh_kernel.py --device cpu --fill 1.0 --dump new.npz --compare old.npz
    python benchmarks/bench_mesh_kernel.py --device cuda --fill 1.0 --neighbor-skin 0 --block-dims 32
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np
import warp as wp

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from profile_kernels import load_trial_scene  # noqa: E402

from warpdem.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402


def build(args):
    scene = load_trial_scene()
    skin = {} if args.neighbor_skin is None else {"neighbor_skin": args.neighbor_skin}

    def fresh():
        return scene.build(device=args.device, feed_rate=args.feed_rate, duration_hint=args.fill + 1.0, **skin)

    # the skin changes no result: runs with and without one share the cached state
    path = os.path.join(args.cache, f"trial_{args.feed_rate:g}_{args.fill:g}.h5")
    if not os.path.exists(path):
        filled = fresh()
        filled.run(args.fill)
        os.makedirs(args.cache, exist_ok=True)
        save_checkpoint(filled, path)
    # every run loads the cache, the one that wrote it too: the solver's velocity estimates (which
    # a checkpoint does not hold) are then the same in each, and so are --dump and --compare's outputs
    sim = fresh()
    load_checkpoint(sim, path)
    return sim


def launch(sim, kernel):
    """One launch of the step's mesh kernel (``kernel`` is the solver's own, so the argument is
    kept for the callers' symmetry); the mesh rows are rebuilt in place."""
    solver = sim.solver
    assert kernel is solver._mesh_kernel
    solver.eval_mesh_contacts(sim.state, sim.contacts_history,
                              (solver.velocity_estimates, solver.angular_velocity_estimates), sim.dt)


def time_launches(sim, kernel, launches: int, repeats: int) -> tuple[list[float], list[float]]:
    """Seconds per launch of ``kernel``, wall and this thread's CPU time, for each of ``repeats``
    runs of ``launches`` launches (synchronised around each run)."""
    device = sim.model.device
    wall, cpu = [], []
    for _ in range(repeats):
        wp.synchronize_device(device)
        t0, c0 = time.perf_counter(), time.thread_time()
        for _ in range(launches):
            launch(sim, kernel)
        wp.synchronize_device(device)
        wall.append((time.perf_counter() - t0) / launches)
        cpu.append((time.thread_time() - c0) / launches)
    return wall, cpu


def time_graph(sim, kernel, launches: int, repeats: int, stage=None) -> list[float]:
    """CUDA: seconds per launch of ``kernel`` (or of ``stage()``) replayed from a graph of
    ``launches`` launches (no Python launch cost: close to the kernel's device time)."""
    device = sim.model.device
    with wp.ScopedCapture(device=device) as capture:
        for _ in range(launches):
            if stage is None:
                launch(sim, kernel)
            else:
                stage()
    per_launch = []
    for _ in range(repeats):
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        wp.capture_launch(capture.graph)
        wp.synchronize_device(device)
        per_launch.append((time.perf_counter() - t0) / launches)
    return per_launch


def first_launch_outputs(sim) -> dict:
    """The outputs of one launch of the step's mesh kernel from zero forces and torques."""
    sim.state.forces.zero_()
    sim.state.torques.zero_()
    launch(sim, sim.solver._mesh_kernel)
    wp.synchronize_device(sim.model.device)
    out = outputs(sim)
    # on the CPU numpy() is a view; a kernel built apart (MESH_BESIDE_PAIRS) writes rows of its own
    apart = getattr(sim.solver, "mesh_apart", False)
    out["forces"] = (sim.solver.wall_forces if apart else sim.state.forces).numpy().copy()
    out["torques"] = (sim.solver.wall_torques if apart else sim.state.torques).numpy().copy()
    return out


def outputs(sim):
    contacts = sim.contacts_history
    out = {name: getattr(contacts, name).numpy().copy() for name in
           ("mesh_wall", "mesh_normal", "mesh_spring", "mesh_rolling", "mesh_overlap", "mesh_count")}
    count = out["mesh_count"]
    slots = np.arange(out["mesh_wall"].shape[1])[None, :] < count[:, None]
    for name in ("mesh_wall", "mesh_normal", "mesh_spring", "mesh_rolling", "mesh_overlap"):
        value = out[name]
        if value.size == 0:  # e.g. no rolling history rows without EPSD rolling
            continue
        out[name] = np.where(slots.reshape(slots.shape + (1,) * (value.ndim - 2)), value, 0)
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--feed-rate", type=float, default=400.0)
    parser.add_argument("--fill", type=float, default=1.0, help="simulated seconds before timing")
    parser.add_argument("--launches", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--cache", default=os.path.join(HERE, "..", ".bench_cache"))
    parser.add_argument("--block-dims", type=int, nargs="*", default=[],
                        help="CUDA: also time these threads per block (graph replay)")
    parser.add_argument("--neighbor-skin", type=float, default=None,
                        help="the scene's neighbor_skin [R_min] (default: the scene's; 0: the BVHs walked every launch)")
    parser.add_argument("--dump")
    parser.add_argument("--compare")
    parser.add_argument("--row-candidates-first", choices=("yes", "no"), default=None,
                        help="mesh row candidates computed in a launch of their own first, or in the mesh "
                             "kernel (warpdem.solver.ROW_CANDIDATES_FIRST; default: the device's choice)")
    args = parser.parse_args(argv)
    if args.row_candidates_first is not None:
        import warpdem.solver

        for kind in ("cpu", "cuda"):
            warpdem.solver.ROW_CANDIDATES_FIRST[kind] = args.row_candidates_first == "yes"
    wp.init()
    sim = build(args)
    kernel = sim.solver._mesh_kernel
    device = sim.model.device
    out = first_launch_outputs(sim)
    times, cpu_times = time_launches(sim, kernel, args.launches, args.repeats)
    # the launch's own cost (Python argument packing, the thread loop): every particle inactive
    saved = sim.model.particle_active.numpy().copy()
    sim.model.particle_active.zero_()
    base = time_launches(sim, kernel, args.launches, args.repeats)[1]
    sim.model.particle_active.assign(saved)
    active = int(sim.active().sum())
    contacts = int(out["mesh_count"].sum())
    rows = "mesh candidate rows" if sim.solver.mesh_rows is not None else "BVH walk every launch"
    print(f"device {device}, {active} particles, {contacts} mesh contacts, {rows}: mesh kernel "
          f"{statistics.median(times) * 1e6:.1f} us/launch wall (median of {args.repeats}, min {min(times) * 1e6:.1f}), "
          f"{statistics.median(cpu_times) * 1e6:.1f} us/launch thread CPU time (min {min(cpu_times) * 1e6:.1f}; "
          f"{statistics.median(base) * 1e6:.1f} of it with no particle active)")
    if device.is_cuda:
        import warpdem.solver as solver_module

        default_block = solver_module.MESH_BLOCK_DIM
        rows = []
        for block in [default_block] + [b for b in args.block_dims if b != default_block]:
            solver_module.MESH_BLOCK_DIM = block
            rows.append((block, "all active", statistics.median(time_graph(sim, kernel, args.launches, args.repeats))))
        solver_module.MESH_BLOCK_DIM = default_block
        # one thread's chain: only the particle with the most mesh contacts active
        one = int(np.argmax(out["mesh_count"]))
        sim.model.particle_active.zero_()
        wp.copy(sim.model.particle_active, wp.array(saved[one:one + 1], dtype=wp.int32, device=device), one, 0, 1)
        rows.append((default_block, f"only particle {one} ({int(out['mesh_count'][one])} contacts)",
                     statistics.median(time_graph(sim, kernel, args.launches, args.repeats))))
        sim.model.particle_active.zero_()
        rows.append((default_block, "none active", statistics.median(time_graph(sim, kernel, args.launches, args.repeats))))
        sim.model.particle_active.assign(saved)
        mesh_rows = sim.solver.mesh_rows
        if mesh_rows is not None:  # the candidate rows' rebuild (at every neighbour rebuild)
            rows.append((solver_module.MESH_BLOCK_DIM, "candidate rows' build",
                         statistics.median(time_graph(sim, kernel, args.launches, args.repeats,
                                                      lambda: mesh_rows.build(sim.state, sim.solver.alarms)))))
        print(f"{'block':>6} {'particles':<32} {'us/launch (graph)':>18}")
        for block, what, seconds in rows:
            print(f"{block:>6} {what:<32} {seconds * 1e6:>18.1f}")
    if args.dump:
        np.savez(args.dump, **out)
    if args.compare:
        ref = np.load(args.compare)
        worst = 0.0
        for name in out:
            same = np.array_equal(ref[name], out[name])
            diff = float(np.max(np.abs(ref[name].astype(float) - out[name].astype(float)))) if ref[name].size else 0.0
            worst = max(worst, diff)
            print(f"  {name}: {'identical' if same else f'max |difference| {diff:.3g}'}")
        print("outputs identical" if worst == 0.0 else f"outputs differ (max {worst:.3g})")


if __name__ == "__main__":
    main()
