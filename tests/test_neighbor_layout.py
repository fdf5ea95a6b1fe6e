"""Neighbour rows stored column by column (``warpdem.solver.NEIGHBOR_ROWS_BY_COLUMN``, CUDA's
layout) hold the same rows as rows stored particle by particle (the CPU's), and the runs agree to
the bit: the kernels index the rows through one pair of functions (``make_row_access``), and
every other instruction is the same."""

import os
import warnings

import numpy as np
import pytest

import warpdem as wd
import warpdem.solver as solver_module
from warpdem.cli import load_scene

from test_plane_masks import STATE, box_scene

HERE = os.path.dirname(os.path.abspath(__file__))


def build(monkeypatch, device, by_column, scene_name):
    monkeypatch.setitem(solver_module.NEIGHBOR_ROWS_BY_COLUMN, "cpu" if device == "cpu" else "cuda", by_column)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if scene_name == "box":
            return wd.Simulation(box_scene(0.05), device=device, neighbor_skin=0.4, track_energy=True)
        if scene_name == "box, no skin":
            return wd.Simulation(box_scene(0.0), device=device, track_energy=False)
        trial = load_scene(os.path.join(HERE, "..", "scenes", "trial_transfer.py"))
        return trial.build(device=device, feed_rate=400.0, feed_start=0.0, duration_hint=0.3, shape="rock3",
                           neighbor_skin=0.4)


def filled_rows(search):
    rows, count = search.rows(), search.neighbor_count.numpy()
    return np.where(np.arange(rows.shape[1])[None, :] < count[:, None], rows, -1)


@pytest.mark.parametrize("scene_name", ["box", "box, no skin", "trial, rocks"])
def test_rows_by_column_equal_rows_by_particle(monkeypatch, device, scene_name):
    """The settling box with a skin (EPSD rolling, the ledger: share counts from the rows) and
    without one (rows rebuilt every step), and the trial transfer's rocks (clump spheres, a
    factory, mesh walls): state, contact rows and neighbour rows equal every 300 steps (1000 in the
    trial)."""
    if scene_name == "trial, rocks" and device != "cpu":
        pytest.skip("the CUDA trial runs take the other tests' time; the box covers CUDA's kernels")
    runs = [build(monkeypatch, device, flag, scene_name) for flag in (False, True)]
    plain, by_column = runs
    assert not plain.solver.search.by_column and by_column.solver.search.by_column
    assert by_column.solver.search.neighbors.shape == (by_column.solver.search.capacity, by_column.model.particle_count)
    neighbours = 0
    chunk = 1000 if scene_name.startswith("trial") else 300
    for _ in range(5):
        for sim in runs:
            sim.step(chunk)
        for name in STATE:
            np.testing.assert_array_equal(getattr(plain.state, name).numpy(), getattr(by_column.state, name).numpy(),
                                          err_msg=name)
        for name in ("count", "other", "spring", "rolling"):
            np.testing.assert_array_equal(getattr(plain.contacts_history, name).numpy(),
                                          getattr(by_column.contacts_history, name).numpy(), err_msg=name)
        rows = filled_rows(plain.solver.search)
        np.testing.assert_array_equal(rows, filled_rows(by_column.solver.search))
        neighbours = max(neighbours, int((rows >= 0).sum()))
    assert neighbours > (20 if scene_name.startswith("trial") else 200), "the rows hold neighbours"
