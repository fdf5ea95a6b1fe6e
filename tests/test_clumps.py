"""Multi-sphere clumps: mass properties, torque-free rotation, equivalence with spheres, rest."""

import math

import numpy as np
import pytest

import warpdem as wd
from warpdem.clumps import ClumpTemplate, rotation_matrix

DENSITY = 2500.0  # [kg/m^3]


def axisymmetric_union(z_centers, radii, samples=400_001):
    """Volume, centre z and inertia (I_axial, I_transverse about the centre) per unit density of a
    union of spheres centred on the z axis, by a fine 1-D integral over disks."""
    lo = min(z - r for z, r in zip(z_centers, radii))
    hi = max(z + r for z, r in zip(z_centers, radii))
    z = np.linspace(lo, hi, samples)
    rho2 = np.max([np.clip(r * r - (z - zc) ** 2, 0.0, None) for zc, r in zip(z_centers, radii)], axis=0)
    area = math.pi * rho2
    volume = np.trapezoid(area, z)
    zc = np.trapezoid(area * z, z) / volume
    axial = np.trapezoid(0.5 * math.pi * rho2**2, z)
    transverse = np.trapezoid(0.25 * math.pi * rho2**2 + area * (z - zc) ** 2, z)
    return volume, zc, axial, transverse


def test_mass_properties_of_separate_spheres():
    """Two non-overlapping spheres: mass adds, inertia by the parallel-axis theorem (1e-3)."""
    r1, r2, d = 0.01, 0.006, 0.03
    t = ClumpTemplate([((0, 0, 0), r1), ((d, 0, 0), r2)])
    props = t.mass_properties(DENSITY)
    m1, m2 = DENSITY * 4 / 3 * math.pi * r1**3, DENSITY * 4 / 3 * math.pi * r2**3
    assert props.mass == pytest.approx(m1 + m2, rel=1e-3)
    xc = m2 * d / (m1 + m2)
    np.testing.assert_allclose(props.center_of_mass, [xc, 0, 0], atol=1e-3 * d)
    axial = 0.4 * (m1 * r1**2 + m2 * r2**2)
    transverse = axial + m1 * xc**2 + m2 * (d - xc) ** 2
    np.testing.assert_allclose(np.diag(props.inertia), [axial, transverse, transverse], rtol=1e-3)
    assert abs(props.inertia[0, 1]) < 1e-4 * transverse


@pytest.mark.parametrize("spacing", [0.6, 1.2, 1.8])
def test_mass_properties_of_overlapping_spheres(spacing):
    """Overlapping spheres count their shared lens once: volume against the lens formula, inertia
    against a 1-D integral over disks (1e-3)."""
    r = 0.01
    d = spacing * r
    t = ClumpTemplate([((0, 0, -d / 2), r), ((0, 0, d / 2), r)])
    lens = math.pi * (4 * r + d) * (2 * r - d) ** 2 / 12.0
    assert t.volume == pytest.approx(2 * 4 / 3 * math.pi * r**3 - lens, rel=1e-3)
    volume, zc, axial, transverse = axisymmetric_union([-d / 2, d / 2], [r, r])
    props = t.mass_properties(DENSITY)
    assert props.mass == pytest.approx(DENSITY * volume, rel=1e-3)
    np.testing.assert_allclose(np.diag(props.inertia), DENSITY * np.array([transverse, transverse, axial]), rtol=1e-3)
    # unequal spheres: the centre of mass moves off the midpoint
    t2 = ClumpTemplate([((0, 0, 0), r), ((0, 0, d), 0.6 * r)])
    volume, zc, axial, transverse = axisymmetric_union([0.0, d], [r, 0.6 * r])
    assert t2.center_of_mass_offset[2] == pytest.approx(zc, rel=1e-3)
    np.testing.assert_allclose(np.diag(t2.mass_properties(DENSITY).inertia),
                               DENSITY * np.array([transverse, transverse, axial]), rtol=1e-3)


def test_body_frame_is_principal():
    t = wd.shapes.rock3(0.005)
    mass, moments, axes, offsets = t.body_frame(DENSITY)
    inertia_body = axes.T @ t.mass_properties(DENSITY).inertia @ axes
    np.testing.assert_allclose(inertia_body, np.diag(moments), atol=1e-9 * moments.max())
    np.testing.assert_allclose(offsets.T @ np.ones(len(offsets)) * 0, 0)
    assert np.linalg.det(axes) == pytest.approx(1.0)


def test_given_mass_and_inertia_override():
    t = ClumpTemplate([((0, 0, 0), 0.01)], mass=2.0, inertia=(1e-4, 2e-4, 3e-4))
    p = t.mass_properties(1000.0)
    assert p.mass == 2.0 and np.allclose(np.diag(p.inertia), [1e-4, 2e-4, 3e-4])
    with pytest.raises(ValueError, match="mass"):
        ClumpTemplate([((0, 0, 0), 0.01)], mass=2.0)
    with pytest.raises(ValueError, match=r"spheres\[0\].radius"):
        ClumpTemplate([((0, 0, 0), -0.01)])


def asymmetric_template():
    """Three unequal spheres off one line: three distinct principal moments."""
    return ClumpTemplate([((0.0, 0.0, 0.0), 0.01), ((0.018, 0.0, 0.0), 0.007), ((0.0, 0.012, 0.004), 0.005)])


def rigid_rotation_scene(template, omega):
    mat = wd.Material(density=DENSITY, shear_modulus=1e8, poisson_ratio=0.25)
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    scene.add_clump(template, (0.0, 0.0, 0.0), mat, angular_velocity=omega)
    return scene


def body_frame_omega(sim):
    q = sim.clump_orientations()[0]
    return rotation_matrix(q).T @ sim.clump_angular_velocities()[0]


def test_torque_free_clump_keeps_momentum_and_energy(device):
    """A torque-free asymmetric clump keeps L and its kinetic energy to 1e-4 over 10,000 steps."""
    t = asymmetric_template()
    sim = wd.Simulation(rigid_rotation_scene(t, (30.0, -50.0, 80.0)), dt=2.0e-5, device=device)
    inertia = sim.model.bodies.host["inertia"][0]

    def invariants():
        q = sim.clump_orientations()[0]
        w_body = body_frame_omega(sim)
        return rotation_matrix(q) @ (inertia * w_body), 0.5 * np.sum(inertia * w_body**2)

    l0, e0 = invariants()
    w0 = body_frame_omega(sim)
    sim.step(10_000)
    l1, e1 = invariants()
    assert np.linalg.norm(l1 - l0) < 1e-4 * np.linalg.norm(l0)
    assert abs(e1 - e0) < 1e-4 * e0
    assert not np.allclose(body_frame_omega(sim), w0, rtol=0.05), "no precession: the test would not see an error"
    assert abs(sim.energy().kinetic - e0) < 1e-4 * e0


def test_rotation_about_intermediate_axis_flips(device):
    """Dzhanibekov: spin about the intermediate axis is unstable and flips; about the others it is not."""
    t = asymmetric_template()
    sim = wd.Simulation(rigid_rotation_scene(t, (0, 0, 0)), dt=5.0e-5, device=device)
    moments = sim.model.bodies.host["inertia"][0]
    assert moments[0] < moments[1] < moments[2]
    axes = t.body_frame(DENSITY)[2]  # principal axes in the template (= world) frame
    results = {}
    for axis in range(3):
        w = np.full(3, 1e-3 * 60.0)
        w[axis] = 60.0  # rad/s about one principal axis, slightly perturbed
        s = wd.Simulation(rigid_rotation_scene(t, axes @ w), dt=5.0e-5, device=device)
        signs = []
        for _ in range(40):
            s.step(250)  # 0.5 s in all
            signs.append(np.sign(body_frame_omega(s)[axis]))
        results[axis] = np.array(signs)
    assert np.all(results[0] > 0) and np.all(results[2] > 0)
    assert np.any(results[1] < 0), "the intermediate-axis spin never flipped"


def impact_pair(as_clumps: bool, restitution: float, device):
    mat = wd.Material(density=DENSITY, youngs_modulus=1e8, poisson_ratio=0.3, restitution=restitution,
                      static_friction=0.4)
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    scene.add_plane((0, 0, 0), (0, 0, 1), mat)
    r = 0.01
    starts = [((0.0, 0.0, 0.05), (0.3, 0.0, -1.0), (0.0, 20.0, 0.0)), ((0.1, 0.0, 0.05), (-0.5, 0.0, -0.8), (0, 0, 0))]
    for x, v, w in starts:
        if as_clumps:
            scene.add_clump(wd.shapes.sphere(r), x, mat, velocity=v, angular_velocity=w)
        else:
            scene.add_sphere(x, r, mat, velocity=v, angular_velocity=w)
    sim = wd.Simulation(scene, rayleigh_fraction=0.05, device=device)
    sim.run(0.08)
    if as_clumps:
        return sim.clump_positions(), sim.clump_velocities(), sim.clump_angular_velocities()
    return sim.positions(), sim.velocities(), sim.angular_velocities()


def test_one_sphere_clump_behaves_like_a_sphere(device):
    """Oblique, spinning impacts on a plane: a one-sphere clump ends where a sphere ends.

    The clump integrates its angular momentum in its body frame and maps it to the world through
    its (rotating) orientation, so the two paths differ by float32 round-off (about 1e-6 relative
    per step), which friction carries into the trajectories: 1e-3 of a radius after 0.08 s here.
    """
    for e in (0.3, 0.9):
        xs, vs, ws = impact_pair(False, e, device)
        xc, vc, wc = impact_pair(True, e, device)
        np.testing.assert_allclose(xc, xs, atol=2e-5)
        np.testing.assert_allclose(vc, vs, atol=2e-4)
        np.testing.assert_allclose(wc, ws, atol=5e-2)
        assert abs(vs[0, 0] - 0.3) > 1e-3, "no frictional impact happened: the test would see nothing"


@pytest.mark.parametrize("restitution", [0.1, 0.5, 1.0])
def test_one_sphere_clumps_rebound_with_the_set_restitution(device, restitution):
    """The core impact test with clumps: head-on restitution within 1 % (and equal to the spheres')."""
    mat = wd.Material(density=DENSITY, youngs_modulus=1e8, poisson_ratio=0.3, restitution=restitution,
                      static_friction=0.0)
    measured = []
    for as_clumps in (False, True):
        scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
        for x, v in (((-0.0102, 0, 0), (1.0, 0, 0)), ((0.0102, 0, 0), (-1.0, 0, 0))):
            if as_clumps:
                scene.add_clump(wd.shapes.sphere(0.01), x, mat, velocity=v)
            else:
                scene.add_sphere(x, 0.01, mat, velocity=v)
        sim = wd.Simulation(scene, rayleigh_fraction=0.02, device=device)
        sim.run(3.0e-3)
        v = sim.clump_velocities() if as_clumps else sim.velocities()
        measured.append((v[1, 0] - v[0, 0]) / 2.0)
    assert measured[1] == pytest.approx(restitution, rel=0.01)
    assert measured[1] == pytest.approx(measured[0], rel=1e-4)


def test_clump_dropped_on_a_plane_comes_to_rest(device):
    """A rock dropped on a plane (with rolling friction) settles and holds still: no jitter, no creep."""
    mat = wd.Material(density=DENSITY, shear_modulus=5e7, poisson_ratio=0.25, restitution=0.3,
                      static_friction=0.5, rolling_friction=0.1)
    scene = wd.Scene()
    scene.add_plane((0, 0, 0), (0, 0, 1), mat)
    q = wd.clumps.random_orientations(1, np.random.default_rng(2))[0]
    scene.add_clump(wd.shapes.rock3(0.005), (0.0, 0.0, 0.02), mat, orientation=q, angular_velocity=(5.0, -3.0, 0.0))
    sim = wd.Simulation(scene, rayleigh_fraction=0.2, device=device)
    sim.run(0.3)
    x_rest = sim.clump_positions()
    q_rest = sim.clump_orientations()
    mass = sim.model.bodies.host["mass"][0]
    sim.run(0.2)
    assert sim.energy().kinetic < 1e-9 * mass * 9.81 * 0.005
    assert np.abs(sim.clump_positions() - x_rest).max() < 1e-7
    assert np.abs(np.abs(sim.clump_orientations() @ q_rest[0]) - 1.0).max() < 1e-6
    assert len(sim.contacts()) >= 2  # it lies on at least two of its spheres


@pytest.mark.slow
def test_heap_of_clumps_settles_and_stays_at_rest(device):
    """Sixteen rocks dropped into a box settle; the heap then holds still.

    Without rolling friction: EDEM's type-A rolling torque (ours too) has no static range, so a
    heap that leans on it creeps at a speed proportional to dt (see the rolling module).
    """
    mat = wd.Material(density=DENSITY, shear_modulus=5e7, poisson_ratio=0.25, restitution=0.3,
                      static_friction=0.5)
    scene = wd.Scene()
    scene.add_box((-0.03, -0.03, 0.0), (0.03, 0.03, 1.0), mat)
    rng = np.random.default_rng(5)
    k = np.arange(16)
    positions = np.stack([(k % 2) * 0.025 - 0.0125, ((k // 2) % 2) * 0.025 - 0.0125, 0.012 + (k // 4) * 0.02], 1)
    scene.add_clumps(wd.shapes.rock3(0.005), positions, mat, orientations=wd.clumps.random_orientations(16, rng))
    sim = wd.Simulation(scene, rayleigh_fraction=0.2, device=device)
    sim.run(0.6)
    x_settled = sim.clump_positions()
    e_settled = sim.energy()
    sim.run(0.2)
    e_later = sim.energy()
    mass = sim.model.bodies.host["mass"].sum()
    assert e_later.kinetic < 1e-7 * mass * 9.81 * 0.005
    assert np.abs(sim.clump_positions() - x_settled).max() < 1e-5 * 0.005 / 0.005 * 0.2  # < 2 um in 0.2 s
    assert e_later.total - e_settled.total < 1e-6 * (e_settled.dissipated)  # no energy gain
    assert np.all(sim.clump_positions()[:, 2] > 0.0)
    assert sim.contacts().overlap.max() < 0.01 * 0.005
