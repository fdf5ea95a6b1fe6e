"""Conveyor belts against closed forms: a sphere dropped on a running belt, the head pulley's
surface velocity, and the projectile path of material leaving a fast belt."""

import math

import numpy as np
import pytest

import warpdem as wd

RADIUS = 0.01  # [m]
DENSITY = 2500.0  # [kg/m^3]
G = 9.81  # [m/s^2]
BELT_SPEED = 2.0  # [m/s]


def rock(friction=0.5, rolling=0.0):
    return wd.Material(density=DENSITY, shear_modulus=1.0e7, poisson_ratio=0.25, restitution=0.3,
                       static_friction=friction, rolling_friction=rolling)


def resting_overlap(material):
    e_star = material.youngs_modulus / (2.0 * (1.0 - material.poisson_ratio**2))
    mass = DENSITY * 4.0 / 3.0 * math.pi * RADIUS**3
    return (mass * G / (4.0 / 3.0 * e_star * math.sqrt(RADIUS))) ** (2.0 / 3.0)


def record(sim, duration, every):
    """Times [s], centre velocities and spins of particle 0 every ``every`` [s]."""
    t, v, w, x = [], [], [], []
    while sim.time < duration:
        sim.run(every)
        t.append(sim.time)
        v.append(sim.velocities()[0])
        w.append(sim.angular_velocities()[0])
        x.append(sim.positions()[0])
    return np.array(t), np.array(v), np.array(w), np.array(x)


def test_dropped_sphere_slides_then_rolls_at_belt_speed(device):
    """Sliding phase: dv/dt = mu g, d(omega)/dt = -5/2 (mu - mu_r) g / r (rolling resistance opposes
    the spin), until the contact point moves with the belt, at v1 = mu V / (mu + 5/2 (mu - mu_r))
    (2/7 V without rolling resistance); the sphere then rolls, and rolling resistance speeds the
    centre up at 5/7 mu_r g until it rides at the belt speed V."""
    mu, mu_r = 0.5, 0.2
    mat = rock(mu, mu_r)
    scene = wd.Scene()
    belt = scene.add_conveyor(length=3.0, width=0.3, speed=BELT_SPEED, head_pulley_radius=0.1, material=mat)
    assert belt.belt.name == "conveyor.belt" and belt.surfaces["conveyor.belt"] is belt.belt
    scene.add_sphere((0.2, 0.0, RADIUS + 0.001), RADIUS, mat)
    sim = wd.Simulation(scene, device=device)
    t, v, w, _ = record(sim, 1.3, 0.005)
    vx = v[:, 0]
    contact_speed = vx - RADIUS * w[:, 1]  # x-velocity of the sphere's lowest point
    v1 = mu * BELT_SPEED / (mu + 2.5 * (mu - mu_r))
    # sliding: slope mu g
    sliding = (vx > 0.1) & (vx < 0.9 * v1)
    assert np.polyfit(t[sliding], vx[sliding], 1)[0] == pytest.approx(mu * G, rel=0.02)
    assert np.polyfit(t[sliding], w[sliding, 1], 1)[0] == pytest.approx(-2.5 * (mu - mu_r) * G / RADIUS, rel=0.02)
    # end of sliding: the contact point moves at belt speed from v = v1 on
    stuck = np.argmax(contact_speed > 0.995 * BELT_SPEED)
    assert vx[stuck] == pytest.approx(v1, rel=0.02)
    assert np.all(np.abs(contact_speed[stuck + 1:] - BELT_SPEED) < 0.01 * BELT_SPEED)
    # rolling phase: slope 5/7 mu_r g, up to the belt speed
    rolling = (vx > v1 + 0.1) & (vx < 0.9 * BELT_SPEED)
    assert np.polyfit(t[rolling], vx[rolling], 1)[0] == pytest.approx(5.0 / 7.0 * mu_r * G, rel=0.02)
    assert vx[-1] == pytest.approx(BELT_SPEED, rel=0.01)
    assert abs(w[-1, 1]) * RADIUS < 0.01 * BELT_SPEED
    # closed-form time from first touch to belt speed
    touch = t[np.argmax(vx > 0.0)]
    reach = t[np.argmax(vx > 0.99 * BELT_SPEED)] - touch
    expected = v1 / (mu * G) + (0.99 * BELT_SPEED - v1) / (5.0 / 7.0 * mu_r * G)
    assert reach == pytest.approx(expected, abs=0.02)


def test_frictionless_belt_does_not_carry_the_sphere(device):
    mat = rock(friction=0.0)
    scene = wd.Scene()
    scene.add_conveyor(length=1.0, width=0.3, speed=BELT_SPEED, head_pulley_radius=0.1, material=mat)
    scene.add_sphere((0.2, 0.0, RADIUS + 0.001), RADIUS, mat)
    sim = wd.Simulation(scene, device=device)
    sim.run(0.2)
    v = sim.velocities()[0]
    assert abs(v[0]) < 1e-6 and abs(v[1]) < 1e-6
    assert sim.positions()[0, 2] == pytest.approx(RADIUS - resting_overlap(mat), abs=2 * resting_overlap(mat))


def test_head_pulley_surface_moves_at_omega_cross_r(device):
    """A sphere at rest touching the pulley at angle phi from its top feels sliding friction mu F_n
    along the surface velocity there, V (cos phi d - sin phi up)."""
    mu = 0.4
    mat = rock(friction=mu)
    radius = 0.1
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    belt = scene.add_conveyor(length=0.5, width=0.3, speed=BELT_SPEED, head_pulley_radius=radius, material=mat,
                              incline=10.0, resolution=0.005)
    phis = np.radians([20.0, 55.0, 90.0, 130.0])
    d, up = belt.direction, belt.up
    overlap = 1.0e-4  # the facets' sagitta is 1e-5 m
    centers = [belt.head_pulley_center + (radius + RADIUS - overlap) * (math.cos(p) * up + math.sin(p) * d)
               + 0.08 * (k - 1.5) * belt.lateral for k, p in enumerate(phis)]
    scene.add_spheres(centers, RADIUS, mat)
    sim = wd.Simulation(scene, device=device)
    c = sim.contacts()
    assert list(c.kind) == ["mesh"] * 4
    order = np.argsort(c.first)
    for k, p in enumerate(phis):
        j = order[k]
        surface_velocity = BELT_SPEED * (math.cos(p) * d - math.sin(p) * up)
        ft = c.tangential_force[j]
        fn = np.linalg.norm(c.normal_force[j])
        assert np.linalg.norm(ft) == pytest.approx(mu * fn, rel=1e-3)
        np.testing.assert_allclose(ft / np.linalg.norm(ft), surface_velocity / BELT_SPEED, atol=0.03)


@pytest.mark.parametrize("incline", [0.0, 15.0])
def test_material_leaves_a_fast_belt_on_the_projectile_path(device, incline):
    """v^2 / (g R) > 1 at the head pulley: the particle leaves from the pulley's top with the belt
    velocity and follows x = x0 + V d t, z = z0 + V d_z t - g t^2 / 2."""
    speed, pulley = 3.0, 0.1
    assert speed**2 / (G * (pulley + RADIUS)) > 1.0
    mat = rock(friction=0.6, rolling=0.5)  # mu_r > tan(incline): no rolling back on the incline
    scene = wd.Scene()
    belt = scene.add_conveyor(length=0.6, width=0.3, speed=speed, head_pulley_radius=pulley, material=mat,
                              incline=incline)
    delta = resting_overlap(mat)
    start = belt.point(0.4, 0.0, RADIUS - delta)
    scene.add_sphere(start, RADIUS, mat, velocity=speed * belt.direction)
    sim = wd.Simulation(scene, device=device, expected_impact_speed=1.0)
    t, v, _, x = record(sim, 0.35, 0.002)
    launch = belt.discharge_point + (RADIUS - delta) * belt.up
    heading = np.array([1.0, 0.0, 0.0])
    along = (x - launch) @ heading
    flight = along / (speed * belt.direction @ heading)
    free = (flight > 0.02) & (flight < 0.25)
    assert free.sum() > 50
    predicted_z = launch[2] + speed * belt.direction[2] * flight - 0.5 * G * flight**2
    drop = launch[2] - predicted_z[free]
    error = np.abs(x[free, 2] - predicted_z[free])
    assert np.all(error < 1.0e-3 + 0.01 * np.abs(drop)), f"largest deviation {1000 * error.max():.2f} mm"
    # the particle cleared the pulley (never touched it after the top)
    clearance = np.linalg.norm((x[free] - belt.head_pulley_center)[:, [0, 2]], axis=1)
    assert np.all(clearance > pulley + RADIUS)


def test_conveyor_builder_checks_and_troughed_geometry():
    mat = rock()
    scene = wd.Scene()
    conveyor = scene.add_conveyor(length=2.0, width=0.6, speed=2.0, head_pulley_radius=0.2, material=mat,
                                  trough_angle=30.0, skirts=wd.Skirts(length=0.8, height=0.2), name="feed")
    names = set(conveyor.surfaces)
    assert names == {"feed.belt", "feed.skirt_left", "feed.skirt_right", "feed.tail_plate"}
    # the wings rise by (W/3) sin(trough) at the tail and flatten before the pulley
    assert conveyor.belt.upper[2] == pytest.approx(0.2 * math.sin(math.radians(30.0)), rel=1e-6)
    assert conveyor.flat_width == pytest.approx(0.2)
    np.testing.assert_allclose(conveyor.discharge_point, [2.0, 0.0, 0.0], atol=1e-12)
    region = conveyor.feed_region(0.1, 0.3, height=0.1)
    np.testing.assert_allclose(region.half_extents, [0.15, 0.1, 0.05])
    with pytest.raises(ValueError, match="add_conveyor.width"):
        scene.add_conveyor(length=1.0, width=-1.0, speed=1.0, head_pulley_radius=0.1, material=mat, name="x")
    with pytest.raises(ValueError, match="add_conveyor.trough_angle"):
        scene.add_conveyor(length=1.0, width=0.5, speed=1.0, head_pulley_radius=0.1, material=mat, trough_angle=70,
                           name="y")
    with pytest.raises(ValueError, match="already exists"):
        scene.add_conveyor(length=1.0, width=0.5, speed=1.0, head_pulley_radius=0.1, material=mat, name="feed")
    with pytest.raises(ValueError, match="feed_region.start"):
        conveyor.feed_region(1.9, 0.3)


def test_belt_work_on_a_sphere_it_brings_up_to_rolling(device):
    """Sliding ends at v = 2/7 V: the belt has done W = mu m g V t1 = 2/7 m V^2 of work, of which
    the sphere keeps 1/7 m V^2 as kinetic energy and sliding dissipates the other 1/7 m V^2."""
    mat = rock(friction=0.5)
    scene = wd.Scene()
    scene.add_conveyor(length=1.5, width=0.3, speed=BELT_SPEED, head_pulley_radius=0.1, material=mat)
    scene.add_sphere((0.2, 0.0, RADIUS - resting_overlap(mat)), RADIUS, mat)
    sim = wd.Simulation(scene, device=device)
    sim.run(0.2)  # sliding lasts 2 V / (7 mu g) = 0.117 s
    mass = DENSITY * 4.0 / 3.0 * math.pi * RADIUS**3
    reference = mass * BELT_SPEED**2
    work = float(sim.state.wall_work.numpy()[0])
    e = sim.energy()
    assert work == pytest.approx(2.0 / 7.0 * reference, rel=0.02)
    assert e.kinetic == pytest.approx(1.0 / 7.0 * reference, rel=0.02)
    assert e.dissipated_sliding == pytest.approx(1.0 / 7.0 * reference, rel=0.03)
