"""Head-on impacts against Hertz theory and the restitution sweep (both laws, pairs and planes)."""

import math

import numpy as np
import pytest

import warpdem as wd

RADIUS = 0.01  # [m]
SPEED = 1.0  # impact speed of each body [m/s]


def soft_material(restitution=1.0, friction=0.0):
    return wd.Material(density=2500.0, youngs_modulus=1.0e8, poisson_ratio=0.3,
                       restitution=restitution, static_friction=friction)


def track_impact(sim, overlap_of, steps):
    """Overlap [m] and largest normal force [N] after each of ``steps`` single steps."""
    overlaps, forces = [], []
    for _ in range(steps):
        sim.step(1)
        overlaps.append(overlap_of(sim.positions()))
        c = sim.contacts()
        forces.append(float(np.linalg.norm(c.normal_force, axis=1).max()) if len(c) else 0.0)
    return np.array(overlaps), np.array(forces)


def contact_duration(overlaps, dt):
    """Time [s] with overlap > 0, zero crossings interpolated linearly between steps."""
    inside = np.nonzero(overlaps > 0)[0]
    first, last = inside[0], inside[-1]
    assert first > 0 and last < len(overlaps) - 1, "impact not fully resolved"
    t_in = (first - overlaps[first] / (overlaps[first] - overlaps[first - 1])) * dt
    t_out = (last + overlaps[last] / (overlaps[last] - overlaps[last + 1])) * dt
    return t_out - t_in


def pair_scene(material, gap=2.0e-4):
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    scene.add_sphere((-RADIUS - gap, 0.0, 0.0), RADIUS, material, velocity=(SPEED, 0.0, 0.0))
    scene.add_sphere((RADIUS + gap, 0.0, 0.0), RADIUS, material, velocity=(-SPEED, 0.0, 0.0))
    return scene


def plane_scene(material, gap=2.0e-4):
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    scene.add_plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), material)
    scene.add_sphere((0.0, 0.0, RADIUS + gap), RADIUS, material, velocity=(0.0, 0.0, -SPEED))
    return scene


@pytest.mark.parametrize("geometry", ["pair", "plane"])
def test_hertz_impact_matches_theory(device, geometry):
    """Contact time, peak overlap and peak force within 1 % of Hertz (Johnson 1985, sec. 11.4)."""
    mat = soft_material()
    if geometry == "pair":
        scene = pair_scene(mat)
        approach = 2.0 * SPEED
        mass = 4.0 / 3.0 * math.pi * RADIUS**3 * mat.density
        r_eff, m_eff = RADIUS / 2.0, mass / 2.0

        def overlap_of(x):
            return 2.0 * RADIUS - np.linalg.norm(x[1] - x[0])
    else:
        scene = plane_scene(mat)
        approach = SPEED
        r_eff = RADIUS
        m_eff = 4.0 / 3.0 * math.pi * RADIUS**3 * mat.density

        def overlap_of(x):
            return RADIUS - x[0, 2]
    e_eff = mat.youngs_modulus / (2.0 * (1.0 - mat.poisson_ratio**2))
    sim = wd.Simulation(scene, contact_model="hertz_mindlin", rayleigh_fraction=0.01, device=device)
    t_theory = wd.hertz_contact_time(r_eff, m_eff, e_eff, approach)
    steps = int(1.3 * t_theory / sim.dt) + int(4.0e-4 / approach / sim.dt)
    overlaps, forces = track_impact(sim, overlap_of, steps)

    assert contact_duration(overlaps, sim.dt) == pytest.approx(t_theory, rel=0.01)
    assert overlaps.max() == pytest.approx(wd.hertz_peak_overlap(r_eff, m_eff, e_eff, approach), rel=0.01)
    assert forces.max() == pytest.approx(wd.hertz_peak_force(r_eff, m_eff, e_eff, approach), rel=0.01)


def test_linear_contact_time(device):
    """Undamped linear spring: contact lasts pi sqrt(m*/k) (1 %)."""
    k = 2.0e4  # [N/m]
    mat = soft_material()
    sim = wd.Simulation(pair_scene(mat), contact_model=wd.LinearSpringDashpot(normal_stiffness=k),
                        dt=5.0e-6, device=device)
    mass = 4.0 / 3.0 * math.pi * RADIUS**3 * mat.density
    t_theory = math.pi * math.sqrt(0.5 * mass / k)
    steps = int((1.3 * t_theory + 2.0e-4) / sim.dt)
    overlaps, forces = track_impact(sim, lambda x: 2.0 * RADIUS - np.linalg.norm(x[1] - x[0]), steps)
    assert contact_duration(overlaps, sim.dt) == pytest.approx(t_theory, rel=0.01)
    # peak overlap of an undamped spring: v sqrt(m*/k)
    assert overlaps.max() == pytest.approx(2.0 * SPEED * math.sqrt(0.5 * mass / k), rel=0.01)


RESTITUTIONS = [0.1, 0.3, 0.5, 0.7, 0.9, 1.0]


@pytest.mark.parametrize("law", ["hertz_mindlin", "linear"])
@pytest.mark.parametrize("geometry", ["pair", "plane"])
def test_restitution_sweep(device, law, geometry):
    """Measured restitution equals the input within 1 % for e = 0.1 ... 1.0.

    One scene holds an independent impact per restitution value (pairs 0.1 m apart, or spheres
    side by side above one plane), each with its own material.
    """
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    gap = 2.0e-4
    floor = soft_material()
    if geometry == "plane":
        scene.add_plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), floor)
    for k, e in enumerate(RESTITUTIONS):
        mat = soft_material(restitution=e)
        y = 0.1 * k
        if geometry == "pair":
            scene.add_sphere((-RADIUS - gap, y, 0.0), RADIUS, mat, velocity=(SPEED, 0.0, 0.0))
            scene.add_sphere((RADIUS + gap, y, 0.0), RADIUS, mat, velocity=(-SPEED, 0.0, 0.0))
        else:
            scene.add_sphere((0.0, y, RADIUS + gap), RADIUS, mat, velocity=(0.0, 0.0, -SPEED))
            scene.set_interaction(mat, floor, restitution=e)
    sim = wd.Simulation(scene, contact_model=law, rayleigh_fraction=0.02, device=device)
    sim.run(3.0e-3)
    v = sim.velocities()
    if geometry == "pair":
        measured = (v[1::2, 0] - v[0::2, 0]) / (2.0 * SPEED)
    else:
        measured = v[:, 2] / SPEED
    np.testing.assert_allclose(measured, RESTITUTIONS, rtol=0.01)
    # no contact remains: every impact finished
    assert len(sim.contacts()) == 0
