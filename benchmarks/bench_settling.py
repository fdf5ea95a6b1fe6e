"""Benchmark: a dense block of spheres settling in a box (Hertz-Mindlin, tangential history,
rolling friction). The block starts as a slightly compressed simple-cubic packing, so every
sphere has about 6 contacts from the first step (the dense case of issue 8); its contact rows
hold MAX_CONTACTS = 8 columns (the overflow alarm guards).

Prints one table row per particle count: device, N, steps, particle-steps per second, mean
particle-particle contacts per particle, device bytes per sphere (the arrays the simulation
holds; on CUDA also the memory pool's high-water mark, which includes the transient arrays of
the initial contact report), and the median time of each stage of the step (each stage timed
separately with device synchronisation, neighbours as the stage would run alone: insert, rows,
clear). The throughput column times the whole step as a simulation runs it (on CUDA: replaying
the captured graph). Warp's own DEM example (warp/examples/core/example_dem.py, 65,536 spheres,
linear spring, no tangential history, grid rebuilt once per 64 substeps) runs on the same device
in the same process as the baseline.

    python benchmarks/bench_settling.py --device cuda --sizes 1000 10000 100000 1000000
    python benchmarks/bench_settling.py --device cuda --scaling --skins 0.4 --max-bytes 75e9 \
        --settle-steps 50 --steps 50 --repeats 3 --stage-steps 5 --no-baseline

``--scaling`` runs N = 1e4, 1e5, ... 1e8; a size whose arrays would exceed ``--max-bytes`` (from
the bytes per sphere of the size before) is skipped, and an allocation failure ends the table
with a row that says so.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import math
import platform
import statistics
import subprocess
import sys
import time
import warnings

import numpy as np
import warp as wp

import warpdem as wd

RADIUS = 0.005  # [m]
SPACING = 1.998 * RADIUS  # initial lattice spacing [m]: 0.1 % overlap per contact
MAX_CONTACTS = 8
"""Contact row columns (particles and planes). The block is a simple-cubic lattice: measured at
most 6 contacts per sphere, planes included (8,000 spheres over 3,000 steps); 2 spare columns,
and the overflow alarm stops a run that needs more (CapacityError naming
max_contacts_per_particle). Without a skin the neighbour rows take as many columns."""


def build(count: int, device: str, skin: float = 0.0, *, rolling_friction: float = 0.05,
          rolling_model: str = "epsd", track_energy: bool = True,
          max_contacts: int | None = MAX_CONTACTS, shuffle: bool = False,
          sphere_orientations: bool = True) -> wd.Simulation:
    """A block of ``count`` spheres on a jittered lattice above the floor of a box; ``rolling_friction``
    mu_r [-] (0: no rolling friction compiled in), ``rolling_model`` "epsd" or "constant",
    ``track_energy`` False drops the loss ledger, ``max_contacts`` columns of the contact rows
    (None: the library's default, 8 for equal spheres, growing on overflow); ``shuffle``: the spheres
    in a random slot order (as after a flow has mixed them), not the lattice's, which keeps
    neighbours in nearby slots; ``sphere_orientations`` False: the spheres' orientations are not
    integrated (``Simulation(sphere_orientations=False)``)."""
    rock = wd.Material(density=2500.0, shear_modulus=1.0e8, poisson_ratio=0.25, restitution=0.5,
                       static_friction=0.5, rolling_friction=rolling_friction)
    side = max(1, int(round((count / 2.0) ** (1.0 / 3.0))))  # footprint side; the block is ~2x taller
    layers = math.ceil(count / side**2)
    rng = np.random.default_rng(1)
    idx = np.arange(count)
    centers = np.stack([idx % side, (idx // side) % side, idx // side**2], axis=1) * SPACING
    centers = centers + RADIUS + rng.uniform(-5e-4, 5e-4, centers.shape) * RADIUS
    if shuffle:
        centers = centers[np.random.default_rng(2).permutation(count)]
    scene = wd.Scene()
    width = side * SPACING + 0.5 * RADIUS
    scene.add_box((0.0, 0.0, 0.0), (width, width, layers * SPACING * 3.0), rock)
    scene.add_spheres(centers, RADIUS, rock)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return wd.Simulation(scene, contact_model=wd.HertzMindlin(rolling_model=rolling_model),
                             rayleigh_fraction=0.2, device=device, neighbor_skin=skin, track_energy=track_energy,
                             max_contacts_per_particle=max_contacts, sphere_orientations=sphere_orientations)


def _arrays_in(value, name, seen, depth=0):
    """(name, array) for every wp.array reachable from ``value`` through attributes, lists, dicts."""
    if isinstance(value, wp.array):
        yield name, value
        return
    if depth > 4 or id(value) in seen or isinstance(value, (str, bytes, int, float, np.ndarray)):
        return
    seen.add(id(value))
    if isinstance(value, (list, tuple)):
        for k, item in enumerate(value):
            yield from _arrays_in(item, f"{name}[{k}]", seen, depth + 1)
    elif isinstance(value, dict):
        for key, item in value.items():
            yield from _arrays_in(item, f"{name}[{key!r}]", seen, depth + 1)
    elif dataclasses.is_dataclass(value) or hasattr(value, "__dict__"):
        for key, item in (vars(value) if hasattr(value, "__dict__") else {}).items():
            if key in ("model", "simulation", "sim", "solver", "last_good") and depth > 0:
                continue  # back-references, and the watchdog's copy (host memory): see the roots
            yield from _arrays_in(item, f"{name}.{key}", seen, depth + 1)


def array_bytes(sim: wd.Simulation, *, host_copies: bool = False) -> list[tuple[str, int, tuple]]:
    """(name, bytes, shape) of every distinct array ``sim`` holds on its device, largest first;
    with ``host_copies``, instead the watchdog's copy of the last good state (in device memory
    where it fits, else in pinned host memory: ``sim.last_good.on_device``)."""
    roots = {"model": sim.model, "state": sim.state, "contacts": sim.contacts_history, "solver": sim.solver,
             "factories": sim.factories, "relaxation": sim.relaxation}
    if host_copies:
        roots = {"last_good": sim.last_good}
    seen, pointers, rows = set(), set(), []
    for root, value in roots.items():
        for name, array in _arrays_in(value, root, seen):
            if (not host_copies and array.device != sim.model.device) or array.ptr is None or array.ptr in pointers:
                continue
            pointers.add(array.ptr)
            rows.append((name, int(array.capacity), tuple(array.shape)))
    return sorted(rows, key=lambda r: -r[1])


def time_stages(sim: wd.Simulation, steps: int) -> dict[str, float]:
    """Median seconds per step of each stage, each closed by a device synchronisation."""
    s, state, contacts, dt = sim.solver, sim.state, sim.contacts_history, sim.dt
    stages = {
        "kick_drift": lambda: s.integrate_kick_drift(state, dt),
        "neighbors": lambda: s.search.update(state, s.alarms),
        "contacts": lambda: s.eval_contact_forces(state, contacts, dt),
        "kick": lambda: s.integrate_kick(state, dt),
    }
    samples = {name: [] for name in stages}
    for _ in range(steps):
        for name, stage in stages.items():
            wp.synchronize_device(sim.model.device)
            t0 = time.perf_counter()
            stage()
            wp.synchronize_device(sim.model.device)
            samples[name].append(time.perf_counter() - t0)
    return {name: statistics.median(v) for name, v in samples.items()}


def time_steps(sim: wd.Simulation, steps: int, repeats: int) -> float:
    """Median seconds per step of ``sim.step(steps)``."""
    per_step = []
    for _ in range(repeats):
        wp.synchronize_device(sim.model.device)
        t0 = time.perf_counter()
        sim.step(steps)  # reads the watchdog flags once at the end (one sync)
        wp.synchronize_device(sim.model.device)
        per_step.append((time.perf_counter() - t0) / steps)
    return statistics.median(per_step)


def warp_example_baseline(device: str, frames: int) -> dict:
    """Warp's example_dem on the same device: particle-steps/s over ``frames`` frames of 64 substeps."""
    from warp.examples.core.example_dem import Example

    with wp.ScopedDevice(device):
        example = Example(stage_path=None)
        example.step()  # compile and warm up
        wp.synchronize_device()
        times = []
        for _ in range(frames):
            t0 = time.perf_counter()
            example.step()
            wp.synchronize_device()
            times.append(time.perf_counter() - t0)
    n = len(example.x)
    per_frame = statistics.median(times)
    return {"N": n, "substeps_per_frame": example.sim_substeps, "seconds_per_frame": per_frame,
            "particle_steps_per_s": n * example.sim_substeps / per_frame}


def mean_contacts(sim: wd.Simulation) -> float:
    """Particle-particle contacts per particle (each pair counted from both sides), from the
    contact rows (no report arrays: they would not fit beside 1e8 spheres); the rows list plane
    contacts after the particles, as partners >= particle_count."""
    h = sim.contacts_history
    n = sim.model.particle_count
    other, count = h.other.numpy(), h.count.numpy()
    listed = np.arange(other.shape[1])[None, :] < count[:, None]
    return float(np.count_nonzero(listed & (other < n)) / n)


def device_name(device: str) -> str:
    d = wp.get_device(device)
    if d.is_cuda:
        return d.name
    return f"CPU ({platform.processor() or platform.machine()}, 1 thread)"


def run_size(count: int, device: str, skin: float, args) -> dict:
    """Build, settle and time one block of ``count`` spheres; the row of the table."""
    d = wp.get_device(device)
    pool = d.is_cuda and wp.is_mempool_enabled(d)
    if pool:
        wp.synchronize_device(d)
        base = wp.get_mempool_used_mem_current(d)
    started = time.perf_counter()
    sim = build(count, device, skin, shuffle=args.shuffle)
    built = time.perf_counter() - started
    sim.step(args.settle_steps)
    if args.sort:
        sim.sort_particles()  # by cell (warpdem.reorder), after the settling, before the timing
        sim.step(2)  # the graphs captured again
    per_step = time_steps(sim, args.steps, args.repeats)
    stages = time_stages(sim, args.stage_steps)
    held = sum(b for _, b, _ in array_bytes(sim))
    snapshot = sum(b for _, b, _ in array_bytes(sim, host_copies=True))
    peak = (wp.get_mempool_used_mem_high(d) - base) / count if pool else None
    row = {"device": device_name(device), "N": count, "skin": skin, "steps": args.steps * args.repeats,
           "particle_steps_per_s": count / per_step, "seconds_per_step": per_step,
           "contacts_per_particle": mean_contacts(sim), "bytes_per_sphere": held / count,
           "peak_bytes_per_sphere": peak, "stages_s": stages, "build_s": built,
           "snapshot_bytes_per_sphere": snapshot / count, "snapshot_on_device": bool(sim.last_good.on_device)}
    del sim
    return row


def print_row(r: dict, stage_names: list[str]):
    if "skipped" in r:
        print(f"{r['N']:>10} {r['skin']:>5.2f} skipped: {r['skipped']}", flush=True)
        return
    peak = f"{r['peak_bytes_per_sphere']:>10.0f}" if r["peak_bytes_per_sphere"] else f"{'-':>10}"
    print(f"{r['N']:>10} {r['skin']:>5.2f} {r['steps']:>6} {r['particle_steps_per_s']:>10.3g} "
          f"{r['seconds_per_step'] * 1e6:>9.1f} {r['contacts_per_particle']:>6.2f} {r['bytes_per_sphere']:>6.0f} "
          f"{peak} | " + " ".join(f"{r['stages_s'][name] * 1e6:>14.1f}" for name in stage_names)
          + f" | built in {r['build_s']:.1f} s | last good state {r['snapshot_bytes_per_sphere']:.0f} B/sph "
          + ("on the device" if r["snapshot_on_device"] else "in host memory"), flush=True)


def set_contact_cuda_options(args) -> None:
    """``--max-registers`` and ``--smem-spilling`` into ``warpdem.solver.CONTACT_CUDA_OPTIONS``."""
    import warpdem.solver

    options = {}
    if args.max_registers is not None:
        options["cuda_max_registers"] = args.max_registers
    if args.smem_spilling:
        options.update(enable_cuda_smem_spilling=True, launch_bounds=256)
    warpdem.solver.CONTACT_CUDA_OPTIONS = options


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None, help="cpu, cuda, cuda:N (default: Warp's default)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000])
    parser.add_argument("--skins", type=float, nargs="+", default=[0.0],
                        help="neighbour skins in R_min to compare (0: rows rebuilt every step)")
    parser.add_argument("--settle-steps", type=int, default=500, help="steps run before timing")
    parser.add_argument("--steps", type=int, default=200, help="steps per timed repeat")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--stage-steps", type=int, default=20)
    parser.add_argument("--baseline-frames", type=int, default=5)
    parser.add_argument("--no-baseline", action="store_true")
    parser.add_argument("--json", help="write the results to this file")
    parser.add_argument("--scaling", action="store_true", help="N = 1e4, 1e5, ... 1e8 (instead of --sizes)")
    parser.add_argument("--max-bytes", type=float, default=None,
                        help="skip sizes whose arrays would exceed this many bytes (from the size before)")
    parser.add_argument("--block-dim", type=int, default=None,
                        help="threads per block of the per-particle launches other than the mesh kernel "
                             "(warpdem.solver.PARTICLE_BLOCK_DIM)")
    parser.add_argument("--max-registers", type=int, default=None,
                        help="CUDA: cap the contact kernel's registers a thread (warpdem.solver.CONTACT_CUDA_OPTIONS)")
    parser.add_argument("--smem-spilling", action="store_true",
                        help="CUDA: the contact kernel spills registers to shared memory (launch bounds 256)")
    parser.add_argument("--snapshot-host", action="store_true",
                        help="keep the watchdog's last good state in host memory (warpdem.watchdog."
                             "SNAPSHOT_FREE_FRACTION = 0), for an A/B of where it is kept")
    parser.add_argument("--shuffle", action="store_true",
                        help="spheres in a random slot order (as a mixed flow leaves them), not the lattice's")
    parser.add_argument("--sort", action="store_true",
                        help="sort the particles' slots by cell once before the timing (with --shuffle: what the "
                             "sort wins back)")
    parser.add_argument("--no-plane-masks", action="store_true",
                        help="every sphere tests every plane (warpdem.solver.PLANE_MASKS off), for an A/B")
    args = parser.parse_args(argv)
    import warpdem.solver

    if args.block_dim is not None:
        warpdem.solver.PARTICLE_BLOCK_DIM = args.block_dim
    if args.no_plane_masks:
        warpdem.solver.PLANE_MASKS = False
    if args.snapshot_host:
        import warpdem.watchdog

        warpdem.watchdog.SNAPSHOT_FREE_FRACTION = 0.0
    set_contact_cuda_options(args)

    wp.init()
    device = str(wp.get_device(args.device))
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    except OSError:
        commit = ""
    print(f"warpdem {wd.__version__} (commit {commit or '?'}), warp {wp.__version__}, device {device_name(device)}")
    stage_names = ["kick_drift", "neighbors", "contacts", "kick"]
    print(f"{'N':>10} {'skin':>5} {'steps':>6} {'p-steps/s':>10} {'us/step':>9} {'pp-c/p':>6} {'B/sph':>6} "
          f"{'peak B/sph':>10} | " + " ".join(f"{name + ' us':>14}" for name in stage_names), flush=True)
    sizes = [10**k for k in range(4, 9)] if args.scaling else args.sizes
    rows = []
    bytes_per_sphere = None
    stop = False
    for count in sizes:
        for skin in args.skins:
            if stop:
                break
            if args.max_bytes and bytes_per_sphere and bytes_per_sphere * count > args.max_bytes:
                rows.append({"N": count, "skin": skin, "skipped": f"needs ~{bytes_per_sphere * count / 1e9:.1f} GB "
                                                                  f"> --max-bytes {args.max_bytes / 1e9:.1f} GB"})
            else:
                try:
                    rows.append(run_size(count, device, skin, args))
                    bytes_per_sphere = rows[-1]["bytes_per_sphere"]
                except (RuntimeError, MemoryError) as error:  # Warp raises RuntimeError when an allocation fails
                    rows.append({"N": count, "skin": skin, "skipped": f"allocation failed ({str(error)[:80]})"})
                    stop = True
                gc.collect()
                wp.synchronize_device(device)
            print_row(rows[-1], stage_names)
    baseline = None if args.no_baseline else warp_example_baseline(device, args.baseline_frames)
    if baseline:
        print(f"baseline warp example_dem: N={baseline['N']}, {baseline['particle_steps_per_s']:.3g} particle-steps/s "
              f"({baseline['seconds_per_frame'] * 1e3:.2f} ms per frame of {baseline['substeps_per_frame']} substeps)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"commit": commit, "warp": wp.__version__, "device": device_name(device), "rows": rows,
                       "baseline": baseline, "argv": sys.argv}, f, indent=2)


if __name__ == "__main__":
    main()
