"""The per-particle contact digest (``Solver.summarize_contacts``) that the start-up overlap check
uses instead of a full contact report: it must say what the report says, particle by particle,
on both pair layouts (the CPU's half pairs and CUDA's full rows) and for pairs, planes and mesh
walls; and building a Simulation must no longer make a contact report (which holds a record per
contact: tens of GB for 1e8 spheres)."""

import warnings

import numpy as np
import pytest

import warpdem as wd
import warpdem.solver as solver_module
from warpdem.watchdog import INITIAL_OVERLAP_TOLERANCE


ROCK = wd.Material(density=2500.0, shear_modulus=1.0e8, poisson_ratio=0.25, restitution=0.5, static_friction=0.5,
                   rolling_friction=0.05)
RADIUS = 0.01


def overlapping_scene(seed: int) -> wd.Scene:
    """A jittered lattice of spheres pressed into each other (overlaps up to ~2 % of R, some
    below the tolerance), into the box's floor and walls and into a mesh plate above them."""
    rng = np.random.default_rng(seed)
    spacing = 1.97 * RADIUS
    grid = np.stack(np.meshgrid(np.arange(5), np.arange(5), np.arange(3), indexing="ij"), axis=-1).reshape(-1, 3)
    centers = grid * spacing + 0.985 * RADIUS + rng.uniform(-2e-4, 2e-4, grid.shape)
    scene = wd.Scene()
    scene.add_box((0.0, 0.0, 0.0), (5 * spacing + 0.5 * RADIUS, 5 * spacing + 0.5 * RADIUS, 0.2), ROCK)
    scene.add_spheres(centers, RADIUS, ROCK)
    # a plate pressed into the top layer, split into two triangles
    top = float(np.median(centers[:, 2][centers[:, 2] > 2 * spacing])) + 0.98 * RADIUS
    vertices = np.array([[-0.01, -0.01, top], [0.11, -0.01, top], [0.11, 0.11, top], [-0.01, 0.11, top]])
    scene.add_mesh((vertices, np.array([[0, 1, 2], [0, 2, 3]])), ROCK)
    return scene


def report_digest(sim) -> dict:
    """What the report says, per particle: deepest overlap ratio, largest deep overlap [m],
    deep contacts counted once (at the first body), stored energy [J] (pairs for both)."""
    report = sim.contacts()
    n = sim.model.particle_count
    radius = sim.model.host["radius"]
    pair = report.kind == "particle"
    scale = np.where(pair, np.minimum(radius[report.first], radius[np.where(pair, report.second, 0)]),
                     radius[report.first])
    depth = report.overlap / scale
    deep = depth > INITIAL_OVERLAP_TOLERANCE
    out = {"deepest": np.zeros(n), "deep_overlap": np.zeros(n), "deep_count": np.zeros(n, dtype=np.int64),
           "stored": np.zeros(n)}
    for side, rows in (("first", np.ones_like(pair)), ("second", pair)):
        who = getattr(report, side)[rows]
        np.maximum.at(out["deepest"], who, depth[rows])
        np.maximum.at(out["deep_overlap"], who, np.where(deep[rows], report.overlap[rows], 0.0))
        np.add.at(out["stored"], who, report.elastic_energy[rows])
    np.add.at(out["deep_count"], report.first[deep], 1)
    return out, report


@pytest.mark.parametrize("half_pairs", [True, False])
def test_the_digest_says_what_the_report_says(device, half_pairs, monkeypatch):
    if half_pairs and device != "cpu":
        pytest.skip("half pairs are the CPU's layout")
    monkeypatch.setattr(solver_module, "HALF_PAIRS_ON_CPU", half_pairs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = wd.Simulation(overlapping_scene(3), device=device, initial_overlap_speed=0.1)
    expected, report = report_digest(sim)
    got = sim.solver.summarize_contacts(sim.state, sim.contacts_history, INITIAL_OVERLAP_TOLERANCE)
    kinds = set(report.kind[report.overlap / RADIUS > INITIAL_OVERLAP_TOLERANCE])
    assert kinds == {"particle", "plane", "mesh"}, f"the scene must have deep contacts of every kind, got {kinds}"
    assert expected["deep_count"].sum() > 20
    # float32 on the device against float64 sums of float32 records on the host
    np.testing.assert_allclose(got["deepest"], expected["deepest"], rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(got["deep_overlap"], expected["deep_overlap"], rtol=1e-5, atol=1e-12)
    np.testing.assert_array_equal(got["deep_count"], expected["deep_count"])
    np.testing.assert_allclose(got["stored"], expected["stored"], rtol=1e-5, atol=1e-12)
    # the partner named for the deepest contact is one whose overlap ratio is the deepest
    n = sim.model.particle_count
    planes = sim.model.plane_point.shape[0]
    for i in np.nonzero(got["deepest"] > 0.0)[0][:20]:
        code = int(got["deepest_partner"][i])
        if code < n:
            mine = ((report.first == i) & (report.second == code)) | ((report.first == code) & (report.second == i))
            mine &= report.kind == "particle"
        elif code < n + planes:
            mine = (report.first == i) & (report.second == code - n) & (report.kind == "plane")
        else:
            mine = (report.first == i) & (report.second == code - n - planes) & (report.kind == "mesh")
        assert mine.sum() == 1, (i, code)
        assert np.isclose(report.overlap[mine][0] / RADIUS, got["deepest"][i], rtol=1e-5)


def test_building_a_simulation_makes_no_contact_report(monkeypatch):
    """The start-up overlap check (and the release of spheres created overlapping) reads the
    digest, not a contact report; it still finds, holds and names what it did."""

    def no_report(*args, **kwargs):
        raise AssertionError("a contact report was made")

    monkeypatch.setattr(solver_module.Solver, "report_contacts", no_report)
    with pytest.warns(UserWarning, match=r"contacts start overlapping \(deepest [0-9.]+% of the smaller radius"):
        sim = wd.Simulation(overlapping_scene(4), device="cpu", initial_overlap_speed=0.1)
    assert sim.relaxation.active and sim.relaxation.held.any()
    sim.step(250)  # past the first release updates (every 100 steps)
    scene = overlapping_scene(5)
    scene.add_sphere((0.03, 0.03, 0.15), RADIUS, ROCK)
    scene.add_sphere((0.03, 0.03, 0.15 + 1.2 * RADIUS), RADIUS, ROCK)
    with pytest.raises(ValueError, match=r"particle 75 and particle 76 are created overlapping by 80\.0% of the "
                                         r"smaller radius, more than overlap_limit 30%"):
        wd.Simulation(scene, device="cpu")


def test_the_elastic_energy_is_the_reports_sum(device, monkeypatch):
    """Simulation.elastic_energy (and so energy() and the ledger) from the digest's shares equals
    the report's sum over its contacts, pairs, planes and mesh walls, on both pair layouts."""
    for half_pairs in ([True, False] if device == "cpu" else [False]):
        monkeypatch.setattr(solver_module, "HALF_PAIRS_ON_CPU", half_pairs)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sim = wd.Simulation(overlapping_scene(6), device=device, initial_overlap_speed=0.1)
        sim.step(40)  # springs loaded: tangential and rolling energy too
        report = sim.contacts()
        assert set(report.kind) == {"particle", "plane", "mesh"}
        expected = float(report.elastic_energy.sum())
        assert expected > 0.0
        assert sim.elastic_energy() == pytest.approx(expected, rel=1e-6)
        assert sim.energy().elastic == pytest.approx(expected, rel=1e-6)


def test_a_reading_scope_evaluates_the_contacts_once(device, monkeypatch):
    """Inside Simulation.reading() the report and the elastic energy come from one evaluation,
    equal to what each says outside the scope; a step inside the scope evaluates again."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = wd.Simulation(overlapping_scene(7), device=device, initial_overlap_speed=0.1)
    sim.step(40)
    outside = sim.contacts()
    elastic = sim.elastic_energy()
    evaluations = []
    original = solver_module.Solver.report_and_summarize_contacts

    def counted(self, *args, **kwargs):
        evaluations.append(sim.step_count)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(solver_module.Solver, "report_and_summarize_contacts", counted)
    with sim.reading():
        assert sim.elastic_energy() == elastic  # the same kernels wrote the same digest
        report = sim.contacts()
        assert sim.contacts() is report and evaluations == [40]
        for field in ("kind", "first", "second", "overlap", "normal_force", "tangential_force", "elastic_energy"):
            np.testing.assert_array_equal(getattr(report, field), getattr(outside, field), err_msg=field)
        with sim.reading():  # nested: the outer scope's evaluation
            assert sim.contacts() is report
        sim.step(5)
        moved = sim.contacts()
        assert moved is not report and evaluations == [40, 45]
        assert not np.array_equal(moved.overlap, report.overlap)
    assert sim.contacts() is not moved and evaluations == [40, 45]  # outside: no sharing


def test_read_once_shares_a_host_copy_inside_a_reading_scope():
    """Simulation.read_once: one read per key and scope (what the sensors share each sample), a
    fresh one after a step inside the scope, and every call its own read outside a scope."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = wd.Simulation(overlapping_scene(8), device="cpu", initial_overlap_speed=0.1)
    reads = []

    def read():
        reads.append(sim.step_count)
        return sim.state.positions.numpy().astype(np.float64)

    with sim.reading():
        first = sim.read_once("x", read)
        assert sim.read_once("x", read) is first and reads == [0]
        sim.read_once("y", read)
        assert reads == [0, 0]  # another key, another read
        sim.step(3)
        moved = sim.read_once("x", read)
        assert moved is not first and reads == [0, 0, 3] and not np.array_equal(moved, first)
    sim.read_once("x", read)
    sim.read_once("x", read)
    assert reads == [0, 0, 3, 3, 3]
