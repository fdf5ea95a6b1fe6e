"""The accuracy-against-cost study: cases and keys, statistics, the Dask run with resume, the
report (tables, Pareto front, plots) and the command line."""

import dataclasses
import json
import math
import os
import sys

import numpy as np
import pytest

from warpdem import cli
from warpdem.study import (Case, StudySpec, gpu_worker_specs, pareto_front, relative_difference, run_case,
                           study_from_scene, write_report)
from warpdem.study.cases import REFERENCE, TABLE_1_AXES
from warpdem.study.report import build_report, t95

HERE = os.path.dirname(os.path.abspath(__file__))
TRIAL = os.path.join(HERE, "..", "scenes", "trial_transfer.py")
SMALL_SCENE = os.path.join(HERE, "data", "study_scene.py")


def test_trial_transfer_study_is_table_1_with_a_reference_per_feed_rate():
    spec = study_from_scene(cli.load_scene(TRIAL), TRIAL)
    configs = spec.configurations()
    assert len(configs) == 54
    assert {c["rayleigh_fraction"] for c in configs} == {0.75, 0.5, 0.25}
    assert {c["feed_rate"] for c in configs} == {100.0, 200.0, 400.0}
    assert {c["grid_cell"] for c in configs} == {20.5, 30.5, 40.5}
    assert {c["contact_model"] for c in configs} == {"linear", "hertz_mindlin"}
    refs = spec.reference_configurations()
    assert sorted(r["feed_rate"] for r in refs) == [100.0, 200.0, 400.0]
    assert all(r["rayleigh_fraction"] == 0.05 and r["contact_model"] == "hertz_mindlin" for r in refs)
    cases = spec.cases()
    assert len(cases) == (54 + 3) * len(spec.seeds)
    assert len({c.key for c in cases}) == len(cases)
    assert [c.role for c in cases[:3 * len(spec.seeds)]] == [REFERENCE] * (3 * len(spec.seeds))
    small = study_from_scene(cli.load_scene(TRIAL), TRIAL, small=True)
    assert len(small.configurations()) == 54 and small.duration < spec.duration
    assert set(small.axes) == set(TABLE_1_AXES)


def test_case_keys_depend_on_what_determines_the_result_only():
    spec = StudySpec(scene=SMALL_SCENE, axes={"rayleigh_fraction": [0.4, 0.2]}, reference={"rayleigh_fraction": 0.1},
                     seeds=[1, 2], duration=0.3, window=(0.1, 0.3))
    case = spec.cases()[0]
    again = Case.from_dict(json.loads(json.dumps(case.as_dict())))
    assert again.key == case.key and again == case
    moved = dataclasses.replace(case, scene="/elsewhere/study_scene.py")
    assert moved.key == case.key  # the file's content, not its path
    for change in (dict(seed=case.seed + 1), dict(duration=0.4), dict(window=(0.15, 0.3)),
                   dict(parameters=(("rayleigh_fraction", 0.11),)), dict(scene_digest="0" * 64)):
        assert dataclasses.replace(case, **change).key != case.key, change
    seeds = [c for c in spec.cases() if c.settings == case.settings]
    assert len({c.config_key for c in seeds}) == 1 and len({c.key for c in seeds}) == 2


@pytest.mark.parametrize("kwargs, field", [
    (dict(reference={"dt": 0.1}), "reference"),
    (dict(window=(0.2, 0.1)), "window"),
    (dict(window=(0.0, 0.5)), "window"),
    (dict(seeds=[1, 1]), "seeds"),
    (dict(seeds=[]), "seeds"),
    (dict(axes={"rayleigh_fraction": []}), "axis"),
    (dict(axes={"rayleigh_fraction": [0.2, 0.2]}), "repeats"),
    (dict(fixed={"seed": 3}), "seed"),
    (dict(sample_interval=0.0), "sample_interval"),
    (dict(duration=-1.0), "duration"),
])
def test_study_settings_are_validated(kwargs, field):
    base = dict(scene=SMALL_SCENE, axes={"rayleigh_fraction": [0.4, 0.2]}, reference={"rayleigh_fraction": 0.1},
                seeds=[1], duration=0.3, window=(0.1, 0.3))
    base.update(kwargs)
    with pytest.raises(ValueError, match=field):
        StudySpec(**base)


def test_relative_difference_and_its_confidence_interval():
    # means 2.2 and 2.0: +10 %; Welch with equal variances 0.01/3 each, df = 4, t = 2.776
    error, half = relative_difference([2.1, 2.2, 2.3], [1.9, 2.0, 2.1])
    assert error == pytest.approx(0.1, rel=1e-12)
    se = math.sqrt(2 * 0.01 / 3)
    assert half == pytest.approx(2.776 * se / 2.0, rel=1e-3)
    assert t95(1) == pytest.approx(12.706) and t95(1e6) == pytest.approx(1.96, abs=1e-3)
    # paired by seed: the differences 0.2, 0.2, 0.2 have no spread, so the interval is 0
    error, half = relative_difference({1: 2.1, 2: 2.2, 3: 2.3}, {1: 1.9, 2: 2.0, 3: 2.1})
    assert error == pytest.approx(0.1) and half == pytest.approx(0.0, abs=1e-12)
    error, half = relative_difference({1: 2.0, 2: 2.4}, {1: 2.0, 2: 2.0, 3: 9.0})  # seeds 1, 2 in common
    assert error == pytest.approx(0.1) and half == pytest.approx(12.706 * 0.2 / 2.0, rel=1e-3)  # sd(0, 0.4) / sqrt 2 = 0.2
    e1, h1 = relative_difference([3.0], [2.0, 2.0])
    assert e1 == pytest.approx(0.5) and math.isnan(h1)  # one sample: no interval
    assert all(math.isnan(v) for v in relative_difference([math.nan], [1.0]))


def test_pareto_front():
    costs = [1.0, 2.0, 3.0, 0.5, 4.0, 2.5]
    errors = [0.10, 0.05, 0.07, 0.30, 0.01, math.nan]
    # (0.5, 0.30) cheapest; (1, 0.10) better; (2, 0.05) better; (3, 0.07) dominated; (4, 0.01) best
    assert pareto_front(costs, errors) == [3, 0, 1, 4]


def test_gpu_workers_are_pinned_one_device_each():
    specs = gpu_worker_specs(2, 2, object)
    assert len(specs) == 4
    pins = sorted(s["options"]["env"]["CUDA_VISIBLE_DEVICES"] for s in specs.values())
    assert pins == ["0", "0", "1", "1"]
    assert all(s["options"]["nthreads"] == 1 for s in specs.values())
    with pytest.raises(ValueError, match="gpus"):
        gpu_worker_specs(0, 1, object)


def _cpu_lanes_setting():
    import warpdem.solver

    return os.environ.get("WARPDEM_CPU_LANES"), warpdem.solver.CPU_MESH_LANE


def test_local_cpu_workers_step_on_one_thread_each():
    """A local CPU cluster has a worker a core: its workers keep their steps to one thread
    (WARPDEM_CPU_LANES=0, so warpdem.solver.CPU_MESH_LANE is off there), not so this process."""
    pytest.importorskip("dask.distributed")
    from warpdem.study.distribute import make_client

    client, device = make_client(workers=1)
    try:
        assert device == "cpu"
        assert list(client.run(_cpu_lanes_setting).values()) == [("0", False)]
    finally:
        client.close()
        client.cluster.close()
    assert _cpu_lanes_setting()[1] == (os.environ.get("WARPDEM_CPU_LANES", "1") != "0")


def test_an_unstable_run_is_recorded_not_raised():
    spec = study_from_scene(cli.load_scene(SMALL_SCENE), SMALL_SCENE)
    case = spec.cases()[-1]
    case = dataclasses.replace(case, parameters=tuple(sorted({**case.settings, "overlap_limit": 0.001}.items())))
    record = run_case(case, "cpu")
    assert record["status"] == "unstable"
    assert "overlap" in record["message"] and "particle" in record["message"]
    assert record["metrics"] == {} and record["steps"] > 0
    bad = dataclasses.replace(case, parameters=(("no_such_parameter", 1.0),))
    record = run_case(bad, "cpu")
    assert record["status"] == "failed" and "no_such_parameter" in record["message"]


@pytest.mark.slow
def test_sweep_through_dask_resumes_and_reports(tmp_path, capsys):
    """The small scene's 4 configurations + 1 reference, 2 seeds each, on a 2-worker local cluster."""
    pytest.importorskip("dask.distributed")
    out = str(tmp_path / "study")
    args = ["sweep", SMALL_SCENE, "--out", out, "--workers", "2", "--device", "cpu"]
    assert cli.main(args) == 0
    runs = sorted(os.listdir(os.path.join(out, "runs")))
    assert len(runs) == 10 and all(r.endswith(".json") for r in runs)
    records = [json.load(open(os.path.join(out, "runs", r))) for r in runs]
    assert all(r["status"] == "ok" for r in records), [r["message"] for r in records]
    for r in records:
        m = r["metrics"]
        assert m["slide_end_flow_kg_s"] > 0.0 and 0.1 < m["slide_velocity_speed"] < 5.0
        assert m["kinetic_energy"] > 0.0 and m["pg_normal_force_mean"] > 0.0 and m["peak_overlap"] > 0.0
        assert r["particle_steps_per_s"] > 0.0 and r["steps"] == round(0.3 / r["dt"])
        assert r["key"] + ".json" in runs
        assert r["host_threads"] == 1  # a scene of planes: nothing to run beside the pair contacts
    progress = capsys.readouterr().err
    assert progress.count("/10]") == 10
    # the same seed and settings give the same result in another process (the study is reproducible)
    again = run_case(records[0]["case"], "cpu")
    assert again["metrics"] == pytest.approx(records[0]["metrics"], rel=1e-6, nan_ok=True)

    # interrupt: drop three finished runs; the same command runs just those three again
    for name in runs[:3]:
        os.remove(os.path.join(out, "runs", name))
    assert cli.main(args) == 0
    progress = capsys.readouterr().err
    assert progress.count("/10]") == 3 and "[  10/10]" in progress
    assert sorted(os.listdir(os.path.join(out, "runs"))) == runs

    summary = build_report(out)
    assert len(summary["rows"]) == 4
    for row in summary["rows"]:
        assert row["stable"] and math.isfinite(row["worst_error"]) and row["verdict"]
        assert math.isfinite(row["reference_wall_s"]) and row["wall_s"] > 0.0
    group = summary["groups"]["all"]
    front = group["pareto_overall"]
    assert front
    walls = [summary["rows"][k]["wall_s"] for k in front]
    assert walls == sorted(walls)
    report = open(os.path.join(out, "report.md")).read()
    assert "## Cheapest settings within a tolerance" in report and "Pareto" in report
    assert report.count("\n| ") >= 4 + 4 + 1
    if _has_matplotlib():
        plots = os.listdir(os.path.join(out, "plots"))
        assert "overall.png" in plots and "slide_end_flow_kg_s.png" in plots
        with open(os.path.join(out, "plots", "overall.png"), "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_report_on_synthetic_runs_names_the_cheapest_within_each_tolerance(tmp_path):
    """Records written by hand: errors 0.5 %, 3 %, 20 % at falling cost, one unstable setting."""
    spec = StudySpec(scene=SMALL_SCENE, axes={"rayleigh_fraction": [0.1, 0.2, 0.4, 0.8]},
                     reference={"rayleigh_fraction": 0.05}, seeds=[1, 2, 3], duration=0.3, window=(0.1, 0.3))
    out = tmp_path / "synthetic"
    (out / "runs").mkdir(parents=True)
    (out / "study.json").write_text(json.dumps(spec.as_dict()))
    offsets = {0.05: 0.0, 0.1: 0.005, 0.2: 0.03, 0.4: 0.2, 0.8: None}
    walls = {0.05: 20.0, 0.1: 10.0, 0.2: 5.0, 0.4: 2.5, 0.8: 1.2}
    rng = np.random.default_rng(0)
    for case in spec.cases():
        fraction = case.settings["rayleigh_fraction"]
        offset = offsets[fraction]
        record = {"key": case.key, "case": case.as_dict(), "status": "ok" if offset is not None else "unstable",
                  "message": "" if offset is not None else "particle 3 overlaps. Likely cause: dt",
                  "step_wall_s": walls[fraction], "particle_steps_per_s": 1e6, "energy_residual_percent": 0.1,
                  "device": "test"}
        record["metrics"] = {} if offset is None else {
            "flow": 10.0 * (1 + offset) + rng.normal(0, 1e-4), "speed": 2.0 * (1 - offset / 2) + rng.normal(0, 1e-4)}
        (out / "runs" / f"{case.key}.json").write_text(json.dumps(record))
    path = write_report(str(out), plots=False)
    summary = json.load(open(out / "summary.json"))
    rows = summary["rows"]
    label = [r["settings"]["rayleigh_fraction"] for r in rows]
    group = summary["groups"]["all"]
    assert group["resolved"]["1%"] == ["flow", "speed", "energy_balance"]
    cheapest = {tol: label[v["overall"]] if v["overall"] is not None else None for tol, v in group["cheapest"].items()}
    assert cheapest == {"1%": 0.1, "5%": 0.2, "10%": 0.2}
    by = dict(zip(label, rows))
    assert by[0.1]["errors"]["flow"][0] == pytest.approx(0.005, abs=1e-4)
    assert by[0.4]["verdict"].startswith("inaccurate") and "flow" in by[0.4]["verdict"]
    assert by[0.8]["verdict"].startswith("unstable in 3 of 3")
    assert "on the Pareto front" in by[0.2]["verdict"] and "on the Pareto front" in by[0.1]["verdict"]
    text = open(path).read()
    assert "| all | 5% | dt 20% |" in text


def test_sweep_command_errors_are_one_line(tmp_path, capsys):
    for argv, message in ([["sweep", SMALL_SCENE, "--axis", "rayleigh_fraction"], "NAME=V1,V2"],
                          [["sweep", SMALL_SCENE, "--reference", "nope=1", "--report-only", "--out", str(tmp_path)],
                           "not axes"],
                          [["sweep", SMALL_SCENE, "--workers", "0"], "--workers"],
                          [["sweep", SMALL_SCENE, "--report-only", "--out", str(tmp_path / "empty")], "study.json"],
                          [["sweep", "missing.py"], "not found"]):
        assert cli.main(argv) != 0
        err = capsys.readouterr().err
        assert err.startswith("warpdem: error:") and message in err and "Traceback" not in err, (argv, err)


def _has_matplotlib():
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def _study_values():
    from hypothesis import strategies as st

    number = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32), st.integers(-5, 5))
    value = st.one_of(number, st.text(max_size=3), st.none(), st.lists(number, max_size=2))
    return st.fixed_dictionaries({
        "axes": st.one_of(st.dictionaries(st.sampled_from(["rayleigh_fraction", "seed", "x"]),
                                          st.lists(value, max_size=3), max_size=3), value),
        "reference": st.dictionaries(st.sampled_from(["rayleigh_fraction", "y"]), value, max_size=2),
        "seeds": st.one_of(st.lists(st.one_of(st.integers(-2, 3), st.booleans(), st.floats()), max_size=3), value),
        "duration": number, "window": st.one_of(st.tuples(number, number), st.lists(number, max_size=3)),
        "sample_interval": number,
    })


def test_study_settings_fuzzed_give_a_spec_or_our_error():
    """Whatever the settings, StudySpec either accepts them or raises ValueError naming a field."""
    from hypothesis import HealthCheck, given, settings

    @settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(_study_values())
    def check(values):
        try:
            spec = StudySpec(scene=SMALL_SCENE, **values)
        except ValueError as error:
            assert "study" in str(error), error
            return
        assert spec.cases() and all(len(c.key) == 16 for c in spec.cases())

    check()


def test_sweep_sends_runs_to_a_running_scheduler(tmp_path, capsys):
    """--scheduler ADDRESS: the runs go to an existing Dask cluster (here one in this process)."""
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        out = str(tmp_path / "remote")
        argv = ["sweep", SMALL_SCENE, "--out", out, "--scheduler", cluster.scheduler_address, "--device", "cpu",
                "--axis", "rayleigh_fraction=0.4", "--axis", "contact_model=linear", "--seeds", "1"]
        assert cli.main(argv) == 0
        with distributed.Client(cluster.scheduler_address) as client:
            assert len(client.scheduler_info()["workers"]) == 1  # the cluster is still there, ours to close
    runs = os.listdir(os.path.join(out, "runs"))
    assert len(runs) == 2  # one configuration and its reference, one seed
    records = [json.load(open(os.path.join(out, "runs", r))) for r in runs]
    assert sorted(r["case"]["role"] for r in records) == ["reference", "sweep"]
    assert all(r["status"] == "ok" for r in records)
    assert "[   2/2]" in capsys.readouterr().err
