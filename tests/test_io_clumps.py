"""Clumps in the outputs: one row per clump with its orientation; USD shows the clump's spheres."""

import numpy as np
import pytest

import warpdem as wd
from warpdem.output import Recorder, RunFile

if not hasattr(wd, "ClumpTemplate"):  # clumps (issue 4) not in this tree yet
    pytest.skip("warpdem.ClumpTemplate is not available", allow_module_level=True)

MAT = dict(density=2500.0, shear_modulus=1.0e7, poisson_ratio=0.25, restitution=0.3, static_friction=0.5)


def clump_simulation():
    mat = wd.Material(**MAT)
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    scene.add_plane((0, 0, 0), (0, 0, 1), mat)
    rock = wd.ClumpTemplate([((-0.006, 0.0, 0.0), 0.005), ((0.006, 0.0, 0.0), 0.005), ((0.0, 0.005, 0.0), 0.004)])
    scene.add_clumps(rock, [(0.0, 0.0, 0.03), (0.05, 0.0, 0.04)], mat, angular_velocities=[(0, 0, 5.0), (3.0, 0, 0)])
    scene.add_sphere((0.1, 0.0, 0.02), 0.006, mat)
    return wd.Simulation(scene, device="cpu", rayleigh_fraction=0.2)


def test_clumps_are_rows_with_orientation(tmp_path):
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom

    sim = clump_simulation()
    with Recorder(sim, frame_interval=0.01, hdf5=tmp_path / "run.h5", usd=tmp_path / "run.usda", fps=100.0) as rec:
        rec.run(0.05)
    bodies = sim.state.bodies
    with RunFile(tmp_path / "run.h5") as run:
        frame = run.frame(run.frame_count - 1)
    assert len(frame["id"]) == 3  # one sphere, two clumps
    np.testing.assert_array_equal(frame["template"], [0, 1, 1])
    np.testing.assert_array_equal(frame["position"][1:], bodies.positions.numpy())
    np.testing.assert_array_equal(frame["orientation"][1:], bodies.orientations.numpy())
    np.testing.assert_array_equal(frame["angular_velocity"][1:], bodies.angular_velocities.numpy())
    assert not np.allclose(frame["orientation"][1], [0, 0, 0, 1])  # it spun
    assert frame["radius"][1] > 0.01  # bounding radius of the clump
    stage = Usd.Stage.Open(str(tmp_path / "run.usda"))
    spheres = [p for p in stage.Traverse() if str(p.GetPath()).startswith("/World/Particles/Prototypes/T1/")]
    assert len(spheres) == 3
    radii = sorted(UsdGeom.Sphere(p).GetRadiusAttr().Get() for p in spheres)
    np.testing.assert_allclose(radii, [0.004, 0.005, 0.005], rtol=1e-6)
    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Particles"))
    code = inst.GetPositionsAttr().GetTimeSamples()[-1]
    np.testing.assert_array_equal(np.array(inst.GetProtoIndicesAttr().Get(code)), [0, 1, 1])
    np.testing.assert_allclose(np.array(inst.GetScalesAttr().Get(code))[1:], 1.0)


def test_clump_restart_is_bit_identical(tmp_path):
    from warpdem.checkpoint import load_checkpoint, save_checkpoint

    reference = clump_simulation()
    reference.step(500)
    path = save_checkpoint(reference, tmp_path / "ckpt.h5")
    reference.step(700)
    restarted = clump_simulation()
    load_checkpoint(restarted, path)
    restarted.step(700)
    for name in ("positions", "velocities", "orientations", "angular_momenta"):
        np.testing.assert_array_equal(getattr(restarted.state.bodies, name).numpy(),
                                      getattr(reference.state.bodies, name).numpy())
    np.testing.assert_array_equal(restarted.state.positions.numpy(), reference.state.positions.numpy())
