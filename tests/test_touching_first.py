"""The particle contact kernel that marks the neighbour-row columns that may touch first and then
evaluates those alone (``warpdem.solver.TOUCHING_FIRST``, CUDA's choice) finds the same contacts
and forces as the kernel that walks every column with the full test (the CPU's choice).

On the CPU both kernels run the same arithmetic, so the runs agree to the bit. On CUDA the two
kernels are compiled apart, and the compiler may fuse multiplies and adds differently in each (as
it did for the plane masks), so there the test compares one step from shared states instead."""

import warnings

import numpy as np
import pytest

import warpdem as wd
import warpdem.solver as solver_module
from warpdem.checkpoint import load_checkpoint, save_checkpoint
from warpdem.kernels.contacts import TOUCH_COLUMNS

from test_plane_masks import STATE, box_scene

HISTORY = ("count", "other", "spring", "rolling")


def build(monkeypatch, touching_first, *, rolling_friction, track_energy, half_pairs, device, **options):
    monkeypatch.setitem(solver_module.TOUCHING_FIRST, "cpu" if device == "cpu" else "cuda", touching_first)
    monkeypatch.setattr(solver_module, "HALF_PAIRS_ON_CPU", half_pairs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return wd.Simulation(box_scene(rolling_friction), device=device, neighbor_skin=0.4,
                             track_energy=track_energy, **options)


def rows_of(sim):
    """The contact rows' filled columns: (partners, springs, rolling springs) of each particle."""
    h = sim.contacts_history
    count = h.count.numpy()
    filled = np.arange(h.other.shape[1])[None, :] < count[:, None]
    rolling = h.rolling.numpy()
    return count, np.where(filled, h.other.numpy(), -1), np.where(filled[..., None], h.spring.numpy(), 0.0), \
        (np.where(filled[..., None], rolling, 0.0) if rolling.shape[1] else rolling)


@pytest.mark.parametrize("rolling_friction, track_energy, half_pairs", [
    (0.05, True, True), (0.0, False, True), (0.05, False, False)])
def test_touching_first_finds_the_same_contacts_and_forces(monkeypatch, tmp_path, device, rolling_friction,
                                                           track_energy, half_pairs):
    """The settling block in its box and a sphere thrown across it (200 + 1 spheres, skin 0.4
    R_min), 1500 steps. CPU: state, contact rows and ledger equal every 100 steps. CUDA: every
    500 steps the plain run's state goes to the other by checkpoint, and one step of each then
    gives the same contact partners, and forces, springs and positions equal within float32
    rounding (1e-5 of their largest magnitude)."""
    if device != "cpu" and not half_pairs:
        pytest.skip("CUDA always holds full rows")
    plain, marked = (build(monkeypatch, flag, rolling_friction=rolling_friction, track_energy=track_energy,
                           half_pairs=half_pairs, device=device) for flag in (False, True))
    assert not plain.solver.touching_first and marked.solver.touching_first
    contacts = 0
    for chunk in range(15):
        plain.step(100)
        if device == "cpu":
            marked.step(100)
            for name in STATE:
                np.testing.assert_array_equal(getattr(plain.state, name).numpy(), getattr(marked.state, name).numpy(),
                                              err_msg=name)
            for name in HISTORY:
                np.testing.assert_array_equal(getattr(plain.contacts_history, name).numpy(),
                                              getattr(marked.contacts_history, name).numpy(), err_msg=name)
        elif chunk % 5 == 4:
            load_checkpoint(marked, save_checkpoint(plain, tmp_path / f"plain_{chunk}.h5"))
            plain.step(1)
            marked.step(1)
            a, b = rows_of(plain), rows_of(marked)
            np.testing.assert_array_equal(a[0], b[0], err_msg="contact counts")
            np.testing.assert_array_equal(a[1], b[1], err_msg="contact partners")
            for got, want, name in ((b[2], a[2], "springs"), (b[3], a[3], "rolling springs")):
                np.testing.assert_allclose(got, want, rtol=0.0, atol=1e-5 * max(np.abs(want).max(initial=0.0), 1e-30),
                                           err_msg=name)
            for name in ("forces", "torques", "positions", "velocities"):
                want = getattr(plain.state, name).numpy()
                np.testing.assert_allclose(getattr(marked.state, name).numpy(), want, rtol=0.0,
                                           atol=1e-5 * np.abs(want).max(), err_msg=name)
        contacts = max(contacts, int(plain.contacts_history.count.numpy().sum()))
    assert contacts > 300, "the block touches (about 3 contacts a sphere)"
    if device == "cpu" and track_energy:
        assert plain.energy().dissipated == marked.energy().dissipated


def test_rows_wider_than_the_marks_walk_every_column(monkeypatch):
    """Neighbour rows wider than ``TOUCH_COLUMNS`` (one bit a column) build the kernel that walks
    every column, and rows resized to fit build the marking one again."""
    sim = build(monkeypatch, True, rolling_friction=0.0, track_energy=False, half_pairs=True, device="cpu",
                max_neighbors_per_particle=TOUCH_COLUMNS + 1)
    assert sim.solver.search.neighbors.shape[1] > TOUCH_COLUMNS
    assert not sim.solver.touching_first
    sim.solver.resize_rows(capacity=sim.solver.capacity, neighbor_capacity=TOUCH_COLUMNS)
    assert sim.solver.touching_first
    sim.step(50)
    assert sim.contacts_history.count.numpy().sum() > 100
