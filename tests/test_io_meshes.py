"""Mesh walls in the outputs: geometry in the run file and the USD stage, moving walls animated,
wall load per mesh wall."""

import numpy as np
import pytest

import warpdem as wd
from warpdem.output import Recorder, RunFile
from warpdem.sensors import WallLoadSensor

MAT = dict(density=2500.0, shear_modulus=1.0e7, poisson_ratio=0.25, restitution=0.3, static_friction=0.5)


def floor_mesh(size=0.2, n=4):
    """A square floor at z = 0 split into 2 n^2 triangles."""
    g = np.linspace(-size / 2, size / 2, n + 1)
    x, y = np.meshgrid(g, g, indexing="ij")
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    faces = []
    for i in range(n):
        for j in range(n):
            a, b, c, d = i * (n + 1) + j, (i + 1) * (n + 1) + j, (i + 1) * (n + 1) + j + 1, i * (n + 1) + j + 1
            faces += [(a, b, c), (a, c, d)]
    return vertices, np.array(faces)


def mesh_scene():
    mat = wd.Material(**MAT)
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    scene.add_mesh(floor_mesh(), mat, name="floor")
    paddle = floor_mesh(0.05, 1)
    scene.add_mesh((paddle[0] + [0.0, 0.0, 0.3], paddle[1]), mat, name="paddle", origin=(0.0, 0.0, 0.3),
                   linear_velocity=(0.1, 0.0, 0.0), angular_velocity=(0.0, 0.0, 2.0))
    r = 0.01
    scene.add_sphere((0.0, 0.0, r), r, mat)
    return wd.Simulation(scene, device="cpu", rayleigh_fraction=0.2), r


def test_meshes_in_run_file_and_usd(tmp_path):
    pytest.importorskip("pxr")
    from pxr import Gf, Usd, UsdGeom

    sim, r = mesh_scene()
    load = WallLoadSensor.meshes(sim)
    with Recorder(sim, frame_interval=0.02, hdf5=tmp_path / "run.h5", usd=tmp_path / "run.usda", fps=50.0,
                  sensors=[load]) as rec:
        rec.run(0.2)
    vertices, faces = floor_mesh()
    with RunFile(tmp_path / "run.h5") as run:
        group = run.file["scene/meshes"]
        assert set(group) == {"floor", "paddle"}
        np.testing.assert_allclose(group["floor/vertices"][()], vertices, atol=1e-7)
        np.testing.assert_array_equal(group["floor/faces"][()], faces)
        np.testing.assert_allclose(group["paddle"].attrs["angular_velocity"], [0.0, 0.0, 2.0])
        force = run.sensors()["mesh_load"]["normal_force_mean"]
        times = run.times
    mass = float(sim.model.host["mass"][0])
    assert force.shape == (len(times), 2)
    assert force[-1, 0] == pytest.approx(mass * 9.81, rel=0.01)  # the sphere rests on the floor
    assert np.all(force[:, 1] == 0.0)

    stage = Usd.Stage.Open(str(tmp_path / "run.usda"))
    floor = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Meshes/floor"))
    np.testing.assert_allclose(np.array(floor.GetPointsAttr().Get()), vertices, atol=1e-7)
    assert len(floor.GetFaceVertexIndicesAttr().Get()) == faces.size
    paddle = UsdGeom.Xformable(stage.GetPrimAtPath("/World/Meshes/paddle"))
    t = times[5]
    world = paddle.ComputeLocalToWorldTransform(Usd.TimeCode(t * 50.0))
    local = np.array(UsdGeom.Mesh(paddle.GetPrim()).GetPointsAttr().Get()[2], dtype=np.float64)
    moved = np.array(world.Transform(Gf.Vec3d(*local)))
    angle = 2.0 * t
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    expected = np.array([0.0, 0.0, 0.3]) + [0.1 * t, 0.0, 0.0] + rot @ local
    np.testing.assert_allclose(moved, expected, atol=1e-5)


def test_belt_speed_in_usd(tmp_path):
    pytest.importorskip("pxr")
    from pxr import Usd

    mat = wd.Material(**MAT)
    scene = wd.Scene()
    scene.add_conveyor(length=1.0, width=0.3, speed=2.5, head_pulley_radius=0.1, material=mat, name="feed")
    scene.add_sphere((0.2, 0.0, 0.02), 0.01, mat)
    sim = wd.Simulation(scene, device="cpu", rayleigh_fraction=0.2)
    with Recorder(sim, frame_interval=0.01, usd=tmp_path / "run.usda", ledger=False) as rec:
        rec.run(0.02)
    stage = Usd.Stage.Open(str(tmp_path / "run.usda"))
    belts = [p for p in stage.Traverse() if p.GetAttribute("warpdem:beltSpeed").IsValid()]
    assert len(belts) == 1 and belts[0].GetAttribute("warpdem:beltSpeed").Get() == pytest.approx(2.5)
    np.testing.assert_allclose(np.array(belts[0].GetAttribute("warpdem:beltDirection").Get()), [1.0, 0.0, 0.0],
                               atol=1e-6)


def test_wall_load_meshes_needs_meshes():
    mat = wd.Material(**MAT)
    scene = wd.Scene()
    scene.add_sphere((0, 0, 0), 0.01, mat)
    sim = wd.Simulation(scene, device="cpu")
    with pytest.raises(ValueError, match="no mesh walls"):
        WallLoadSensor.meshes(sim)


def test_triangle_load_finds_the_triangle_under_each_sphere():
    """Spheres resting on chosen triangles of a split floor: each triangle's mean force is the weight
    of the spheres on it; impacts land on those triangles only."""
    mat = wd.Material(**MAT)
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    vertices, faces = floor_mesh(0.2, 4)
    scene.add_mesh((vertices, faces), mat, name="floor")
    r = 0.006
    centroids = vertices[faces].mean(axis=1)
    chosen = [0, 9, 22]
    for k in chosen:
        scene.add_sphere((centroids[k, 0], centroids[k, 1], r + 0.002), r, mat)
    sim = wd.Simulation(scene, device="cpu", rayleigh_fraction=0.2)
    sensor = WallLoadSensor.triangles(sim)
    assert sensor.element_count == len(faces)
    sensor.update(sim)
    impacts = np.zeros(len(faces))
    for _ in range(30):
        for _ in range(5):
            sim.step(10)
            sensor.update(sim)
        out = sensor.record(sim)
        impacts += out["impact_energy"]
    weight = float(sim.model.host["mass"][0]) * 9.81
    expected = np.zeros(len(faces))
    expected[chosen] = weight
    np.testing.assert_allclose(out["normal_force_mean"], expected, rtol=0.01, atol=1e-9)
    assert np.all(impacts[chosen] > 0.0) and np.all(np.delete(impacts, chosen) == 0.0)
