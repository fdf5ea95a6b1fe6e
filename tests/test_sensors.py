"""Sensors against closed forms: ballistic streams, resting stacks, a dropped sphere."""

import math

import numpy as np
import pytest

import warpdem as wd
from warpdem.output import Recorder, RunFile
from warpdem.sensors import (ContactForceSensor, MassFlowSensor, VelocityGridSensor, WallLoadSensor,
                             contact_statistics)

MAT = dict(density=2000.0, youngs_modulus=1.0e7, poisson_ratio=0.3, restitution=0.5, static_friction=0.5)


def stream_simulation(speed=2.0, spacing=0.01, count=40, radius=0.002):
    """Two columns of spheres moving down at ``speed`` without touching (no gravity)."""
    mat = wd.Material(**MAT)
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    z = 0.02 + spacing * np.arange(count)
    inside = np.stack([np.zeros(count), np.zeros(count), z], axis=1)
    outside = inside + [0.05, 0.0, 0.0]
    scene.add_spheres(np.concatenate([inside, outside]), radius, mat, velocities=(0.0, 0.0, -speed))
    return wd.Simulation(scene, device="cpu", dt=2e-5)


def test_mass_flow_of_a_ballistic_stream():
    """Flow m v / s through z = 0, counted only inside the bounds; t/h = 3.6 kg/s."""
    speed, spacing, count = 5.0, 0.0103, 40
    sim = stream_simulation(speed, spacing, count)
    mass = float(sim.model.host["mass"][0])
    sensor = MassFlowSensor((0, 0, 0), (0, 0, -1), lower=(-0.01, -0.01, -0.01), upper=(0.01, 0.01, 0.01))
    everything = MassFlowSensor((0, 0, 0), (0, 0, -1), name="all")
    up = MassFlowSensor((0, 0, 0), (0, 0, 1), name="up")
    sensors = [sensor, everything, up]
    for s in sensors:
        s.update(sim)
    rates, totals = [], []
    for _ in range(10):
        for _ in range(10):
            sim.step(20)
            for s in sensors:
                s.update(sim)
        out = [s.record(sim) for s in sensors]
        rates.append(out[0]["mass_flow_kg_s"])
        totals.append((out[0]["mass_total_kg"], out[1]["mass_total_kg"], out[2]["mass_total_kg"]))
        assert out[0]["mass_flow_t_h"] == pytest.approx(3.6 * out[0]["mass_flow_kg_s"])
    crossed = int(np.sum(0.02 + spacing * np.arange(count) - speed * sim.time < 0.0))
    assert crossed >= 15
    assert totals[-1][0] == pytest.approx(crossed * mass)
    assert totals[-1][1] == pytest.approx(2 * crossed * mass)
    assert totals[-1][2] == pytest.approx(-2 * crossed * mass)  # against the normal: negative
    steady = np.mean(rates[2:])  # the stream reaches the plane after 0.01 s
    assert steady == pytest.approx(mass * speed / spacing, rel=0.1)
    # averaged over whole particles crossed, the rate is exact
    first = next(k for k, r in enumerate(rates) if r > 0)
    window = (len(rates) - first) * 200 * sim.dt
    assert sum(rates[first:]) * window / (len(rates) - first) == pytest.approx(totals[-1][0], rel=1e-9)


def test_velocity_grid_means_per_box():
    mat = wd.Material(**MAT)
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    centers = [(0.01, 0.01, 0.01), (0.015, 0.012, 0.01), (0.03, 0.01, 0.01)]
    radii = [0.001, 0.002, 0.001]
    velocities = [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, -2.0)]
    for c, r, v in zip(centers, radii, velocities):
        scene.add_sphere(c, r, mat, velocity=v)
    sim = wd.Simulation(scene, device="cpu", dt=1e-6)
    sensor = VelocityGridSensor((0, 0, 0), (0.04, 0.02, 0.02), (2, 1, 1))
    sensor.update(sim)
    sim.step(5)
    sensor.update(sim)
    out = sensor.record(sim)
    m = sim.model.host["mass"]
    expected = (m[0] * np.array(velocities[0]) + m[1] * np.array(velocities[1])) / (m[0] + m[1])
    np.testing.assert_allclose(out["velocity"][0, 0, 0], expected, rtol=1e-5)
    np.testing.assert_allclose(out["velocity"][1, 0, 0], velocities[2], rtol=1e-5)
    np.testing.assert_allclose(out["particle_count"][:, 0, 0], [2, 1])
    np.testing.assert_allclose(out["speed"][1, 0, 0], 2.0, rtol=1e-5)
    empty = VelocityGridSensor((1, 1, 1), (2, 2, 2), (1, 1, 1)).record(sim)
    assert np.all(np.isnan(empty["velocity"])) and empty["particle_count"][0, 0, 0] == 0


def resting_stacks(radii, g=9.81):
    """Stacks of two spheres of equal radius on a floor, close to equilibrium."""
    mat = wd.Material(**{**MAT, "restitution": 0.2})
    scene = wd.Scene(gravity=(0.0, 0.0, -g))
    scene.add_plane((0, 0, 0), (0, 0, 1), mat)
    for k, r in enumerate(radii):
        x = 0.05 * k
        scene.add_sphere((x, 0.0, r), r, mat)
        scene.add_sphere((x, 0.0, 3 * r), r, mat)
    return wd.Simulation(scene, device="cpu", rayleigh_fraction=0.2)


def test_contact_force_statistics_of_resting_stacks(tmp_path):
    """Top on bottom carries m g, bottom on floor 2 m g; mean and 95th percentile follow."""
    radii = [0.004, 0.005, 0.006, 0.007]
    sim = resting_stacks(radii)
    sensor = ContactForceSensor()
    with Recorder(sim, frame_interval=0.05, hdf5=tmp_path / "run.h5", sensors=[sensor], ledger=False) as rec:
        rec.run(0.3)
    weights = np.array([sim.model.host["mass"][2 * k] * 9.81 for k in range(len(radii))])
    with RunFile(tmp_path / "run.h5") as run:
        s = run.sensors()["contact_forces"]
    assert s["particle_particle_count"][-1] == 4 and s["particle_geometry_count"][-1] == 4
    assert s["particle_particle_normal_mean"][-1] == pytest.approx(weights.mean(), rel=0.01)
    assert s["particle_geometry_normal_mean"][-1] == pytest.approx(2 * weights.mean(), rel=0.01)
    assert s["particle_particle_normal_p95"][-1] == pytest.approx(np.percentile(weights, 95), rel=0.01)
    assert s["particle_geometry_normal_max"][-1] == pytest.approx(2 * weights.max(), rel=0.01)
    assert s["particle_geometry_total_mean"][-1] == pytest.approx(2 * weights.mean(), rel=0.01)
    assert math.isnan(contact_statistics(np.zeros(0))["mean"])


def test_wall_load_of_a_dropped_sphere():
    """Impact energy 1/2 m v^2 with v = sqrt(2 g h) on the floor; then the mean force is m g there only."""
    mat = wd.Material(**{**MAT, "restitution": 0.1})
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    scene.add_box((-0.05, -0.05, 0.0), (0.05, 0.05, 0.2), mat)
    r, h = 0.005, 0.02
    scene.add_sphere((0.0, 0.0, r + h), r, mat)
    sim = wd.Simulation(scene, device="cpu", rayleigh_fraction=0.1)
    sensor = WallLoadSensor.planes(sim)
    assert sensor.element_count == 6
    sensor.update(sim)
    impacts = np.zeros(6)
    for _ in range(100):
        for _ in range(10):
            sim.step(5)
            sensor.update(sim)
        out = sensor.record(sim)
        impacts += out["impact_energy"]
    m = float(sim.model.host["mass"][0])
    floor = 4  # add_box: planes (x lo, x hi, y lo, y hi, z lo, z hi)
    v = math.sqrt(2 * 9.81 * h)
    assert impacts[floor] >= 0.5 * m * v * v * 0.97  # the first impact, and small rebounds
    assert impacts[floor] <= 0.5 * m * v * v * 1.05
    assert np.all(np.delete(impacts, floor) == 0.0)
    assert out["normal_force_mean"][floor] == pytest.approx(m * 9.81, rel=0.01)
    assert out["normal_force_peak"][floor] >= out["normal_force_mean"][floor]
    assert np.all(np.delete(out["normal_force_mean"], floor) == 0.0)


def test_sensor_input_errors():
    with pytest.raises(ValueError, match="MassFlowSensor.normal"):
        MassFlowSensor((0, 0, 0), (0, 0, 0))
    with pytest.raises(ValueError, match="both lower and upper"):
        MassFlowSensor((0, 0, 0), (0, 0, 1), lower=(0, 0, 0))
    with pytest.raises(ValueError, match="upper must exceed lower"):
        VelocityGridSensor((0, 0, 0), (1, 0, 1))
    with pytest.raises(ValueError, match=r"cells\[1\]"):
        VelocityGridSensor((0, 0, 0), (1, 1, 1), (2, 0, 2))
    with pytest.raises(ValueError, match="kind"):
        WallLoadSensor("belt", 3)
    with pytest.raises(ValueError, match="element_count"):
        WallLoadSensor("plane", 0)
    with pytest.raises(ValueError, match="sensor name"):
        ContactForceSensor(name="a/b")


def test_mass_flow_counts_each_rock_once():
    """A ballistic stream of 3-sphere rocks through a plane: each rock adds its mass and one
    particle, whichever of its spheres cross first (each sphere carries a third)."""
    mat = wd.Material(**MAT)
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    rock = wd.shapes.rock3(0.002)
    count, spacing, speed = 12, 0.012, 5.0
    positions = [(0.0, 0.0, 0.02 + spacing * k) for k in range(count)]
    orientations = wd.clumps.random_orientations(count, np.random.default_rng(0))
    scene.add_clumps(rock, positions, mat, orientations=orientations, velocities=[(0.0, 0.0, -speed)] * count)
    sim = wd.Simulation(scene, rayleigh_fraction=0.2, device="cpu")
    sensor = MassFlowSensor((0, 0, 0), (0, 0, -1))
    sensor.update(sim)
    while sim.time < 0.03:
        sim.step(10)
        sensor.update(sim)
    out = sensor.record(sim)
    centres = sim.clump_positions()[:, 2]
    passed_fully = int(np.sum(centres < -0.006))  # every sphere of these rocks is below the plane
    untouched = int(np.sum(centres > 0.006))
    assert passed_fully >= 5 and passed_fully + untouched >= count - 2
    rock_mass = float(sim.clump_masses()[0])
    assert out["mass_total_kg"] >= passed_fully * rock_mass * (1 - 1e-9)
    assert out["mass_total_kg"] <= (count - untouched) * rock_mass * (1 + 1e-9)
    assert passed_fully - 1e-9 <= out["particles_total"] <= count - untouched + 1e-9
