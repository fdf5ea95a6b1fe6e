"""Small scenes shared by the results tests (no tests here)."""

import numpy as np

import warpdem as wd

ROCK = dict(density=2500.0, shear_modulus=1.0e7, poisson_ratio=0.25, restitution=0.5, static_friction=0.5,
            rolling_friction=0.05)


def pile_scene(per_axis=(4, 4, 5), *, radius=0.008, seed=0, **material):
    """Spheres on a jittered lattice above the floor of a 0.1 m x 0.1 m box: they fall and settle."""
    rock = wd.Material(**{**ROCK, **material})
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    scene.add_box((0.0, 0.0, 0.0), (0.1, 0.1, 1.0), rock)
    rng = np.random.default_rng(seed)
    lattice = np.stack(np.meshgrid(*[np.arange(k) for k in per_axis], indexing="ij"), -1).reshape(-1, 3)
    centers = 0.012 + lattice * 0.022 + rng.uniform(-0.002, 0.002, lattice.shape)
    velocities = rng.normal(0.0, 0.2, lattice.shape)
    scene.add_spheres(centers, radius * rng.uniform(0.9, 1.1, len(centers)), rock, velocities=velocities)
    return scene


def pile_simulation(per_axis=(4, 4, 5), *, rayleigh_fraction=0.1, device="cpu", contact_model="hertz_mindlin",
                    **material):
    return wd.Simulation(pile_scene(per_axis, **material), rayleigh_fraction=rayleigh_fraction, device=device,
                         contact_model=contact_model)
