"""Factories that emit clumps: rates per clump and per clump mass measured at a sink, seeded
uniformly random orientations, non-overlapping placement, sizes that scale the template,
reserved clumps that wait inactive, whole-clump removal (mass counted once, slots reused),
restart from a checkpoint, and clear errors."""

import math
import warnings

import numpy as np
import pytest

import warpdem as wd
from warpdem.clumps import rotation_matrix

DENSITY = 2500.0  # [kg/m^3]

pytestmark = pytest.mark.filterwarnings("ignore:dt = .* steps per contact")  # free fall: no impacts


def soft_rock():
    return wd.Material(density=DENSITY, shear_modulus=1.0e6, poisson_ratio=0.25, restitution=0.5,
                       static_friction=0.5)


def falling_clumps(device, template, sizes=None, *, capacity=None, stop=2.0, seed=7, gravity=-9.81, **rate):
    """A clump factory 0.3 m above a sink: everything it inserts falls into the sink."""
    mat = soft_rock()
    scene = wd.Scene(gravity=(0.0, 0.0, gravity))
    region = wd.Region.box((-0.15, -0.15, 0.0), (0.15, 0.15, 0.1))
    factory = scene.add_factory(region, mat, sizes, template=template, stop=stop, seed=seed, capacity=capacity,
                                **rate)
    scene.add_sink((-1.0, -1.0, -1.0), (1.0, 1.0, -0.3), name="bin")
    scene.set_domain((-2.0, -2.0, -2.0), (2.0, 2.0, 2.0))
    sim = wd.Simulation(scene, device=device, expected_impact_speed=3.0)
    return sim, factory


def live_clumps(sim):
    """(clump indices, centres, orientations, masses) of the active clumps."""
    on = np.flatnonzero(sim.clump_active())
    return on, sim.clump_positions()[on], sim.clump_orientations()[on], sim.clump_masses()[on]


def test_clump_rate_in_particles_per_second_counts_clumps_at_the_sink(device):
    rock = wd.shapes.rock3(0.01)
    sim, factory = falling_clumps(device, rock, particles_per_second=200.0)
    assert sim.model.bodies.count == factory.capacity
    assert not sim.clump_active().any() and not sim.active().any(), "reserved clumps wait inactive"
    sim.run(0.5)
    n0, m0 = sim.removed()["bin"]
    sim.run(1.0)
    n1, m1 = sim.removed()["bin"]
    assert (n1 - n0) / 1.0 == pytest.approx(200.0, rel=0.02)  # clumps, not spheres
    mass = rock.mass_properties(DENSITY).mass
    assert (m1 - m0) == pytest.approx((n1 - n0) * mass, rel=1e-6), "each clump's mass counted once"
    assert factory.shortfall == 0 and sim.removed()["domain"] == (0, 0.0)
    # the spheres of every live clump are live, all others are not
    bodies = sim.model.bodies
    sphere_body = bodies.host["sphere_body"]
    assert np.array_equal(sim.active(), sim.clump_active()[sphere_body])
    # fed = held + removed, counting each clump once
    _, _, _, held = live_clumps(sim)
    assert factory.inserted_mass == pytest.approx(held.sum() + m1, rel=1e-6)
    assert factory.inserted == n1 + len(held)


def test_clump_rate_in_kg_per_second_with_sizes_that_scale_the_template(device):
    rock = wd.shapes.rock3(0.01)
    sizes = wd.Uniform(0.008, 0.012)  # radius of the rock's spheres
    sim, factory = falling_clumps(device, rock, sizes, kg_per_second=2.0)
    reference = rock.body_frame(DENSITY)
    expected_mean = reference[0] * sizes.mean_cube() / 0.01**3
    assert factory.mean_particle_mass == pytest.approx(expected_mean, rel=1e-9)
    # the Rayleigh step is the smallest sphere's the factory can make (0.008 m), reserved from the start
    assert sim.rayleigh_time == pytest.approx(wd.rayleigh_time_step(0.008, DENSITY, 1.0e6, 0.25), rel=1e-9)
    sim.run(0.5)
    _, m0 = sim.removed()["bin"]
    sim.run(1.0)
    _, m1 = sim.removed()["bin"]
    assert (m1 - m0) == pytest.approx(2.0, rel=0.02)
    # each clump is the template scaled by size / 0.01: radii, offsets, mass and inertia
    on, _, _, masses = live_clumps(sim)
    bodies = sim.model.bodies
    first, count = bodies.first_sphere.numpy(), bodies.sphere_count.numpy()
    radius = sim.model.particle_radius.numpy()
    offsets = bodies.sphere_offset.numpy()
    inertia = bodies.inertia.numpy()
    scales = []
    for b, m in zip(on, masses):
        rows = slice(first[b], first[b] + count[b])
        s = radius[rows][0] / 0.01
        scales.append(s)
        np.testing.assert_allclose(radius[rows], 0.01 * s, rtol=1e-6)
        np.testing.assert_allclose(offsets[rows], reference[3] * s, atol=1e-7)
        assert m == pytest.approx(reference[0] * s**3, rel=1e-6)
        np.testing.assert_allclose(inertia[b], reference[1] * s**5, rtol=1e-5)
    assert 0.8 <= min(scales) and max(scales) <= 1.2 and np.ptp(scales) > 0.2
    # 7.2 t/h = 2 kg/s, held by the simulation after 1 s without gravity
    mat = soft_rock()
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    scene.add_factory(wd.Region.box((-0.3, -0.3, -0.3), (0.3, 0.3, 0.3)), mat, sizes, template=rock,
                      tonnes_per_hour=7.2, stop=1.0, seed=3)
    sim = wd.Simulation(scene, device=device, expected_impact_speed=1.0)
    sim.run(1.0)
    assert live_clumps(sim)[3].sum() == pytest.approx(2.0, rel=0.02)


def orientation_sample(device, seed, n=150):
    """Orientations, centres and sphere data of ``n`` rocks inserted at once (no gravity)."""
    mat = soft_rock()
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    region = wd.Region.box((-0.2, -0.2, -0.2), (0.2, 0.2, 0.2))
    scene.add_factory(region, mat, None, template=wd.shapes.rock3(0.01), particles_per_second=n / 0.01,
                      interval=0.01, stop=0.01, seed=seed)  # all at the event at t = 0.01 s
    sim = wd.Simulation(scene, device=device, expected_impact_speed=1.0)
    sim.run(0.012)
    return sim


def test_inserted_clumps_have_uniformly_random_seeded_orientations(device):
    sim = orientation_sample(device, seed=4)
    on, x, q, _ = live_clumps(sim)
    assert len(on) == 150
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
    # the rock's plane normal (the axis of its largest moment, body z) points uniformly over the
    # sphere: its z component is uniform in [-1, 1] (Kolmogorov-Smirnov, 1 % critical value 1.63/sqrt(n))
    normal_z = np.array([rotation_matrix(qk)[2, 2] for qk in q])
    zs = np.sort(normal_z)
    cdf = (zs + 1.0) / 2.0
    ks = max(np.max(np.arange(1, len(zs) + 1) / len(zs) - cdf), np.max(cdf - np.arange(len(zs)) / len(zs)))
    assert ks < 1.63 / math.sqrt(len(zs))
    # and the turn about it is uniform too: the angle of body x in the world xy-plane, for
    # normals near the vertical, spreads over all four quadrants
    heading = np.array([math.atan2(rotation_matrix(qk)[1, 0], rotation_matrix(qk)[0, 0]) for qk in q])
    assert len(np.unique(np.floor(heading / (0.5 * math.pi)))) == 4
    # each sphere sits where its clump's orientation puts it
    bodies = sim.model.bodies
    first, offsets = bodies.first_sphere.numpy(), bodies.sphere_offset.numpy().astype(np.float64)
    xs = sim.positions()
    for b, xb, qb in zip(on[:10], x[:10], q[:10]):
        rows = slice(first[b], first[b] + 3)
        np.testing.assert_allclose(xs[rows], xb + offsets[rows] @ rotation_matrix(qb).T, atol=1e-6)
    # the same seed gives the same clumps; another seed others
    again = live_clumps(orientation_sample(device, seed=4))
    np.testing.assert_array_equal(again[2], q)
    np.testing.assert_array_equal(again[1], x)
    other = live_clumps(orientation_sample(device, seed=5))
    assert not np.allclose(other[2], q)


def test_clumps_are_placed_apart_and_inside_the_region(device):
    """A crowded region: spheres of different clumps never overlap, every sphere lies inside the
    region, and the factory reports what it could not place."""
    mat = soft_rock()
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    lo, hi = np.array([-0.08, -0.08, -0.08]), np.array([0.08, 0.08, 0.08])
    rock = wd.shapes.rock3(0.008)
    factory = scene.add_factory(wd.Region.box(lo, hi), mat, None, template=rock, particles_per_second=20_000.0,
                                interval=0.01, stop=0.01, seed=2, capacity=500)
    sim = wd.Simulation(scene, device=device, expected_impact_speed=1.0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sim.run(0.011)
    placed = factory.inserted
    assert 30 < placed < 200 and factory.shortfall == 200 - placed
    assert any("no free spot" in str(w.message) for w in caught)
    active = sim.active()
    x = sim.positions()[active]
    r = sim.model.particle_radius.numpy()[active]
    owner = sim.model.bodies.host["sphere_body"][active]
    assert len(x) == 3 * placed
    assert np.all(x - r[:, None] >= lo - 1e-7) and np.all(x + r[:, None] <= hi + 1e-7)
    d = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=2)
    apart = owner[:, None] != owner[None, :]
    assert np.all(d[apart] >= (r[:, None] + r[None, :])[apart] - 1e-6)
    assert len(sim.contacts()) == 0


def test_reserved_clumps_wait_parked_and_removed_slots_are_reused(device):
    """40 clump slots for 100 clumps over 1 s (about 30 are in flight at once): reserved clumps are not integrated (gravity does
    not move them), removed clumps go whole and their slots take new clumps."""
    rock = wd.shapes.rock3(0.01)
    sim, factory = falling_clumps(device, rock, particles_per_second=100.0, stop=1.0, capacity=40)
    parked = sim.clump_positions()
    sim.run(0.05)
    waiting = ~sim.clump_active()
    assert waiting.sum() == 40 - 5
    np.testing.assert_array_equal(sim.clump_positions()[waiting], parked[waiting])
    assert np.all(sim.clump_velocities()[waiting] == 0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the slots must suffice: falling clumps free them in time
        sim.run(1.35)
    removed, removed_mass = sim.removed()["bin"]
    assert factory.inserted == 100 and removed == 100
    assert removed_mass == pytest.approx(100 * rock.mass_properties(DENSITY).mass, rel=1e-6)
    assert not sim.clump_active().any() and not sim.active().any()
    assert sim.energy().potential == 0.0  # parked clumps count for nothing


def test_clump_factory_with_sphere_factory_and_placed_clumps(device):
    """Sphere and clump factories share nothing: sphere slots never take a clump's spheres."""
    mat = soft_rock()
    scene = wd.Scene()
    scene.add_clump(wd.shapes.pair(0.01), (0.5, 0.0, 0.5), mat)
    region = wd.Region.box((-0.15, -0.15, 0.0), (0.15, 0.15, 0.1))
    spheres = scene.add_factory(region, mat, wd.Fixed(0.008), particles_per_second=100.0, stop=0.5, seed=1,
                                capacity=60)
    rocks = scene.add_factory(region, mat, None, template=wd.shapes.tetra4(0.006), particles_per_second=100.0,
                              stop=0.5, seed=2)
    sim = wd.Simulation(scene, device=device, expected_impact_speed=3.0)
    sim.run(0.3)
    assert spheres.inserted == 30 and rocks.inserted == 30
    body = sim.model.bodies.host["sphere_body"]
    active = sim.active()
    assert (active & (body < 0)).sum() == 30  # free spheres
    assert sim.clump_active().sum() == 31 and (active & (body >= 0)).sum() == 2 + 4 * 30
    r = sim.model.particle_radius.numpy()
    assert np.allclose(r[active & (body < 0)], 0.008)


def test_clump_factory_restart_is_bit_identical(tmp_path):
    """On the CPU (CUDA atomics order removal sums differently: there a restart is within rounding)."""
    from warpdem.checkpoint import load_checkpoint, save_checkpoint

    device = "cpu"

    sizes = wd.Uniform(0.008, 0.012)

    def build():
        return falling_clumps(device, wd.shapes.rock3(0.01), sizes, kg_per_second=1.0, capacity=40)[0]

    reference = build()
    reference.run(0.3)
    path = save_checkpoint(reference, tmp_path / "clumps.h5")
    reference.run(0.5)
    restarted = build()
    load_checkpoint(restarted, path)
    restarted.run(0.5)
    for name in ("positions", "orientations", "angular_momenta", "velocities"):
        np.testing.assert_array_equal(getattr(restarted.state.bodies, name).numpy(),
                                      getattr(reference.state.bodies, name).numpy())
    np.testing.assert_array_equal(restarted.state.positions.numpy(), reference.state.positions.numpy())
    np.testing.assert_array_equal(restarted.clump_masses(), reference.clump_masses())
    assert restarted.removed() == reference.removed()
    assert restarted.energy().total == reference.energy().total


def test_clump_factory_input_errors():
    mat = soft_rock()
    scene = wd.Scene()
    region = wd.Region.box((0, 0, 0), (0.1, 0.1, 0.1))
    with pytest.raises(ValueError, match="add_factory.template"):
        scene.add_factory(region, mat, None, template="rock3", particles_per_second=10.0, stop=1.0)
    with pytest.raises(ValueError, match="add_factory.sizes"):
        scene.add_factory(region, mat, None, particles_per_second=10.0, stop=1.0)
    # the rock's bounding radius (1.69 r) must fit the region, not only its sphere radius
    with pytest.raises(ValueError, match="bounding radius"):
        scene.add_factory(region, mat, None, template=wd.shapes.rock3(0.04), particles_per_second=10.0, stop=1.0)
    scene.add_factory(region, mat, None, template=wd.shapes.rock3(0.025), particles_per_second=10.0, stop=1.0)


def poured_pile(shape, device, *, count=200, seed=3):
    """Pour ``count`` particles at 200/s from one factory into a slot three diameters wide
    (quasi-2-D: planes at y = -/+ W/2, floor at z = 0, end walls at x = -/+ 0.25 m); after 0.6 s
    of settling, return the pile's slope angle [deg] and height [m].

    Friction is static only (mu = 0.5 for every contact, rolling friction 0): the type-A rolling
    torque has no static range, so a pile leaning on it would creep (see tests/test_clumps.py).
    The angle: the top of the pile in columns one diameter wide, fitted by a line against |x|
    over the columns between 20 % and 85 % of the peak height (both flanks together).
    """
    mat = wd.Material(density=DENSITY, shear_modulus=2.0e6, poisson_ratio=0.25, restitution=0.3,
                      static_friction=0.5, rolling_friction=0.0)
    rock = wd.shapes.rock3(0.004)
    r_eq = (3.0 * rock.volume / (4.0 * math.pi)) ** (1.0 / 3.0)  # spheres of the rock's volume
    width, half_length = 6.0 * r_eq, 0.25
    scene = wd.Scene()
    scene.add_plane((0, 0, 0), (0, 0, 1), mat)
    scene.add_plane((0, -width / 2, 0), (0, 1, 0), mat)
    scene.add_plane((0, width / 2, 0), (0, -1, 0), mat)
    scene.add_plane((-half_length, 0, 0), (1, 0, 0), mat)
    scene.add_plane((half_length, 0, 0), (-1, 0, 0), mat)
    region = wd.Region.box((-0.02, -width / 2 + 5e-4, 0.10), (0.02, width / 2 - 5e-4, 0.13))
    rate = dict(particles_per_second=200.0, stop=count / 200.0, seed=seed, interval=0.01)
    if shape == "rock3":
        scene.add_factory(region, mat, None, template=rock, **rate)
    else:
        scene.add_factory(region, mat, wd.Fixed(r_eq), **rate)
    sim = wd.Simulation(scene, device=device, rayleigh_fraction=0.25)
    sim.run(count / 200.0 + 0.6)
    active = sim.active()
    x = sim.positions()[active]
    top = x[:, 2] + sim.model.particle_radius.numpy()[active]
    column = np.floor(x[:, 0] / (2.0 * r_eq)).astype(int)
    ids = np.unique(column)
    height = np.array([top[column == k].max() for k in ids])
    centre = (ids + 0.5) * 2.0 * r_eq
    peak = height.max()
    flank = (height > 0.2 * peak) & (height < 0.85 * peak)
    slope = np.polyfit(np.abs(centre[flank]), height[flank], 1)[0]
    assert flank.sum() >= 4, "too few columns on the flanks to fit a slope"
    return math.degrees(math.atan(-slope)), peak


@pytest.mark.filterwarnings("ignore")
def test_rock_pile_stands_steeper_than_sphere_pile(device):
    """The same factory (region, rate, seed 3) pours 200 spheres or 200 three-sphere rocks of the
    same volume and friction: the rocks interlock and stand steeper. Measured on the CPU: spheres
    3.6 deg (they roll: no rolling friction), rocks 26.5 deg; seeds 5 and 11 gave 4.8 / 22.2 and
    4.3 / 19.3 deg."""
    spheres, spheres_height = poured_pile("sphere", device)
    rocks, rocks_height = poured_pile("rock3", device)
    assert rocks > spheres + 10.0
    assert rocks > 15.0
    assert rocks_height > 1.2 * spheres_height


def test_factory_clumps_in_outputs_carry_orientation_and_scale(tmp_path):
    """Scaled, randomly turned rocks from a factory: the run file lists one row per live rock with
    its orientation and bounding radius, and /scene/templates holds the rock's spheres, so the
    spheres drawn from a row (prototype scaled by radius / bounding radius, turned, moved) are
    where the simulation has them; USD scales each rock's prototype the same way."""
    from warpdem.output import Recorder, RunFile

    rock = wd.shapes.rock3(0.01)
    sim, factory = falling_clumps("cpu", rock, wd.Uniform(0.008, 0.012), particles_per_second=100.0, stop=0.3,
                                  gravity=-2.0)
    try:
        import pxr  # noqa: F401  (usd-core: the USD part runs where it is installed)

        usd = True
    except ImportError:
        usd = False
    with Recorder(sim, frame_interval=0.1, hdf5=tmp_path / "run.h5", usd=tmp_path / "run.usda" if usd else None,
                  fps=10.0) as rec:
        rec.run(0.3)
    on = np.flatnonzero(sim.clump_active())
    assert len(on) == factory.inserted == 30
    with RunFile(tmp_path / "run.h5") as run:
        frame = run.frame(run.frame_count - 1)
        import h5py

        with h5py.File(tmp_path / "run.h5", "r") as f:
            t1 = f["scene/templates/T1"]
            offsets, radii, bounding = t1["offsets"][()], t1["radii"][()], float(t1.attrs["bounding_radius"])
    assert len(frame["id"]) == 30 and np.all(frame["template"] == 1)
    np.testing.assert_array_equal(frame["orientation"], sim.clump_orientations()[on].astype(np.float32))
    bodies = sim.model.bodies
    first = bodies.first_sphere.numpy()
    xs = sim.positions()
    for row in range(0, 30, 7):
        b = on[row]
        scale = frame["radius"][row] / bounding
        drawn = frame["position"][row] + (scale * offsets) @ rotation_matrix(frame["orientation"][row]).T
        np.testing.assert_allclose(drawn, xs[first[b]:first[b] + 3], atol=2e-6)
        np.testing.assert_allclose(scale * radii, sim.model.particle_radius.numpy()[first[b]:first[b] + 3], rtol=1e-5)
    if usd:
        from pxr import Usd, UsdGeom

        stage = Usd.Stage.Open(str(tmp_path / "run.usda"))
        inst = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Particles"))
        code = inst.GetScalesAttr().GetTimeSamples()[-1]
        scales = np.array(inst.GetScalesAttr().Get(code))[:, 0]
        np.testing.assert_allclose(scales, frame["radius"] / bounding, rtol=1e-5)
        assert np.ptp(scales) > 0.1  # the sizes differ


def test_domain_box_removes_placed_clumps_whole_by_their_centre_of_mass(device):
    """Three rocks without gravity: one flies out of the domain box (removed whole, counted once
    with its mass), one sits with a sphere outside the box but its centre of mass inside (kept,
    all three spheres live), one stays inside."""
    mat = soft_rock()
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    rock = wd.shapes.rock3(0.01)
    # body x along world x: the rock's spheres reach 0.0069 + 0.01 m beyond its centre of mass
    scene.add_clumps(rock, [(0.0, 0.0, 0.0), (0.195, 0.0, 0.0), (0.0, 0.1, 0.0)], mat,
                     velocities=[(0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 2.0, 0.0)])
    scene.set_domain((-0.2, -0.2, -0.2), (0.2, 0.2, 0.2))
    sim = wd.Simulation(scene, device=device, expected_impact_speed=2.0)
    assert sim.positions()[:, 0].max() > 0.2, "a sphere of the second rock starts outside the box"
    sim.run(0.1)
    mass = sim.clump_masses()
    assert sim.removed()["domain"][0] == 1
    assert sim.removed()["domain"][1] == pytest.approx(mass[2], rel=1e-6)
    np.testing.assert_array_equal(sim.clump_active(), [True, True, False])
    np.testing.assert_array_equal(sim.active(), [True] * 6 + [False] * 3)
    e = sim.energy()
    assert e.kinetic == pytest.approx(0.0, abs=1e-12) and e.potential == 0.0


def test_inserted_clumps_carry_the_factory_velocity_and_spin(device):
    """No gravity, no contacts: each rock keeps the factory's velocity; its spin about a random
    axis of the body precesses, but its world angular momentum and kinetic energy stay those of
    the factory's spin at insertion, and its spheres move as v + omega x r."""
    mat = soft_rock()
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    v, w = np.array([0.5, -0.2, 0.1]), np.array([3.0, -7.0, 11.0])
    scene.add_factory(wd.Region.box((-0.2, -0.2, -0.2), (0.2, 0.2, 0.2)), mat, None, template=wd.shapes.rock3(0.01),
                      particles_per_second=1000.0, interval=0.01, stop=0.01, seed=9, velocity=v, angular_velocity=w)
    sim = wd.Simulation(scene, device=device, expected_impact_speed=1.0)
    sim.run(0.0101)
    on = np.flatnonzero(sim.clump_active())
    assert len(on) == 10
    inertia = sim.model.bodies.inertia.numpy().astype(np.float64)[on]
    q0 = sim.clump_orientations()[on]
    w_body = np.array([rotation_matrix(q).T @ w for q in q0])
    l0 = np.array([rotation_matrix(q) @ (i * wb) for q, i, wb in zip(q0, inertia, w_body)])
    e0 = 0.5 * np.sum(inertia * w_body**2)
    sim.run(0.05)
    np.testing.assert_allclose(sim.clump_velocities()[on], np.tile(v, (10, 1)), rtol=1e-6)
    q1, w1 = sim.clump_orientations()[on], sim.clump_angular_velocities()[on]
    l1 = np.array([rotation_matrix(q) @ (i * (rotation_matrix(q).T @ wk)) for q, i, wk in zip(q1, inertia, w1)])
    np.testing.assert_allclose(l1, l0, rtol=1e-4, atol=1e-4 * np.abs(l0).max())
    assert sim.energy().kinetic_rotational == pytest.approx(e0, rel=1e-4)
    assert not np.allclose(w1, w, rtol=1e-2), "an asymmetric rock's spin precesses"
    bodies = sim.model.bodies
    first = bodies.first_sphere.numpy()
    xs, vs = sim.positions(), sim.velocities()
    xb = sim.clump_positions()
    for b, wk in zip(on, w1):
        rows = slice(first[b], first[b] + 3)
        np.testing.assert_allclose(vs[rows], v + np.cross(wk, xs[rows] - xb[b]), atol=1e-5)
