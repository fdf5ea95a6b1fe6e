"""The contact kernel's lazy history changes no result: reading a contact's old springs from the
contact row itself (until the new row, written in place, takes their column) and copying an old
entry only where a contact formed before it gives the same state, ledger and rows, bit for bit, as
copying the whole old row first (``warpdem.solver.LAZY_HISTORY``)."""

import numpy as np
import pytest

import warpdem.solver as solver_module

import test_plane_masks
from test_plane_masks import STATE


def build(monkeypatch, lazy, *, device, **options):
    """test_plane_masks' box (plane masks as by default), the lazy history on or off."""
    monkeypatch.setitem(solver_module.LAZY_HISTORY, "cuda" if device != "cpu" else "cpu", lazy)
    return test_plane_masks.build(monkeypatch, solver_module.PLANE_MASKS, device=device, **options)


@pytest.mark.parametrize("rolling_friction, track_energy, half_pairs", [
    (0.05, True, True), (0.0, False, True), (0.05, True, False)])
def test_lazy_history_equals_the_copy_of_the_whole_row(monkeypatch, device, rolling_friction, track_energy,
                                                       half_pairs):
    """1500 steps of a settling block in a box and a sphere thrown across it: contacts form,
    continue and end (with particles and walls) every 100 steps, and the state, the books and the
    contact rows agree to the bit. (CUDA holds full rows only.)"""
    if device != "cpu" and not half_pairs:
        pytest.skip("CUDA always holds full rows")
    runs = [build(monkeypatch, lazy, rolling_friction=rolling_friction, track_energy=track_energy,
                  half_pairs=half_pairs, device=device) for lazy in (False, True)]
    copied, lazy = runs
    formed = ended = 0
    before = None
    for _ in range(15):
        for sim in runs:
            sim.step(100)
        for name in STATE:
            np.testing.assert_array_equal(getattr(copied.state, name).numpy(), getattr(lazy.state, name).numpy(),
                                          err_msg=name)
        for name in ("count", "other", "spring", "rolling"):
            a, b = getattr(copied.contacts_history, name).numpy(), getattr(lazy.contacts_history, name).numpy()
            np.testing.assert_array_equal(a, b, err_msg=name)
        count = lazy.contacts_history.count.numpy()
        other = lazy.contacts_history.other.numpy()
        now = {(i, int(j)) for i in range(count.shape[0]) for j in other[i, :count[i]]}
        if before is not None:
            formed += len(now - before)
            ended += len(before - now)
        before = now
    assert formed > 50 and ended > 50, f"too few contacts formed ({formed}) or ended ({ended}) to compare"
    if track_energy:
        assert copied.energy().dissipated == lazy.energy().dissipated
