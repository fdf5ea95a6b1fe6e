"""Contact and neighbour rows left at their default size grow on overflow: the simulation goes
back to its last good state, widens the rows (history kept column by column) and runs the steps
since again, so the result equals that of a run with the wider rows from the start, bit for bit
on the CPU. A size the user set is kept (CapacityError).

The scene: a face-centred cubic block of equal spheres (12 neighbours each inside) in a box whose
walls hold it, the spheres of each horizontal layer just touching (0.02 % overlap, below the
initial-overlap tolerance), the layers 0.05 % apart. The interior spheres start with 4 contacts
(and the rows of 8 of equal spheres); once the block lands, gravity closes the layers and they
touch 12, mid-run (the rows grow from 8 to 12 at t = 0.68 ms, 40 steps in).
"""

import re
import warnings

import numpy as np
import pytest

import warpdem as wd
import warpdem.solver as solver_module
from warpdem.checkpoint import load_checkpoint, save_checkpoint
from warpdem.clumps import ClumpTemplate
from warpdem.kernels.alarms import NO_PARTICLE
from warpdem.ledger import EnergyLedger
import warpdem.rows as rows_module
from warpdem.rows import MAX_ROW_COLUMNS, RowSizes

R = 0.005  # [m]
CELLS = 3
"""FCC cells per side (108 spheres)."""
BASIS = np.array([(0.0, 0.0, 0.0), (0.5, 0.5, 0.0), (0.5, 0.0, 0.5), (0.0, 0.5, 0.5)])
"""The FCC cell's four spheres [cells]; 0-1 and 2-3 are neighbours in the same layer."""
STATE = ("positions", "position_residuals", "velocities", "angular_velocities", "orientations", "forces",
         "torques", "dissipated")
HISTORY = ("other", "spring", "rolling", "count")


def fcc_block(*, vertical=1.0005, clumps=False, escaping=False, **options):
    """The block (``vertical``: layer spacing relative to touching; 0.9998 makes every contact at
    t = 0), EPSD rolling, watchdog chunks of 20 steps (``options`` go to Simulation); ``clumps``:
    each pair of neighbours of a layer in a cell is one rigid two-sphere clump; ``escaping``: a
    sphere above the block rises into a sink at 1 m/s, in steps 40 to 60 (the chunk that
    overflows). Returns (Simulation, warnings about rows). No skin unless ``options`` give one."""
    options.setdefault("neighbor_skin", 0.0)
    rock = wd.Material(density=2500.0, shear_modulus=1.0e8, poisson_ratio=0.25, restitution=0.5,
                       static_friction=0.5, rolling_friction=0.05)
    side = 2.0 * np.sqrt(2.0) * R * 0.9998  # cell edge: layer neighbours overlap by 0.02 %
    scale = np.array([side, side, side * vertical / 0.9998])
    cells = np.stack(np.meshgrid(*[np.arange(CELLS)] * 3, indexing="ij"), -1).reshape(-1, 1, 3)
    centers = (cells + BASIS[None]) * scale + R  # (cells, 4, 3)
    width = (CELLS - 0.5) * side + 2.0 * R * 0.9998
    scene = wd.Scene()
    scene.add_box((0.0, 0.0, 0.0), (width, width, 20.0 * R * CELLS), rock)
    if clumps:
        for a, b in ((0, 1), (2, 3)):
            half = 0.5 * (BASIS[b] - BASIS[a]) * scale
            scene.add_clumps(ClumpTemplate([(-half, R), (half, R)]), 0.5 * (centers[:, a] + centers[:, b]), rock)
    else:
        scene.add_spheres(centers.reshape(-1, 3), R, rock)
    if escaping:
        scene.add_sphere((0.5 * width, 0.5 * width, 0.2), R, rock, velocity=(0.0, 0.0, 1.0))
        scene.add_sink((0.0, 0.0, 0.2 + 0.85e-3), (width, width, 0.25), name="above")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sim = wd.Simulation(scene, contact_model=wd.HertzMindlin(rolling_model="epsd"),
                            **{"device": "cpu", "watchdog_interval": 20, **options})
    return sim, [str(w.message) for w in caught if "rows grew" in str(w.message)]


def stepped(sim, steps):
    """``sim`` after ``steps`` steps, and the warnings about rows they gave."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sim.step(steps)
    return [str(w.message) for w in caught if "rows" in str(w.message)]


def assert_same_run(a, b):
    """Bit-identical state and contact history."""
    for name in STATE:
        assert np.array_equal(getattr(a.state, name).numpy(), getattr(b.state, name).numpy()), name
    for name in HISTORY:
        assert np.array_equal(getattr(a.contacts_history, name).numpy(), getattr(b.contacts_history, name).numpy()), name
    assert a.time == b.time and a.step_count == b.step_count


def went_back_to(message) -> float:
    return float(re.search(r"went back to t = (\S+) s", message).group(1))


@pytest.fixture(params=["half", "full"])
def layout(request, monkeypatch):
    """The CPU's half pairs, and CUDA's full rows run on the CPU."""
    monkeypatch.setattr(solver_module, "HALF_PAIRS_ON_CPU", request.param == "half")
    return request.param


@pytest.mark.parametrize("skin", [0.0, 0.4])
def test_rows_that_overflow_mid_run_grow_and_the_rerun_equals_wide_rows_from_the_start(layout, skin):
    grown, at_start = fcc_block(neighbor_skin=skin)
    assert grown.contacts_history.capacity == 8 and not at_start
    messages = stepped(grown, 200)
    grew = "contact rows grew from 8 to 12 columns" if skin == 0.0 else (
        "contact rows grew from 8 to 12 and neighbour rows from 16 to 20 columns")  # neighbours >= contacts
    assert len(messages) == 1 and grew in messages[0]
    assert "max_contacts_per_particle=12" in messages[0]
    assert went_back_to(messages[0]) > 0.0  # from a good state of the run, with contacts and springs
    assert grown.contacts_history.capacity == 12 and grown.row_sizes.contacts == 12
    assert grown.solver.search.neighbors.shape[1] == (12 if skin == 0.0 else 12 + 8)  # + the skin margin
    wide, _ = fcc_block(neighbor_skin=skin, max_contacts_per_particle=12)
    assert not stepped(wide, 200)
    assert_same_run(grown, wide)
    # the widened rows carry plane contacts (listed after the particles) with their history
    other, count = grown.contacts_history.other.numpy(), grown.contacts_history.count.numpy()
    n = grown.model.particle_count
    listed = np.arange(12)[None, :] < count[:, None]
    planes = listed & (other >= n)
    assert planes.sum() > 20 and np.all(np.linalg.norm(grown.contacts_history.spring.numpy()[planes], axis=1) > 0.0)
    if layout == "full":  # each pair in both rows: the new columns hold entries
        assert listed.sum(axis=1).max() > 8


def test_rows_that_overflow_at_the_start_grow_from_the_initial_state():
    """Every contact exists at t = 0: the rows grow while the simulation is built, from the initial
    state; with a skin the neighbour rows grow too, each apart."""
    grown, messages = fcc_block(vertical=0.9998)
    assert len(messages) == 1 and "contact rows grew from 8 to 12" in messages[0] and went_back_to(messages[0]) == 0.0
    wide, quiet = fcc_block(vertical=0.9998, max_contacts_per_particle=12)
    assert not quiet
    assert not stepped(grown, 40) and not stepped(wide, 40)
    assert_same_run(grown, wide)
    # a skin of 1.5 R holds the first three shells of neighbours of the crystal: 42 a sphere, more
    # than the 25 + 12 columns the default gives that skin (8 x (3.5 / 2.4)^3, sized for random packings)
    grown, messages = fcc_block(vertical=0.9998, neighbor_skin=1.5)
    assert messages[0].startswith("contact rows grew from 8 to 12 and neighbour rows from 37 to 57 columns")
    assert "Pass max_contacts_per_particle=12 and max_neighbors_per_particle=38 to Simulation" in messages[0]
    assert grown.solver.search.neighbors.shape[1] == 57 and grown.contacts_history.capacity == 12
    wide, quiet = fcc_block(vertical=0.9998, neighbor_skin=1.5, max_contacts_per_particle=12,
                            max_neighbors_per_particle=60)
    assert not quiet
    assert not stepped(grown, 40) and not stepped(wide, 40)
    assert_same_run(grown, wide)


def test_clump_spheres_rows_grow_and_the_clumps_rerun_exactly():
    """The block of two-sphere clumps (a clump's own spheres are no contact: 11 at most): the clump
    state goes back with the spheres'."""
    grown, _ = fcc_block(clumps=True)
    messages = stepped(grown, 120)
    assert len(messages) == 1 and "contact rows grew from 8 to 12" in messages[0] and went_back_to(messages[0]) > 0.0
    wide, _ = fcc_block(clumps=True, max_contacts_per_particle=12)
    assert not stepped(wide, 120)
    assert_same_run(grown, wide)
    assert np.array_equal(grown.clump_positions(), wide.clump_positions())
    assert np.array_equal(grown.clump_angular_velocities(), wide.clump_angular_velocities())


def test_a_rerun_counts_what_left_once():
    """A sphere that enters a sink in the chunk that is run again is removed (and counted) once."""
    grown, _ = fcc_block(escaping=True)
    messages = stepped(grown, 80)
    assert len(messages) == 1 and went_back_to(messages[0]) == pytest.approx(40 * grown.dt)
    wide, _ = fcc_block(escaping=True, max_contacts_per_particle=12)
    stepped(wide, 80)
    assert grown.removed()["above"][0] == 1
    assert grown.removed() == wide.removed()
    assert_same_run(grown, wide)


def test_rows_grow_again_where_they_overflow_again(monkeypatch):
    """Rows grown to exactly the count an overflow reported (no 1.5 x) overflow again in a later
    chunk (8 -> 9 -> 12 with chunks of 10 steps): each growth reruns its own chunk, and the run
    still equals the wide one."""
    monkeypatch.setattr(rows_module, "ROW_GROWTH", 1.0)
    grown, _ = fcc_block(watchdog_interval=10)
    messages = stepped(grown, 100)
    sizes = [int(re.search(r"contact rows grew from \d+ to (\d+)", m).group(1)) for m in messages]
    assert sizes == [9, 12] and grown.contacts_history.capacity == 12
    assert 0.0 < went_back_to(messages[0]) < went_back_to(messages[1])
    wide, _ = fcc_block(watchdog_interval=10, max_contacts_per_particle=12)
    stepped(wide, 100)
    assert_same_run(grown, wide)


def test_a_second_overflow_of_the_same_chunk_goes_back_to_the_same_state():
    """Should the rerun of a chunk overflow again, the state goes back to the chunk's start again
    (the copy of it is taken again in the wider rows)."""
    sim, _ = fcc_block()
    start = {name: getattr(sim.contacts_history, name).numpy() for name in HISTORY}
    x0 = sim.positions()
    stepped(sim, 20)  # one chunk from t = 0, no overflow
    for needed, columns in ((9, 12), (13, 18)):
        with pytest.warns(UserWarning, match=f"contact rows grew from .* to {columns} columns"):
            assert sim._grow_full_rows(np.array([NO_PARTICLE, NO_PARTICLE, needed, 0, 0]))
        assert sim.time == 0.0 and sim.contacts_history.capacity == columns
        assert np.array_equal(sim.positions(), x0)
        for name in ("other", "spring", "rolling"):
            rows = getattr(sim.contacts_history, name).numpy()
            assert np.array_equal(rows[:, :8], start[name]) and not rows[:, 8:].any()
        assert np.array_equal(sim.contacts_history.count.numpy(), start["count"])


def test_a_row_size_that_is_set_is_kept():
    sim, _ = fcc_block(max_contacts_per_particle=8)
    with pytest.raises(wd.CapacityError, match=r"contact rows hold 8: pass max_contacts_per_particle >= "):
        stepped(sim, 200)
    assert sim.contacts_history.capacity == 8
    with pytest.raises(wd.CapacityError, match=r"neighbour rows hold 24: pass max_neighbors_per_particle >= 42"):
        fcc_block(vertical=0.9998, neighbor_skin=1.5, max_neighbors_per_particle=16)
    # set contact rows, unset neighbour rows with a skin: the neighbour rows grow alone
    sim, messages = fcc_block(vertical=0.9998, neighbor_skin=1.5, max_contacts_per_particle=12)
    assert messages[0].startswith("neighbour rows grew from 37 to 57 columns") and sim.contacts_history.capacity == 12
    assert "Pass max_neighbors_per_particle=38 to Simulation" in messages[0]


def test_energy_ledger_after_growth_books_each_step_once():
    """The rerun's losses replace those of the steps it repeats: the ledger of the grown run is that
    of the wide run, sample by sample, and its balance closes."""
    entries = []
    for options in (dict(), dict(max_contacts_per_particle=12)):
        sim, _ = fcc_block(**options)
        ledger = EnergyLedger(sim)
        samples = [ledger.sample()]
        for _ in range(10):
            stepped(sim, 20)
            samples.append(ledger.sample())
        entries.append(samples)
    assert [e.as_dict() for e in entries[0]] == [e.as_dict() for e in entries[1]]
    last = entries[0][-1]
    assert last.dissipated_normal > 0.0 and last.dissipated_sliding > 0.0
    assert abs(last.residual_percent) < 1.0


def test_checkpoint_of_grown_rows_restarts_in_default_rows(layout, tmp_path):
    """A checkpoint written after the rows grew (12 columns) restarts a simulation built with the
    defaults (8 columns: they widen to the file's) as the uninterrupted run continues; a set size
    that is too small is refused; rows wider than the file's take its entries."""
    run, _ = fcc_block()
    stepped(run, 100)
    assert run.contacts_history.capacity == 12
    path = save_checkpoint(run, tmp_path / "grown.h5")
    restarted, _ = fcc_block()
    load_checkpoint(restarted, path)
    assert restarted.contacts_history.capacity == 12 and restarted.row_sizes.contacts == 12
    assert not stepped(restarted, 60) and not stepped(run, 60)
    assert_same_run(restarted, run)
    small, _ = fcc_block(max_contacts_per_particle=8)
    with pytest.raises(ValueError, match=r"contact rows hold 12 columns, this simulation's max_contacts_per_particle "
                                         r"= 8: build it with max_contacts_per_particle >= 12, or leave it unset"):
        load_checkpoint(small, path)
    # a checkpoint of rows of 8 (before they grew) into rows of 12 set from the start
    early, _ = fcc_block()
    stepped(early, 20)
    path = save_checkpoint(early, tmp_path / "early.h5")
    wide, _ = fcc_block(max_contacts_per_particle=12)
    load_checkpoint(wide, path)
    reference, _ = fcc_block(max_contacts_per_particle=12)
    stepped(reference, 20)
    assert_same_run(wide, reference)
    assert not stepped(wide, 100) and not stepped(reference, 100)
    assert_same_run(wide, reference)


def test_row_growth_arithmetic():
    rows = RowSizes(contacts=8, neighbors=8, skin=False, contacts_grow=True, neighbors_grow=True,
                    neighbors_follow=True)
    assert rows.grown(9, 0) == RowSizes(12, 12, False, True, True, True)  # 1.5 x at least
    assert rows.grown(20, 0).contacts == 20  # or what is needed
    assert rows.grown(0, 10).contacts == 12  # the neighbours are the contacts: both grow
    assert rows.grown(MAX_ROW_COLUMNS + 1, 0) is None
    big = RowSizes(400, 400, False, True, True, True)
    assert big.grown(450, 0).contacts == MAX_ROW_COLUMNS  # capped
    assert RowSizes(8, 8, False, False, False, True).grown(9, 0) is None  # set by the user
    skin = RowSizes(contacts=8, neighbors=16, skin=True, contacts_grow=True, neighbors_grow=True,
                    neighbors_follow=False)
    assert skin.neighbor_rows == 24
    assert skin.grown(0, 42) == RowSizes(8, 28, True, True, True, False)  # 28 + 14 = 42 columns
    assert skin.grown(30, 0) == RowSizes(30, 30, True, True, True, False)  # contacts are found among neighbours
    assert skin.holding(12) == RowSizes(12, 16, True, True, True, False) and skin.holding(6) is skin
    assert RowSizes(8, 16, True, False, True, False).holding(12) is None
