"""Where one mesh-kernel thread's time goes, from the stage clocks of an instrumented copy
(see make_probe_copy.py; run inside the copy with WARPDEM_PROBE=1).

Fills the trial transfer scene for 1 s (bench_mesh_kernel.build, cached in /tmp/mesh_cache),
then launches the mesh kernel three times with only the particle with the most mesh contacts
active, and three times with all active, printing cycles per stage (one thread; or median and
maximum over the threads). DEV=cpu runs it on the CPU (the clocks then read the host's cycle counter).
"""
import argparse
import os
import sys

import numpy as np
import warp as wp
HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, HERE)
import bench_mesh_kernel as bmk  # noqa: E402

import warpdem.solver as solver_module  # noqa: E402

STAGES = ["rows in", "walls (collect)", "rows out", "forces", "books", "end"]
"""Differences of PROBE_CLOCKS columns 0..6 (see make_probe_copy.py)."""


def stage_cycles(particles: np.ndarray):
    """(cycles per stage (particles, 6), pass 1 cycles, pass 2 cycles) of the last launch."""
    clocks = solver_module.PROBE_CLOCKS.numpy()[particles]
    return np.diff(clocks[:, :7], axis=1), -clocks[:, 8], -clocks[:, 9]


EVAL_STAGES = ["candidates", "barrier", "rule 1 and kept list", "count"]
"""Differences of PROBE_EVAL_CLOCKS columns 0..4 (the row candidates' launch, see make_probe_copy.py)."""


def eval_cycles(sim, particles: np.ndarray):
    """Cycles per stage of the row candidates' launch, (lanes of ``particles`` whose row has
    entries, 4), or None where the launch does not run (``evaluated_first`` off)."""
    clocks = getattr(solver_module, "PROBE_EVAL_CLOCKS", None)
    rows = sim.solver.mesh_rows
    if clocks is None or rows is None or not rows.evaluated_first:
        return None
    lanes = solver_module.MESH_CANDIDATE_LANES
    counts = rows.count.numpy()[particles]
    particles = particles[counts > 0]
    index = (particles[:, None] * lanes + np.arange(lanes)[None, :]).ravel()
    return np.diff(clocks.numpy()[index, :5], axis=1)


def print_eval(label: str, d):
    if d is None or len(d) == 0:
        return
    total = d.sum(axis=1)
    stages = ", ".join(f"{name} {np.median(d[:, k]):.0f}/{d[:, k].max()}" for k, name in enumerate(EVAL_STAGES))
    print(f"  row candidates' launch, {label}: total median {np.median(total):.0f} max {total.max()} cycles "
          f"over {len(d)} lanes; per stage median/max: {stages}")


def launch_once(sim):
    if getattr(solver_module, "PROBE_EVAL_CLOCKS", None) is not None:
        solver_module.PROBE_EVAL_CLOCKS.zero_()
    solver_module.PROBE_CLOCKS.zero_()
    bmk.launch(sim, sim.solver._mesh_kernel)
    wp.synchronize_device(sim.model.device)


def print_warp(sim, slot: int, saved: np.ndarray, row_count: np.ndarray, mesh_count: np.ndarray):
    """Each thread of the warp (32 slots from a multiple of 32) that holds ``slot``: its row, whether
    it reads the row (within half the skin of the rows' build) or walks the BVHs, its contacts and
    its pass 1 and 2 cycles, which on CUDA include the waits for the warp's other threads."""
    clocks = solver_module.PROBE_CLOCKS.numpy()
    search = sim.solver.search
    x = sim.state.positions.numpy()
    v = sim.state.velocities.numpy()
    ref = search.reference_positions.numpy()
    limit = float(search.max_displacement_squared)
    first = slot - slot % 32
    print(f"  warp of slots {first}..{first + 31}: slot active row reads-row mesh total pass1 pass2")
    for s in range(first, min(first + 32, len(saved))):
        d_now = float(np.sum((x[s] - ref[s]) ** 2))
        d_prev = float(np.sum((x[s] - v[s] * sim.dt - ref[s]) ** 2))
        reads = row_count[s] >= 0 and d_now <= limit and d_prev <= limit
        total = int(clocks[s, 6] - clocks[s, 0]) if saved[s] else 0
        print(f"    {s} {saved[s]} {row_count[s]} {int(reads)} {mesh_count[s]} {total} {-clocks[s, 8]} {-clocks[s, 9]}")


def main():
    args = argparse.Namespace(device=os.environ.get("DEV", "cuda:0"), feed_rate=400.0, fill=1.0,
                              cache=os.environ.get("CACHE", "/tmp/mesh_cache"),
                              neighbor_skin=float(os.environ["SKIN"]) if "SKIN" in os.environ else None)
    wp.init()
    sim = bmk.build(args)
    out = bmk.first_launch_outputs(sim)
    active = sim.model.particle_active
    saved = active.numpy().copy()
    one = int(np.argmax(out["mesh_count"]))
    for label in (f"only particle {one}", "all active"):
        if label == "all active":
            active.assign(saved)
            particles = np.nonzero(saved)[0]
        else:
            active.zero_()
            wp.copy(active, wp.array(saved[one:one + 1], dtype=wp.int32, device=sim.model.device), one, 0, 1)
            particles = np.array([one])
        for rep in range(3):
            launch_once(sim)
            d, pass1, pass2 = stage_cycles(particles)
            total = d.sum(axis=1)
            print_eval(f"{label} launch {rep}", eval_cycles(sim, particles))
            if len(particles) == 1:
                stages = ", ".join(f"{name} {v}" for name, v in zip(STAGES, d[0]))
                print(f"{label} launch {rep}: total {total[0]} cycles; {stages}; pass1 {pass1[0]} pass2 {pass2[0]}")
            else:
                stages = ", ".join(f"{name} {np.median(d[:, k]):.0f}/{d[:, k].max()}" for k, name in enumerate(STAGES))
                print(f"{label} launch {rep}: total median {np.median(total):.0f} max {total.max()} cycles; "
                      f"per stage median/max: {stages}; pass1 {np.median(pass1):.0f}/{pass1.max()} "
                      f"pass2 {np.median(pass2):.0f}/{pass2.max()}")
                if rep == 2:  # the slowest threads, each with its row and contacts
                    rows = sim.solver.mesh_rows
                    row_count = rows.count.numpy() if rows is not None else np.full(len(saved), -1)
                    mesh_count = sim.contacts_history.mesh_count.numpy()
                    for t in np.argsort(-total)[:4]:
                        slot = particles[t]
                        stages = ", ".join(f"{name} {v}" for name, v in zip(STAGES, d[t]))
                        clocks = solver_module.PROBE_CLOCKS.numpy()[slot]
                        print(f"  slow thread: particle {slot}, row {row_count[slot]} entries, {mesh_count[slot]} "
                              f"mesh contacts, total {total[t]}; {stages}; pass1 {pass1[t]} (hit lists made "
                              f"{clocks[10]}, sorted {clocks[11]}) pass2 {pass2[t]}")
                    print_warp(sim, particles[np.argmax(total)], saved, row_count, mesh_count)
    active.assign(saved)
    print_build(sim)


def print_build(sim):
    """One build of the candidate rows from the present positions (as loading the state built
    them), with its clocks: the slowest threads' total, wall loop and closest points, and how many
    triangles their walks returned."""
    rows = sim.solver.mesh_rows
    if rows is None:
        return
    for rep in range(2):
        if getattr(solver_module, "PROBE_BUILD_CLOCKS", None) is not None:
            solver_module.PROBE_BUILD_CLOCKS.zero_()
        rows.build(sim.state, sim.solver.alarms)
        wp.synchronize_device(sim.model.device)
    clocks = solver_module.PROBE_BUILD_CLOCKS.numpy()
    active = np.nonzero(sim.model.particle_active.numpy())[0]
    total = clocks[active, 3] - clocks[active, 0]
    count = rows.count.numpy()
    print(f"candidate rows' build: total median {np.median(total):.0f} max {total.max()} cycles over {len(active)} "
          f"particles; walls loop median {np.median(clocks[active, 1]):.0f}, closest points median "
          f"{np.median(clocks[active, 2]):.0f}, triangles returned median {np.median(clocks[active, 4]):.0f} "
          f"max {clocks[active, 4].max()}")
    for t in np.argsort(-total)[:4]:
        s = active[t]
        print(f"  slow thread: particle {s}, total {total[t]}, walls loop {clocks[s, 1]}, closest points {clocks[s, 2]}, "
              f"triangles returned {clocks[s, 4]}, row {count[s]} entries")


if __name__ == "__main__":
    main()
