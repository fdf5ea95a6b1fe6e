"""The hashed cell list (kernels/neighbors.py) against brute force, and the step it serves:
sorted rows, parked slots and hash collisions, no allocation in a rebuild, the skin's conditional
rebuild inside a graph, and how many launches a step takes."""

import math
import warnings

import numpy as np
import pytest
import warp as wp

import warpdem as wd
from warpdem.kernels.alarms import ALARM_COUNT
from warpdem.kernels.insertion import PARK_OFFSET
from warpdem.solver import NeighborSearch


def rock(**kw):
    values = dict(density=2500.0, shear_modulus=1.0e8, poisson_ratio=0.25)
    values.update(kw)
    return wd.Material(**values)


def brute_force_pairs(centers, radii, skin=0.0, live=None):
    d = np.linalg.norm(centers[:, None, :] - centers[None, :, :], axis=2)
    reach = radii[:, None] + radii[None, :] + skin
    close = (d < reach) & ~np.eye(len(radii), dtype=bool)
    if live is not None:
        close &= live[:, None] & live[None, :]
    i, j = np.nonzero(close)
    return set(zip(i.tolist(), j.tolist()))


def rows_of(search, count):
    rows, counts = search.neighbors.numpy(), search.row_counts()
    return [rows[i, :counts[i]].tolist() for i in range(count)]


def f32(a):
    return np.asarray(a).astype(np.float32).astype(np.float64)


@pytest.mark.parametrize("cell_in_r_min", [0.7, 3.0, 12.0, 20.5, 30.5, 40.5])
@pytest.mark.parametrize("skin_in_r_min", [0.0, 0.4])
def test_rows_equal_brute_force_and_ascend(device, cell_in_r_min, skin_in_r_min):
    """6:1 size ratio, cells from 0.7 to 40.5 R_min, with and without a skin: exactly the pairs
    of an O(N^2) check, each row ascending in partner index."""
    rng = np.random.default_rng(3)
    count, r_min = 400, 0.002
    radii = r_min * np.exp(rng.uniform(0.0, math.log(6.0), count))
    radii[0], radii[1] = r_min, 6.0 * r_min
    centers = rng.uniform(-0.04, 0.05, (count, 3))  # both signs of the cell coordinates
    scene = wd.Scene()
    scene.add_spheres(centers, radii, rock())
    model, state = scene.finalize(device=device)
    skin = skin_in_r_min * r_min
    search = NeighborSearch(model, cell_size=cell_in_r_min * r_min, capacity=96, skin=skin)
    alarms = wp.zeros(ALARM_COUNT, dtype=wp.int32, device=device)
    search.update(state, alarms)
    assert alarms.numpy()[3] == 0
    rows = rows_of(search, count)
    assert all(row == sorted(row) for row in rows)
    found = {(i, j) for i, row in enumerate(rows) for j in row}
    expected = brute_force_pairs(f32(centers), f32(radii), float(np.float32(skin)))
    assert len(expected) > 300
    assert found == expected
    assert search.rebuild_count == 1


def test_sparse_scene_with_parked_slots_and_hash_collisions(device):
    """Live spheres spread over 20 m (far more cells than buckets, so buckets are shared) and half
    the slots parked: rows list live partners only and equal brute force."""
    rng = np.random.default_rng(5)
    count, radius = 600, 0.01
    # small clusters scattered over a large box, so there are contacts to find
    seeds = rng.uniform(-10.0, 10.0, (count // 6, 3))
    centers = np.repeat(seeds, 6, axis=0) + rng.uniform(-0.02, 0.02, (count, 3))
    scene = wd.Scene()
    scene.add_spheres(centers, radius, rock())
    model, state = scene.finalize(device=device)
    live = np.ones(count, dtype=bool)
    live[1::2] = False
    x = centers.copy()
    slots = np.flatnonzero(~live)
    x[slots] = PARK_OFFSET + 4.0 * radius * np.stack([slots % 64, (slots // 64) % 64, slots // 4096], axis=1)
    state.positions.assign(x.astype(np.float32))
    model.particle_active.assign(live.astype(np.int32))
    search = NeighborSearch(model, cell_size=2.0 * radius, capacity=32)
    # the hash of kernels/neighbors.py: distinct occupied cells do share buckets here
    cells = np.unique(np.floor(f32(x[live]) / (2.0 * radius)).astype(np.int64), axis=0)
    blocks = (cells >> 2).astype(np.uint32)
    mixed = (blocks[:, 0] * np.uint32(73856093)) ^ (blocks[:, 1] * np.uint32(19349663)) ^ (
        blocks[:, 2] * np.uint32(83492791))
    local = ((cells[:, 2] & 3) << 4 | (cells[:, 1] & 3) << 2 | (cells[:, 0] & 3)).astype(np.uint32)
    buckets = ((mixed << np.uint32(6)) | local) & np.uint32(search.cell_head.shape[0] - 1)
    assert len(np.unique(buckets)) < len(cells)
    alarms = wp.zeros(ALARM_COUNT, dtype=wp.int32, device=device)
    search.update(state, alarms)
    rows = rows_of(search, count)
    assert all(rows[i] == [] for i in slots)
    found = {(i, j) for i, row in enumerate(rows) for j in row}
    expected = brute_force_pairs(f32(x), np.full(count, radius), live=live)
    assert len(expected) > 100
    assert found == expected


def test_rebuild_creates_no_arrays(device, monkeypatch):
    """A rebuild only launches kernels on preallocated storage (so it may sit in a conditional
    graph node, where CUDA forbids allocations)."""
    rng = np.random.default_rng(1)
    scene = wd.Scene()
    scene.add_spheres(rng.uniform(0.0, 0.05, (200, 3)), 0.003, rock())
    model, state = scene.finalize(device=device)
    search = NeighborSearch(model, cell_size=0.006, capacity=32, skin=0.001)
    alarms = wp.zeros(ALARM_COUNT, dtype=wp.int32, device=device)
    search.rebuild(state, alarms)  # compile first
    created, launches = [], []
    original_init, original_launch, original_fill = wp.array.__init__, wp.launch, wp.array.fill_

    def counting_init(self, *args, **kwargs):
        created.append(1)
        original_init(self, *args, **kwargs)

    def counting_launch(*args, **kwargs):
        launches.append(1)
        return original_launch(*args, **kwargs)

    def counting_fill(self, *args, **kwargs):
        launches.append(1)
        return original_fill(self, *args, **kwargs)

    monkeypatch.setattr(wp.array, "__init__", counting_init)
    monkeypatch.setattr(wp, "launch", counting_launch)
    monkeypatch.setattr(wp.array, "fill_", counting_fill)
    search.rebuild(state, alarms)
    assert created == []
    assert len(launches) == 3  # insert, rows, clear (a kernel, or a memset on the CPU)


def settling_box(device, skin):
    rng = np.random.default_rng(4)
    mat = rock(restitution=0.5, static_friction=0.5, rolling_friction=0.02)
    scene = wd.Scene()
    scene.add_box((0.0, 0.0, 0.0), (0.06, 0.06, 0.5), mat)
    k = np.arange(120)
    centers = np.stack([k % 5, (k // 5) % 5, k // 25], axis=1) * 0.0115 + 0.008
    scene.add_spheres(centers + rng.uniform(-5e-4, 5e-4, centers.shape), rng.uniform(0.004, 0.005, len(k)), mat)
    return wd.Simulation(scene, rayleigh_fraction=0.2, device=device, neighbor_skin=skin)


@pytest.mark.parametrize("skin", [0.0, 0.4])
def test_graph_steps_equal_eager_steps(device, skin):
    """The step captured in a graph (with a skin: the rebuild as a conditional node) gives the
    same positions, bit for bit, and the same number of rebuilds as the step launched eagerly."""
    graphed, eager = settling_box(device, skin), settling_box(device, skin)
    for _ in range(5):
        graphed.step(397)  # 24 replays of the long graph, 6 of the two-step graph, 1 of the one-step graph
        for _ in range(397):
            eager.solver.step(eager.state, eager.contacts_history, eager.dt)
    assert set(graphed._graphs) == {1, 2, 16}  # the three graphs ran
    assert np.array_equal(graphed.state.positions.numpy(), eager.state.positions.numpy())
    assert np.array_equal(graphed.state.velocities.numpy(), eager.state.velocities.numpy())
    rebuilds = graphed.solver.search.rebuild_count
    assert rebuilds == eager.solver.search.rebuild_count
    if skin > 0.0:
        assert 3 <= rebuilds < 1985 / 10  # rebuilt now and then, not every step
    else:
        assert rebuilds == 1986  # the first evaluation and every step


def count_step_launches(sim) -> int:
    launches = []
    original = wp.launch

    def counting(*args, **kwargs):
        launches.append(args[0] if args else kwargs.get("kernel"))
        return original(*args, **kwargs)

    wp.launch = counting
    try:
        sim.solver.step(sim.state, sim.contacts_history, sim.dt)
    finally:
        wp.launch = original
    return len(launches)


def test_a_plain_step_is_four_launches():
    """Spheres and planes: without a skin kick-drift (filling the cell list), neighbour rows,
    contacts, kick (emptying it); with a skin and no rebuild due, kick-drift (with the
    displacement check), contacts, kick; with rolling friction, either way, the count of each
    contact row's entries before the contacts (the rolling caps' shares), unless the kick-drift
    copies them (full rows: ``drift_counts_shares``); a due rebuild adds the
    plane masks, insert, rows, clear. Energy tracking (on by default) adds no launch: without
    mesh walls or clumps the contact kernel books the losses itself."""
    sim = settling_box("cpu", 0.0)
    assert sim.solver.track_energy
    assert sim.model.features.rolling_friction
    assert sim.solver.drift_counts_shares == (not sim.solver.half_pairs)
    shares = 0 if sim.solver.drift_counts_shares else 1
    assert count_step_launches(sim) == 4 + shares
    assert np.all(sim.solver.search.cell_head.numpy() == -1)  # emptied again by the kick
    skinned = settling_box("cpu", 0.4)
    skinned.step(2)
    assert skinned.solver.search.rebuild_flag.numpy()[0] == 0
    assert count_step_launches(skinned) == 3 + shares
    skinned.solver.search.invalidate()
    launches = count_step_launches(skinned)
    masks = 1 if skinned.solver.search.plane_mask.shape[0] > 0 else 0
    assert masks == 1
    # + plane masks + insert + rows; the clear is a memset on the CPU (a kernel on CUDA)
    assert launches == 5 + masks + shares
    assert np.all(skinned.solver.search.cell_head.numpy() == -1)


def test_a_step_interrupted_between_drift_and_kick_leaves_the_cell_list_empty(monkeypatch):
    """Where the drift fills the cell list, an exception before the kick (a keyboard interrupt
    in an eager step) still leaves the buckets empty, so the next step lists no particle twice."""
    sim = settling_box("cpu", 0.0)
    reference = settling_box("cpu", 0.0)

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(sim.solver, "eval_contact_forces", interrupted)
    with pytest.raises(KeyboardInterrupt):
        sim.solver.step(sim.state, sim.contacts_history, sim.dt)
    monkeypatch.undo()
    assert np.all(sim.solver.search.cell_head.numpy() == -1)
    sim.solver.search.update(sim.state, sim.solver.alarms)
    reference.solver.step(reference.state, reference.contacts_history, reference.dt)
    assert rows_of(sim.solver.search, 120) == rows_of(reference.solver.search, 120)


def test_cells_too_small_for_the_largest_query_are_refused(device):
    """A query may span at most MAX_QUERY_SPAN cells along an axis; smaller cells are refused
    with the smallest cell that works, instead of truncating the query."""
    scene = wd.Scene()
    scene.add_spheres([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0]], [0.01, 0.01], rock())
    model, _ = scene.finalize(device=device)
    with pytest.raises(ValueError, match=r"grid cell .* too small .* use a cell of at least"):
        NeighborSearch(model, cell_size=0.01 / 300.0, capacity=8)
    NeighborSearch(model, cell_size=0.01 / 200.0, capacity=8)  # 802 cells per axis: allowed


@pytest.mark.parametrize("kick_empties", [False, True])
def test_the_kick_or_a_memset_empties_the_cells_with_the_same_result(kick_empties):
    """Both ways of emptying the buckets a drift filled (the kick's strided clear, used on CUDA,
    and the memset after the rows, used on the CPU) leave them empty and give the same steps."""
    sim, reference = settling_box("cpu", 0.0), settling_box("cpu", 0.0)
    sim.solver.kick_empties_cells = kick_empties
    reference.solver.kick_empties_cells = not kick_empties
    for _ in range(30):
        sim.solver.step(sim.state, sim.contacts_history, sim.dt)
        reference.solver.step(reference.state, reference.contacts_history, reference.dt)
    assert np.all(sim.solver.search.cell_head.numpy() == -1)
    assert np.array_equal(sim.state.positions.numpy(), reference.state.positions.numpy())
    assert rows_of(sim.solver.search, 120) == rows_of(reference.solver.search, 120)


@pytest.mark.parametrize("skin", [0.0, 0.4])
def test_a_pair_touching_only_with_the_residuals_is_in_the_rows(skin):
    """Two spheres 5.6e-9 m into each other by their compensated positions, while their float32
    positions alone put them 4.3e-8 m apart (x = 1 m: a float32 spacing is 1.2e-7 m there): the
    rows hold the pair and the contact kernel finds the contact, with a skin and without. The
    rows' test once used the float32 positions alone: without a skin the contact was missed, with
    one it was found, and the skin changed the trial transfer's result after 2500 steps."""
    radius = 0.010004081763327122  # a float32, chosen so that the float32 difference rounds up
    far = 1.0200081585266543
    hi = np.float32(far)
    assert (hi - np.float32(1.0)) ** 2 >= np.float32(2.0 * radius) ** 2 and far - 1.0 < 2.0 * radius
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    scene.add_spheres([(1.0, 0.0, 0.0), (far, 0.0, 0.0)], radius, rock(restitution=0.5, static_friction=0.5))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = wd.Simulation(scene, device="cpu", neighbor_skin=skin)
    assert sim.state.position_residuals.numpy()[1, 0] != 0.0
    report = sim.contacts()
    assert list(report.kind) == ["particle"]
    assert 0.0 < report.overlap[0] < 1.0e-8


@pytest.mark.parametrize("rolling_model", ["epsd", "constant"])
def test_a_skin_changes_no_result(rolling_model):
    """100 spheres thrown about a box, rolling friction 0.1: with a 0.4 R_min skin (rows rebuilt
    about 50 times in 1500 steps) the positions and velocities equal those without a skin bit for
    bit. A body's one-step rolling cap is shared among its contacts; counting the rows' entries
    for it made the skin's extra candidates matter (1.8e-3 m apart with EPSD, 3.5e-3 m with the
    constant torque, after 1500 steps); the rows' touching entries are counted instead."""

    def build(skin):
        mat = rock(restitution=0.5, static_friction=0.5, rolling_friction=0.1)
        scene = wd.Scene()
        rng = np.random.default_rng(2)
        lattice = np.array([[i % 5, (i // 5) % 5, i // 25] for i in range(100)], dtype=float)
        scene.add_spheres(lattice * 0.0205 + 0.012 + rng.uniform(-5e-4, 5e-4, (100, 3)), 0.01, mat,
                          velocities=rng.normal(0.0, 0.2, (100, 3)))
        scene.add_box((0.0, 0.0, 0.0), (0.13, 0.13, 1.0), mat)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return wd.Simulation(scene, device="cpu", neighbor_skin=skin,
                                 contact_model=wd.HertzMindlin(rolling_model=rolling_model))

    plain, skinned = build(0.0), build(0.4)
    plain.step(1500)
    skinned.step(1500)
    assert skinned.solver.search.rebuild_count > 10  # the rows were kept across steps in between
    assert plain.energy().dissipated > 0.0
    np.testing.assert_array_equal(skinned.positions(), plain.positions())
    np.testing.assert_array_equal(skinned.velocities(), plain.velocities())
    np.testing.assert_array_equal(skinned.angular_velocities(), plain.angular_velocities())


@pytest.mark.slow
def test_a_skin_changes_no_result_in_the_trial_transfer_with_rocks():
    """The trial transfer with 3-sphere rocks (clumps, mesh chute, belts, a factory inserting and
    slots reused) for 0.4 s, with and without a 0.4 R_min skin: the same positions bit for bit
    (measured over 0.6 s: identical, rows rebuilt 8858 times without a skin and 829 with it)."""
    import importlib.util
    import os

    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scenes", "trial_transfer.py")
    spec = importlib.util.spec_from_file_location("trial_transfer_for_skin", path)
    trial = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(trial)
    runs = []
    for skin in (0.0, 0.4):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sim = trial.build(device="cpu", feed_rate=200.0, shape="rock3", neighbor_skin=skin, duration_hint=0.5)
        sim.run(0.4)
        runs.append(sim)
    plain, skinned = runs
    assert skinned.solver.search.skin > 0.0 and plain.solver.search.skin == 0.0
    assert plain.clump_active().sum() > 20
    assert skinned.solver.search.rebuild_count < plain.solver.search.rebuild_count / 4
    np.testing.assert_array_equal(skinned.positions(), plain.positions())
    np.testing.assert_array_equal(skinned.velocities(), plain.velocities())


@pytest.mark.parametrize("lanes", [False, True])
def test_kicks_fused_into_the_next_drift_change_no_result(device, lanes, monkeypatch):
    """``Solver.steps`` gives each step's second half kick in the next step's kick-drift launch
    (``kicks_fuse``: one launch a step fewer), and so do the CPU's steps on two host lanes. The
    trial transfer (belts, CAD chute, factory, removal, the ledger, mesh rows of their own added
    by the kick) over 3,000 steps, fused and with a kick launch each step: state, mesh contact rows
    and removed particles equal bit for bit every 500 steps, replaying step graphs (``lanes``
    False: the CPU's two host lanes off) or the lanes' stage graphs (CPU only)."""
    from test_mesh_skin import assert_identical, trial_scene

    import warpdem.solver as solver_module

    if lanes and device != "cpu":
        pytest.skip("two host lanes are the CPU's")
    monkeypatch.setattr(solver_module, "CPU_MESH_LANE_MIN_SPAN", 0 if lanes else 10**9)
    runs = [trial_scene().build(device=device, feed_rate=400.0, feed_start=0.0, duration_hint=0.5)
            for _ in range(2)]
    if lanes and not runs[0].solver.mesh_lane:
        pytest.skip("no host lanes with CUDA's choices (the mesh stage is not apart)")
    assert runs[0].solver.kicks_fuse
    runs[1].solver.kicks_fuse = False
    for _ in range(6):
        for sim in runs:
            sim.step(500)
        assert_identical(runs[0], runs[1])
        assert runs[0].removed() == runs[1].removed()
    assert runs[0].active().sum() > 100
    assert all(("lanes" in sim._graphs) == lanes for sim in runs)  # the steps went the way the case names
