"""The per-particle launches cover only the slots that have held a particle (``NeighborSearch.span``,
``warpdem.solver.LAUNCH_SPAN``): a factory run with slots sized for far more particles than it ever
holds gives the same state, contacts and books, bit for bit, as launches over every slot."""

import warnings

import numpy as np
import pytest

import warpdem as wd
import warpdem.solver as solver_module

STATE = ("positions", "velocities", "angular_velocities", "forces", "torques", "dissipated")


def feed_onto_a_floor(device, skin, clumps=False):
    """600 spheres/s (1,000 slots) or 300 3-sphere rocks/s (330 clumps) dropped onto a floor for
    0.4 s; a sink at one end of the floor removes what lands there (its slots are reused), the rest
    piles up and touches."""
    mat = wd.Material(density=2500.0, shear_modulus=1.0e6, poisson_ratio=0.25, restitution=0.5,
                      static_friction=0.5, rolling_friction=0.05)
    scene = wd.Scene()
    scene.add_plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), mat)
    region = wd.Region.box((-0.1, -0.05, 0.05), (0.1, 0.05, 0.12))
    if clumps:
        scene.add_factory(region, mat, wd.Uniform(0.008, 0.012), template=wd.shapes.rock3(0.01),
                          particles_per_second=300.0, stop=0.4, capacity=330, seed=3)
    else:
        scene.add_factory(region, mat, wd.Uniform(0.006, 0.01), particles_per_second=600.0, stop=0.4,
                          capacity=1000, seed=3)
    scene.add_sink((0.06, -1.0, -1.0), (1.0, 1.0, 0.03), name="end")
    scene.set_domain((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return wd.Simulation(scene, device=device, neighbor_skin=skin, expected_impact_speed=2.0)


@pytest.mark.parametrize("skin, clumps, kick_empties_cells", [
    (0.0, False, False), (0.0, False, True), (0.4, False, False), (0.4, True, False)])
def test_launches_over_the_used_slots_equal_launches_over_all(device, skin, clumps, kick_empties_cells, monkeypatch):
    """Also where the kick empties the cell list that the drift filled (skin 0; CUDA's choice,
    run on the CPU too): its threads share out the buckets, and over a span there are fewer of
    them than slots (on CUDA, buckets left full broke the next step's lists: neighbour overflow)."""
    if device != "cpu" and not kick_empties_cells and skin == 0.0:
        pytest.skip("CUDA empties the cells in the kick: the case with kick_empties_cells")
    monkeypatch.setitem(solver_module.KICK_EMPTIES_CELLS, "cpu", kick_empties_cells)
    runs = {}
    for spans in (False, True):
        monkeypatch.setattr(solver_module, "LAUNCH_SPAN", spans)
        runs[spans] = feed_onto_a_floor(device, skin, clumps)
    full, spanned = runs[False], runs[True]
    n = spanned.model.particle_count
    assert full.solver.search.span == n and spanned.solver.search.span == 64  # no particle yet
    spans = set()
    for _ in range(6):
        for sim in (full, spanned):
            sim.run(0.1)
        spans.add(spanned.solver.search.span)
        for name in STATE:
            np.testing.assert_array_equal(getattr(full.state, name).numpy(), getattr(spanned.state, name).numpy(),
                                          err_msg=name)
        for name in ("count", "other", "spring", "rolling"):
            np.testing.assert_array_equal(getattr(full.contacts_history, name).numpy(),
                                          getattr(spanned.contacts_history, name).numpy(), err_msg=name)
    assert full.removed() == spanned.removed() and spanned.removed()["end"][0] > 0, "the sink took some"
    assert full.energy().dissipated == spanned.energy().dissipated > 0.0
    assert np.all(spanned.contacts_history.count.numpy() >= 0)
    active = np.nonzero(spanned.active())[0]
    assert len(spans) >= 2, "the span grew with the feed"
    assert active.max() < spanned.solver.search.span < n, "the span covers the particles, not every slot"


def test_a_restored_checkpoint_widens_the_span(tmp_path):
    """A fresh simulation covers only the scene's own slots; loading a checkpoint of a run whose
    factory filled more widens the span to them, and the runs go on alike."""
    from warpdem.checkpoint import load_checkpoint, save_checkpoint

    sim = feed_onto_a_floor("cpu", 0.4)
    sim.run(0.3)
    path = save_checkpoint(sim, tmp_path / "feed.h5")
    fresh = feed_onto_a_floor("cpu", 0.4)
    assert fresh.solver.search.span == 64
    load_checkpoint(fresh, path)
    assert np.nonzero(fresh.active())[0].max() < fresh.solver.search.span == sim.solver.search.span > 64
    for s in (sim, fresh):
        s.run(0.1)
    np.testing.assert_array_equal(sim.state.positions.numpy(), fresh.state.positions.numpy())
