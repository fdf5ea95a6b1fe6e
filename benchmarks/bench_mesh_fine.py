"""Benchmark: the mesh contact kernel where rule 1 works hardest, a floor finer than the spheres.

A square floor of ``--cells`` x ``--cells`` quads (two triangles each, vertices jittered in the
plane) with a ``--count`` spheres of radius ``--radius`` [m] resting on it, pressed in by 1 % of R,
at random places: each sphere touches several triangles (edges and vertices under it), so rule 1
compares many candidates. Times the mesh contact kernel alone (as bench_mesh_kernel.py does) and
can dump/compare outputs.

    python benchmarks/bench_mesh_fine.py --device cpu --cells 100 --count 2000
"""

from __future__ import annotations

import argparse
import statistics
import sys
import os

import numpy as np
import warp as wp

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import warpdem as wd  # noqa: E402
from bench_mesh_kernel import first_launch_outputs, time_launches  # noqa: E402


def floor(cells, half, jitter=0.3, seed=0):
    xs = np.linspace(-half, half, cells + 1)
    x, y = np.meshgrid(xs, xs, indexing="ij")
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    rng = np.random.default_rng(seed)
    interior = (np.abs(vertices[:, 0]) < half) & (np.abs(vertices[:, 1]) < half)
    vertices[interior, :2] += rng.uniform(-jitter, jitter, (interior.sum(), 2)) * (2 * half / cells)
    faces = []
    for i in range(cells):
        for j in range(cells):
            a = i * (cells + 1) + j
            b, c, d = a + 1, a + cells + 1, a + cells + 2
            faces += [(a, c, b), (b, c, d)] if (i + j) % 2 else [(a, c, d), (a, d, b)]
    return vertices, np.array(faces)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--cells", type=int, default=100)
    parser.add_argument("--count", type=int, default=2000)
    parser.add_argument("--radius", type=float, default=0.01)
    parser.add_argument("--launches", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--dump")
    parser.add_argument("--compare")
    args = parser.parse_args(argv)
    wp.init()
    half = 0.5
    rock = wd.Material(density=2600.0, shear_modulus=1.0e7, poisson_ratio=0.25, restitution=0.5, static_friction=0.5)
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    scene.add_mesh(floor(args.cells, half), rock)
    rng = np.random.default_rng(1)
    # spheres on a jittered lattice (no two overlap), centres at z = 0.99 R
    side = int(np.ceil(np.sqrt(args.count)))
    spacing = 2.0 * (half - args.radius) / side
    assert spacing > 2.05 * args.radius, "too many spheres for the floor"
    k = 0
    for i in range(side):
        for j in range(side):
            if k == args.count:
                break
            x = -half + args.radius + (i + 0.5) * spacing + rng.uniform(-0.2, 0.2) * (spacing - 2.05 * args.radius)
            y = -half + args.radius + (j + 0.5) * spacing + rng.uniform(-0.2, 0.2) * (spacing - 2.05 * args.radius)
            scene.add_sphere((x, y, 0.99 * args.radius), args.radius, rock)
            k += 1
    sim = wd.Simulation(scene, device=args.device)
    for _ in range(2):
        sim.solver.step(sim.state, sim.contacts_history, sim.dt)
    kernel = sim.solver._mesh_kernel
    device = sim.model.device
    out = first_launch_outputs(sim)
    cpu = time_launches(sim, kernel, args.launches, args.repeats)[1]
    print(f"device {device}, {args.count} spheres on {2 * args.cells ** 2} triangles, "
          f"{int(out['mesh_count'].sum())} mesh contacts: mesh kernel {statistics.median(cpu) * 1e6:.1f} us/launch "
          f"thread CPU time (median of {args.repeats}, min {min(cpu) * 1e6:.1f})")
    if args.dump:
        np.savez(args.dump, **out)
    if args.compare:
        ref = np.load(args.compare)
        same = all(np.array_equal(ref[name], out[name]) for name in out)
        print("outputs identical" if same else "outputs differ: " + ", ".join(
            name for name in out if not np.array_equal(ref[name], out[name])))


if __name__ == "__main__":
    main()
