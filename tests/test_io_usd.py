"""USD frames read back with pxr: frame count, time samples and positions match the HDF5 file."""

import numpy as np
import pytest

from warpdem.output import Recorder, RunFile

from test_io_scenes import pile_simulation

pxr = pytest.importorskip("pxr")


@pytest.mark.parametrize("suffix", [".usdc", ".usda"])
def test_usd_matches_hdf5(tmp_path, suffix):
    from pxr import Usd, UsdGeom

    sim = pile_simulation((3, 2, 2))
    with Recorder(sim, frame_interval=0.005, hdf5=tmp_path / "run.h5", usd=tmp_path / f"run{suffix}", fps=200.0) as rec:
        rec.run(0.03)
    stage = Usd.Stage.Open(str(tmp_path / f"run{suffix}"))
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert stage.GetTimeCodesPerSecond() == 200.0 and stage.GetFramesPerSecond() == 200.0
    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Particles"))
    assert inst
    samples = inst.GetPositionsAttr().GetTimeSamples()
    with RunFile(tmp_path / "run.h5") as run:
        assert len(samples) == run.frame_count >= 7
        np.testing.assert_allclose(samples, run.times * 200.0, rtol=0, atol=1e-9)
        assert stage.GetStartTimeCode() == samples[0] and stage.GetEndTimeCode() == samples[-1]
        for k, code in enumerate(samples):
            frame = run.frame(k)
            np.testing.assert_array_equal(np.array(inst.GetPositionsAttr().Get(code)), frame["position"])
            q = np.array([[o.GetReal(), *o.GetImaginary()] for o in inst.GetOrientationsAttr().Get(code)])
            np.testing.assert_allclose(q[:, [1, 2, 3, 0]], frame["orientation"], atol=1e-3)  # half precision
            np.testing.assert_allclose(np.array(inst.GetScalesAttr().Get(code))[:, 0], frame["radius"])
            np.testing.assert_array_equal(np.array(inst.GetIdsAttr().Get(code)), frame["id"])
    # the box's six planes are in the stage, and the status says complete
    planes = [p for p in stage.Traverse() if str(p.GetPath()).startswith("/World/Planes/")]
    assert len(planes) == 6
    assert stage.GetRootLayer().customLayerData["warpdem:status"] == "complete"


def test_usd_points_mode_and_errors(tmp_path):
    from pxr import Usd, UsdGeom

    from warpdem.output.usd import USDWriter

    sim = pile_simulation((2, 2, 1))
    rec = Recorder(sim, frame_interval=0.005)
    writer = USDWriter(tmp_path / "pts.usda", sim, fps=100.0, instancer=False)
    rec.writers.append(writer)
    with rec:
        rec.run(0.01)
    stage = Usd.Stage.Open(str(tmp_path / "pts.usda"))
    points = UsdGeom.Points(stage.GetPrimAtPath("/World/Particles"))
    assert len(points.GetPointsAttr().GetTimeSamples()) == 3
    np.testing.assert_allclose(np.array(points.GetWidthsAttr().Get(1.0)), 2 * sim.model.host["radius"], rtol=1e-6)
    with pytest.raises(ValueError, match="fps"):
        USDWriter(tmp_path / "x.usda", sim, fps=0.0)
    with pytest.raises(ValueError, match="must end in"):
        USDWriter(tmp_path / "x.obj", sim)
