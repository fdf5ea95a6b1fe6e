"""HDF5 run files: what is written is what the simulation held; killed runs keep whole frames."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import h5py
import numpy as np
import pytest

import warpdem as wd
import warpdem.sensors
from warpdem.output import PARTICLE_FIELDS, Recorder, RunFile, partial_path

from test_io_scenes import pile_simulation

HERE = os.path.dirname(os.path.abspath(__file__))


def test_frames_match_the_simulation_arrays(tmp_path):
    sim = pile_simulation((3, 3, 2))
    path = tmp_path / "run.h5"
    expected = []
    rec = Recorder(sim, frame_interval=0.02, hdf5=path, contacts=True, parameters={"feed": 3.5, "name": "pile"})
    for _ in range(4):
        rec.run(0.02)
        expected.append((sim.time, sim.positions(), sim.velocities(), sim.angular_velocities(), sim.orientations(),
                         sim.contacts()))
    rec.close()
    assert not os.path.exists(partial_path(str(path)))
    with RunFile(path) as run:
        assert run.status == "complete"
        assert run.frame_count == 5
        assert run.parameters == {"feed": 3.5, "name": "pile"}
        attrs = run.attrs
        assert attrs["warp_version"] == "1.19.0" and attrs["warpdem_version"] == wd.__version__
        assert attrs["device"] == "cpu"
        assert attrs["dt"] == sim.dt and attrs["rayleigh_percent"] == pytest.approx(10.0)
        assert attrs["grid_cell_rmin"] == sim.grid_cell and attrs["wall_time_s"] > 0.0
        assert attrs["neighbor_skin_rmin"] == sim.solver.search.skin / sim.model.min_radius
        assert attrs["simulated_time_s"] == pytest.approx(sim.time)
        materials = json.loads(attrs["materials_json"]) if "materials_json" in attrs else json.loads(
            run.file["scene"].attrs["materials_json"])
        assert materials[0]["density"] == 2500.0
        np.testing.assert_allclose(run.times[1:], [e[0] for e in expected], rtol=0, atol=1e-12)
        for k, (t, x, v, w, q, contacts) in enumerate(expected, start=1):
            frame = run.frame(k)
            assert set(frame) == set(PARTICLE_FIELDS)
            np.testing.assert_array_equal(frame["position"], x.astype(np.float32))
            np.testing.assert_array_equal(frame["velocity"], v.astype(np.float32))
            np.testing.assert_array_equal(frame["angular_velocity"], w.astype(np.float32))
            np.testing.assert_array_equal(frame["orientation"], q.astype(np.float32))
            np.testing.assert_array_equal(frame["id"], np.arange(sim.model.particle_count))
            np.testing.assert_array_equal(frame["template"], 0)
            np.testing.assert_array_equal(frame["radius"], sim.model.host["radius"].astype(np.float32))
            c = run.contacts(k)
            assert len(c["kind"]) == len(contacts)
            np.testing.assert_array_equal(c["first"], contacts.first)
            np.testing.assert_array_equal(c["second"], contacts.second)
            np.testing.assert_allclose(c["normal_force"], contacts.normal_force, rtol=1e-6)
        assert len(run.contacts(4)["kind"]) > 0
        energy = run.energy()
        assert len(energy["residual_percent"]) == 5
        assert energy["dissipated_normal"][-1] > 0.0
    # chunked and extendable
    with h5py.File(path, "r") as f:
        ds = f["particles/position"]
        assert ds.chunks is not None and ds.maxshape[0] is None
    assert (tmp_path / "run.xdmf").exists()


def test_xdmf_points_at_every_frame(tmp_path):
    import xml.etree.ElementTree as ET

    sim = pile_simulation((2, 2, 2))
    with Recorder(sim, frame_interval=0.002, hdf5=tmp_path / "run.h5") as rec:
        rec.run(0.006)
    root = ET.parse(tmp_path / "run.xdmf").getroot()
    grids = root.find("Domain").find("Grid").findall("Grid")
    assert len(grids) == 4
    with RunFile(tmp_path / "run.h5") as run:
        for k, grid in enumerate(grids):
            assert float(grid.find("Time").get("Value")) == run.times[k]
            select = grid.find("Geometry").find("DataItem").find("DataItem").text.split()
            start, count = int(select[0]), int(select[4])
            assert start == run.file["frames/particle_offset"][k] and count == 8
            assert grid.find("Geometry").find("DataItem").findall("DataItem")[1].text == "run.h5:/particles/position"


def test_failed_run_is_not_named_complete(tmp_path):
    sim = pile_simulation((2, 2, 2))

    class Exploding:
        name = "boom"

        def fields(self):
            return {"x": ((), "")}

        def describe(self):
            return {}

        def update(self, sim):
            if sim.step_count > 0:
                raise RuntimeError("sensor failure")

        def record(self, sim):
            return {"x": 0.0}

    with pytest.raises(RuntimeError, match="sensor failure"):
        with Recorder(sim, frame_interval=0.002, hdf5=tmp_path / "run.h5", sensors=[Exploding()]) as rec:
            rec.run(0.01)
    assert not (tmp_path / "run.h5").exists() and not (tmp_path / "run.xdmf").exists()
    with RunFile(partial_path(str(tmp_path / "run.h5"))) as run:
        assert run.status.startswith("failed: RuntimeError: sensor failure")
        assert run.frame_count == 1


KILLED_RUN = textwrap.dedent("""
    import sys
    sys.path.insert(0, {here!r})
    from test_io_scenes import pile_simulation
    from warpdem.output import Recorder
    sim = pile_simulation((3, 3, 2))
    rec = Recorder(sim, frame_interval=sim.dt * 20, hdf5={path!r}, contacts=True, samples_per_frame=1)
    rec.run(1000.0)
""")


def test_sigkill_keeps_every_completed_frame(tmp_path):
    """A run killed with SIGKILL mid-write: every frame in the index reads back whole and equals a rerun."""
    path = str(tmp_path / "run.h5")
    partial = partial_path(path)
    proc = subprocess.Popen([sys.executable, "-c", KILLED_RUN.format(here=HERE, path=path)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 60.0
        frames = 0
        while time.time() < deadline and frames < 25:
            time.sleep(0.2)
            if os.path.exists(partial):
                try:
                    with RunFile(partial) as run:
                        frames = run.frame_count
                except (ValueError, OSError, KeyError):
                    frames = 0
        assert frames >= 25, "the writer did not get going"
        time.sleep(0.137)  # land somewhere inside a frame
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not os.path.exists(path)
    from warpdem.cli import summarise

    text = summarise(partial)
    assert "status         running" in text and "frames" in text
    with RunFile(partial) as run:
        assert run.status == "running"
        count = run.frame_count
        assert count >= 25
        frames = [run.frame(k) for k in range(count)]
        contacts = [run.contacts(k) for k in range(count)]
        steps = run.file["frames/step"][:count]
    # the same run, uninterrupted (the CPU is deterministic), agrees frame by frame
    sim = pile_simulation((3, 3, 2))
    for k in range(count):
        if k:
            sim.step(int(steps[k] - steps[k - 1]))
        np.testing.assert_array_equal(frames[k]["position"], sim.positions().astype(np.float32))
        np.testing.assert_array_equal(frames[k]["velocity"], sim.velocities().astype(np.float32))
        assert len(contacts[k]["kind"]) == len(sim.contacts())


def test_run_file_reader_refuses_other_files(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        RunFile(tmp_path / "missing.h5")
    (tmp_path / "junk.h5").write_text("not hdf5")
    with pytest.raises(ValueError, match="not a readable HDF5"):
        RunFile(tmp_path / "junk.h5")
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["x"] = 1
    with pytest.raises(ValueError, match="not a warpdem run file"):
        RunFile(tmp_path / "other.h5")


def test_writer_input_errors(tmp_path):
    sim = pile_simulation((2, 2, 1))
    with pytest.raises(ValueError, match="frame_interval"):
        Recorder(sim, frame_interval=0.0)
    with pytest.raises(ValueError, match="must end in .h5"):
        Recorder(sim, frame_interval=0.01, hdf5=tmp_path / "run.txt")
    with pytest.raises(ValueError, match="checkpoint path"):
        Recorder(sim, frame_interval=0.01, checkpoint_interval=0.1)
    rec = Recorder(sim, frame_interval=0.01, hdf5=tmp_path / "nowhere" / "run.h5")
    with pytest.raises(ValueError, match="does not exist"):
        rec.run(0.01)


def test_a_bad_frame_writes_nothing(tmp_path):
    """A frame without the ledger (or the contacts) the writer stores is refused before any row is
    written: the file keeps whole frames only, and the next good frame follows the last one."""
    from warpdem.output.fields import particle_frame
    from warpdem.output.hdf5 import Frame, HDF5Writer

    sim = pile_simulation((2, 2, 1))
    path = tmp_path / "run.h5"
    rec = Recorder(sim, frame_interval=0.01, hdf5=path, contacts=True)
    rec.run(0.02)
    writer = next(w for w in rec.writers if isinstance(w, HDF5Writer))
    rows = {name: ds.shape[0] for name, ds in writer.file["particles"].items()}
    frames = writer.file["frames"]["time"].shape[0]
    bad = Frame(time=float(sim.time), step=int(sim.step_count), wall_time=0.0,
                particles=particle_frame(sim.model, sim.state), contacts={}, energy=None)
    with pytest.raises(ValueError, match="energy ledger"):
        writer.write_frame(bad)
    bad.contacts = None
    with pytest.raises(ValueError, match="contacts"):
        writer.write_frame(bad)
    assert {name: ds.shape[0] for name, ds in writer.file["particles"].items()} == rows
    assert writer.file["frames"]["time"].shape[0] == frames
    rec.run(0.01)
    rec.close()
    with RunFile(path) as run:
        assert run.frame_count > frames
        offsets = run.file["frames"]["particle_offset"][()]
        counts = run.file["frames"]["particle_count"][()]
        assert np.array_equal(offsets[1:], offsets[:-1] + counts[:-1]), "frames follow each other"
        assert offsets[-1] + counts[-1] == run.file["particles"]["position"].shape[0]
        assert np.array_equal(run.frame(run.frame_count - 1)["position"], sim.positions().astype(np.float32))


def _datasets(path) -> dict:
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
    return out


def test_small_rows_wait_for_the_flush_and_the_file_is_the_same(tmp_path):
    """With a long flush_interval the energy, sensor and index rows stay on the host until a flush
    (a checkpoint or the close makes one); the finished file equals one flushed after every frame."""
    paths = {}
    for interval in (0.0, 1.0e9):
        sim = pile_simulation((3, 3, 2))
        path = tmp_path / f"run_{interval:g}.h5"
        sensor = wd.sensors.ContactForceSensor()
        rec = Recorder(sim, frame_interval=0.01, hdf5=path, contacts=True, sensors=[sensor], flush_interval=interval,
                       checkpoint=tmp_path / f"state_{interval:g}.npz")
        rec.run(0.03)
        f = rec.writers[0].file
        index = f["frames/time"].shape[0]
        if interval == 0.0:
            assert index == 4 and f["energy/residual"].shape[0] == 4
        else:  # the particle rows are in, the index and the small rows not yet
            assert index == 0 and f["energy/residual"].shape[0] == 0
            assert f["particles/position"].shape[0] == 4 * sim.model.particle_count
            rec.save_checkpoint()
            assert f["frames/time"].shape[0] == 4 and f["sensors/contact_forces/particle_geometry_count"].shape[0] == 4
        rec.run(0.02)
        rec.close()
        paths[interval] = path
    flushed, held = _datasets(paths[0.0]), _datasets(paths[1.0e9])
    assert set(flushed) == set(held)
    for name in flushed:
        if name != "frames/wall_time":
            np.testing.assert_array_equal(held[name], flushed[name], err_msg=name)
    assert len(held["frames/time"]) == 7  # 4 + 2 frames, and one at the end of the first run
    with pytest.raises(ValueError, match=r"HDF5Writer.flush_interval must be >= 0"):
        Recorder(pile_simulation((2, 2, 1)), frame_interval=0.01, hdf5=tmp_path / "bad.h5", flush_interval=-1.0)
