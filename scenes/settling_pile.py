"""Spheres poured into a box settle into a pile: the smallest complete warpdem scene.

    python scenes/settling_pile.py
"""

import numpy as np

import warpdem as wd

PARTICLE_COUNT = 500  # [-]
RADIUS = 0.005  # [m]
BOX_WIDTH = 0.08  # [m]
DURATION = 0.3  # simulated time [s]
RAYLEIGH_FRACTION = 0.2  # time step as a fraction of the Rayleigh time [-]
CONTACT_MODEL = "hertz_mindlin"  # or "linear"
SEED = 1


def build() -> wd.Simulation:
    rock = wd.Material(density=2500.0, shear_modulus=1.0e8, poisson_ratio=0.25, restitution=0.5,
                       static_friction=0.5, rolling_friction=0.05, name="rock")
    steel = wd.Material(density=7800.0, youngs_modulus=2.0e11, poisson_ratio=0.3, name="steel")
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    scene.add_box((0.0, 0.0, 0.0), (BOX_WIDTH, BOX_WIDTH, 1.0), steel)
    scene.set_interaction(rock, steel, restitution=0.4, static_friction=0.4, rolling_friction=0.05)
    rng = np.random.default_rng(SEED)
    per_layer = int(BOX_WIDTH / (2.2 * RADIUS)) ** 2
    side = int(np.sqrt(per_layer))
    k = np.arange(PARTICLE_COUNT)
    centers = np.stack([k % side, (k // side) % side, k // side**2], axis=1) * 2.2 * RADIUS
    centers = centers + 1.6 * RADIUS + rng.uniform(-0.1, 0.1, centers.shape) * RADIUS
    radii = rng.uniform(0.8, 1.0, PARTICLE_COUNT) * RADIUS
    scene.add_spheres(centers, radii, rock)
    return wd.Simulation(scene, contact_model=CONTACT_MODEL, rayleigh_fraction=RAYLEIGH_FRACTION)


def main():
    sim = build()
    print(f"{sim.model.particle_count} spheres on {sim.model.device}, dt = {sim.dt:.3g} s "
          f"({sim.rayleigh_percent:.0f} % of Rayleigh)")
    initial = sim.energy().total
    frames = 6
    for _ in range(frames):
        sim.run(DURATION / frames)
        e = sim.energy()
        c = sim.contacts()
        print(f"t = {sim.time:.3f} s  kinetic = {e.kinetic:.3e} J  dissipated = {e.dissipated:.3e} J  "
              f"contacts = {len(c)}  max overlap = {c.overlap.max() / sim.model.min_radius if len(c) else 0:.2%} R_min")
    x = sim.positions()
    lost = abs(e.total - initial) / abs(initial - e.potential)
    print(f"pile height {x[:, 2].max():.4f} m; energy balance residual {lost:.2%} of the energy released")


if __name__ == "__main__":
    main()
