"""The warpdem command: run/info/plot, the scene-file protocol, and one-line errors."""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from warpdem.cli import main
from warpdem.output import RunFile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCENE = textwrap.dedent('''
    """A few spheres dropped into a box (test scene)."""
    import numpy as np
    import warpdem as wd
    from warpdem.sensors import MassFlowSensor, ContactForceSensor

    PARAMETERS = {
        "count": (6, "spheres"),
        "radius": (0.006, "m"),
        "restitution": 0.5,
        "label": ("pile", "a name"),
    }
    DURATION = 0.02      # [s]
    FRAME_RATE = 250.0   # [1/s]

    def build(*, device=None, count=6, radius=0.006, restitution=0.5, label="pile"):
        rock = wd.Material(density=2500.0, shear_modulus=1e7, poisson_ratio=0.25, restitution=restitution)
        scene = wd.Scene()
        scene.add_box((0, 0, 0), (0.1, 0.1, 0.5), rock)
        x = np.stack([0.02 + 0.02 * (np.arange(count) % 4), np.full(count, 0.05),
                      0.01 + 0.02 * (np.arange(count) // 4)], axis=1)
        scene.add_spheres(x, radius, rock)
        return wd.Simulation(scene, device=device, rayleigh_fraction=0.2)

    def sensors(sim):
        return [MassFlowSensor((0, 0, 0.008), (0, 0, -1)), ContactForceSensor()]

    if __name__ == "__main__":
        import warpdem.cli
        warpdem.cli.scene_main()
''')


@pytest.fixture
def scene_file(tmp_path):
    path = tmp_path / "drop.py"
    path.write_text(SCENE)
    return path


def run_cli(*args, cwd=None):
    env = {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run([sys.executable, "-m", "warpdem.cli", *map(str, args)], capture_output=True, text=True,
                          env=env, cwd=cwd, timeout=300)


def test_run_info_plot(scene_file, tmp_path, capsys):
    out = tmp_path / "out"
    try:
        import pxr  # noqa: F401  (usd-core is optional on some machines)
        usd = ["--usd"]
    except ImportError:
        usd = []
    code = main(["run", str(scene_file), "--device", "cpu", "--out", str(out), "--count", "8", "--restitution",
                 "0.3", "--contacts", *usd])
    assert code == 0
    err = capsys.readouterr().err
    assert "particles" in err and "steps/s" in err and "ETA" in err
    expected = ["run.ckpt.h5", "run.h5", "run.xdmf"] + (["run.usdc"] if usd else [])
    assert sorted(os.listdir(out)) == sorted(expected)
    with RunFile(out / "run.h5") as run:
        assert run.status == "complete"
        assert run.parameters == {"count": 8, "radius": 0.006, "restitution": 0.3, "label": "pile"}
        assert run.frame_count == 6  # 0.02 s at 250 frames/s, and the start
        assert len(run.frame(0)["position"]) == 8
        assert set(run.sensors()) == {"mass_flow", "contact_forces"}
        assert run.attrs["scene_file"] == str(scene_file)
    assert main(["info", str(out / "run.h5")]) == 0
    text = capsys.readouterr().out
    assert "status         complete" in text and "count=8" in text and "% of Rayleigh" in text
    assert "balance" in text and "sensor mass_flow" in text
    pytest.importorskip("matplotlib")
    assert main(["plot", str(out / "run.h5"), "--out", str(tmp_path / "png")]) == 0
    pngs = sorted(os.listdir(tmp_path / "png"))
    assert "run_energies.png" in pngs and "run_mass_flow.png" in pngs
    for name in pngs:
        assert (tmp_path / "png" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_restart_from_the_cli_continues_the_run(scene_file, tmp_path):
    assert main(["run", str(scene_file), "--device", "cpu", "--out", str(tmp_path / "a"), "--duration", "0.02",
                 "--quiet"]) == 0
    assert main(["run", str(scene_file), "--device", "cpu", "--out", str(tmp_path / "b"), "--duration", "0.01",
                 "--quiet"]) == 0
    assert main(["run", str(scene_file), "--device", "cpu", "--out", str(tmp_path / "c"), "--duration", "0.02",
                 "--restart", str(tmp_path / "b" / "run.ckpt.h5"), "--quiet"]) == 0
    with RunFile(tmp_path / "a" / "run.h5") as a, RunFile(tmp_path / "c" / "run.h5") as c:
        # c starts where b stopped (t = 0.01 s) and then writes a's frames
        assert c.times[0] == pytest.approx(0.01, rel=1e-3) and c.frame_count >= 3
        k = int(np.flatnonzero(a.times == c.times[1])[0])
        np.testing.assert_array_equal(c.times[1:], a.times[k:])
        for j in range(1, c.frame_count):
            np.testing.assert_array_equal(c.frame(j)["position"], a.frame(k + j - 1)["position"])


def test_python_scene_runs_like_warpdem_run(scene_file, tmp_path):
    env = {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")}
    result = subprocess.run([sys.executable, str(scene_file), "--device", "cpu", "--out", str(tmp_path / "o"),
                             "--count", "4", "--quiet"], capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stderr
    with RunFile(tmp_path / "o" / "run.h5") as run:
        assert run.parameters["count"] == 4 and run.status == "complete"


@pytest.mark.parametrize("case", ["missing", "syntax", "raises", "no_build", "bad_param", "unwritable", "bad_value",
                                  "bad_sort", "unstable"])
def test_errors_are_one_line_and_leave_no_complete_file(tmp_path, case):
    out = tmp_path / "out"
    scene = tmp_path / "scene.py"
    args = []
    if case == "missing":
        scene = tmp_path / "nope.py"
        expect = "not found"
    elif case == "syntax":
        scene.write_text("PARAMETERS = {}\ndef build(:\n")
        expect = "SyntaxError"
    elif case == "raises":
        scene.write_text(SCENE.replace("scene.add_box((0, 0, 0), (0.1, 0.1, 0.5), rock)",
                                       "scene.add_box((0, 0, 0), (0.1, 0.1, -0.5), rock)"))
        expect = "failed in build(): ValueError: add_box.upper must exceed"
    elif case == "no_build":
        scene.write_text("PARAMETERS = {}\n")
        expect = "defines no build"
    elif case == "bad_param":
        scene.write_text(SCENE)
        args = ["--count", "many"]
        expect = "invalid int value"
    elif case == "unwritable":
        scene.write_text(SCENE)
        (tmp_path / "file").write_text("x")
        out = tmp_path / "file" / "sub"
        expect = "cannot create output folder"
    elif case == "bad_value":
        scene.write_text(SCENE)
        args = ["--duration", "-1"]
        expect = "--duration must be > 0"
    elif case == "bad_sort":
        scene.write_text(SCENE)
        args = ["--sort-every", "-5"]
        expect = "--sort-every must be an integer >= 0, got -5"
    elif case == "unstable":
        # a huge time step: the watchdog stops the run part-way
        scene.write_text(SCENE.replace("rayleigh_fraction=0.2)", "dt=2e-3)"))
        args = ["--duration", "0.5"]
        expect = "run failed at t ="
    result = run_cli("run", scene, "--device", "cpu", "--out", out, "--quiet", *args)
    assert result.returncode != 0
    lines = [line for line in result.stderr.splitlines() if line.startswith("warpdem:")]
    assert len(lines) == 1 and expect in lines[0], result.stderr
    assert "Traceback" not in result.stderr
    if out.is_dir():
        assert "run.h5" not in os.listdir(out)
        if case == "unstable":
            with RunFile(out / "run.partial.h5") as run:
                assert run.status.startswith("failed: SimulationUnstableError")


def test_sort_every_sorts_the_run(scene_file, tmp_path):
    """``--sort-every`` reaches the Simulation: the run completes with particles sorted by cell
    (the scene's spheres start in reading order, not in Morton order), and every frame's ids
    are the same spheres'."""
    out = tmp_path / "sorted"
    result = run_cli("run", scene_file, "--device", "cpu", "--out", out, "--quiet", "--sort-every", "10")
    assert result.returncode == 0, result.stderr
    with RunFile(out / "run.h5") as run:
        assert run.status == "complete"
        first, last = run.frame(0), run.frame(run.frame_count - 1)
    assert sorted(first["id"].tolist()) == sorted(last["id"].tolist()) == list(range(6))
    x0 = dict(zip(first["id"].tolist(), first["position"]))
    assert max(np.linalg.norm(x - x0[i]) for i, x in zip(last["id"].tolist(), last["position"])) < 0.01
    assert last["id"].tolist() != list(range(6)), "the slots were sorted"


def test_info_errors(tmp_path):
    result = run_cli("info", tmp_path / "none.h5")
    assert result.returncode != 0 and "does not exist" in result.stderr
    result = run_cli("bogus")
    assert result.returncode == 2 and "unknown command" in result.stderr


def test_project_scene_runs_through_the_cli(tmp_path, capsys):
    """The trial transfer scene of scenes/ follows the protocol: a short run writes a complete file
    with its mesh walls."""
    scene = os.path.join(ROOT, "scenes", "trial_transfer.py")
    if not os.path.isfile(scene):
        pytest.skip("scenes/trial_transfer.py is not in this tree")
    assert main(["run", scene, "--device", "cpu", "--duration", "0.01", "--out", str(tmp_path), "--quiet"]) == 0
    with RunFile(tmp_path / "run.h5") as run:
        assert run.status == "complete" and run.frame_count >= 2
        assert "feed_rate" in run.parameters
        assert len(run.file["scene/meshes"]) >= 3


def test_duration_reaches_build_when_asked(tmp_path):
    scene = tmp_path / "dur.py"
    scene.write_text(SCENE.replace("def build(*, device=None, count=6,", "SEEN = []\n\ndef build(*, device=None, duration=None, count=6,")
                     .replace("    rock = wd.Material(", "    assert duration == 0.012, duration\n    rock = wd.Material(", 1))
    assert main(["run", str(scene), "--device", "cpu", "--duration", "0.012", "--out", str(tmp_path / "o"),
                 "--quiet"]) == 0

