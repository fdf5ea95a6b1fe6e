"""The contact kernel's partner screen (``screen_partners``: a neighbour certainly apart by its
float32 centre is skipped before its position residual is loaded) and its neighbour rows read four
entries at a time (``quad_rows``) change how the partners are read, never what is found: each steps
as the plain loop does, to the bit on the CPU in both row layouts (to float32 rounding on CUDA,
whose FMA contractions follow the code's shape).

The hard case for the screen is a scene far from the origin, where float32 centres are 61 µm
apart and only the position residuals decide whether a pair touches by a few µm."""

import warnings

import numpy as np
import pytest

import warpdem as wd
from blocks import compressed_block
import warpdem.solver as solver_module

R = 0.01  # [m]
ORIGIN = np.array([1000.0, -750.0, 20.0])  # [m]: float32 spacing 61 µm in x
GAPS = np.linspace(-6.0e-5, 6.0e-5, 96)  # [m] surface gaps of the pairs (negative: overlap), 1.3 µm apart


def rock():
    return wd.Material(density=2500.0, shear_modulus=1.0e8, poisson_ratio=0.25, restitution=0.5,
                       static_friction=0.5, rolling_friction=0.05)


def pair_centres():
    """(first, second) centres [m], float64: the first spheres' x a fraction of a millimetre apart, so
    that each pair's float32 centres round differently."""
    k = np.arange(len(GAPS))
    first = ORIGIN + np.stack([np.random.default_rng(3).uniform(0.0, 1.0e-3, len(GAPS)), k * 3.0 * R, 0.0 * k], axis=1)
    second = first + np.stack([2.0 * R + GAPS, 0.0 * k, 0.0 * k], axis=1)
    return first, second


def far_pairs(device, rolling_model="constant"):
    """96 pairs of spheres at rest 1 km from the origin, in a row 3 R apart, each pair's gap one of
    ``GAPS`` (float64 centres, split by the scene into float32 and residual), no gravity."""
    first, second = pair_centres()
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    scene.add_spheres(np.concatenate([first, second]), R, rock())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return wd.Simulation(scene, contact_model=wd.HertzMindlin(rolling_model=rolling_model),
                             rayleigh_fraction=0.2, device=device, neighbor_skin=0.4, max_contacts_per_particle=8)


LOOPS = {"plain": (False, False), "screen": (True, False), "quad rows": (False, True)}
"""Pair loops: (partner screen, the neighbour rows read four entries at a time)."""


def with_loop(monkeypatch, device, loop):
    screen, quad = LOOPS[loop]
    kind = "cpu" if device == "cpu" else "cuda"
    monkeypatch.setitem(solver_module.SCREEN_PARTNERS, kind, "always" if screen else "never")
    monkeypatch.setattr(solver_module, "QUAD_ROWS", quad)
    return dict(screen_partners=screen, quad_rows=quad)


@pytest.mark.parametrize("half_pairs", [True, False], ids=["half rows", "full rows"])
def test_the_screen_keeps_the_pairs_that_only_the_residuals_make_touch(device, monkeypatch, half_pairs):
    """The contacts found are the float64 truth's (gaps below zero touch), screened or not."""
    if device != "cpu" and half_pairs:
        pytest.skip("half rows are the CPU's")
    monkeypatch.setattr(solver_module, "HALF_PAIRS_ON_CPU", half_pairs)
    first, second = pair_centres()
    apart32 = second[:, 0].astype(np.float32).astype(np.float64) - first[:, 0].astype(np.float32)
    assert np.count_nonzero((apart32 < 2.0 * R) != (GAPS < 0.0)) >= 10, "the case must need the residuals"
    n = len(GAPS)
    for loop in ("plain", "screen"):
        options = with_loop(monkeypatch, device, loop)
        sim = far_pairs(device)
        assert sim.solver.pair_loop == options
        sim.step(1)
        counts = sim.contacts_history.count.numpy()
        touching = counts[:n] + (0 if half_pairs else counts[n:])  # half rows: held by the lower index only
        expected = (GAPS < 0.0).astype(int) * (1 if half_pairs else 2)
        np.testing.assert_array_equal(touching, expected, err_msg=loop)
        pushed = sim.state.forces.numpy()[:n, 0]
        assert np.all(pushed[GAPS < 0.0] < 0.0) and np.all(pushed[GAPS >= 0.0] == 0.0)


def dense_block(device, rolling_model):
    """125 jittered spheres in a compressed block on a floor 1 km from the origin, gravity on."""
    centers, low, high = compressed_block(5, 5, R, 7, height=5 * 4 * R, origin=ORIGIN)
    scene = wd.Scene()
    scene.add_box(low, high, rock())
    scene.add_spheres(centers, R, rock())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return wd.Simulation(scene, contact_model=wd.HertzMindlin(rolling_model=rolling_model), rayleigh_fraction=0.2,
                             device=device, neighbor_skin=0.4, max_contacts_per_particle=8)


@pytest.mark.parametrize("half_pairs", [True, False], ids=["half rows", "full rows"])
@pytest.mark.parametrize("rolling_model", ["constant", "epsd"])
@pytest.mark.parametrize("loop", ["screen", "quad rows"])
def test_each_loop_steps_as_the_plain_loop(device, monkeypatch, half_pairs, rolling_model, loop):
    """To the bit on the CPU. CUDA contracts multiplies and adds into FMAs by the code's shape, so
    there the two agree to float32 rounding: positions within 1e-6 R, forces within 2e-3 of the
    largest (an H100 gave 4.7e-4), the same contacts."""
    if device != "cpu" and half_pairs:
        pytest.skip("half rows are the CPU's")
    monkeypatch.setattr(solver_module, "HALF_PAIRS_ON_CPU", half_pairs)
    runs = []
    for variant in ("plain", loop):
        options = with_loop(monkeypatch, device, variant)
        sim = dense_block(device, rolling_model)
        assert sim.solver.pair_loop == options, "the loop must be compiled in (quad rows: columns a multiple of 4)"
        sim.step(120)
        runs.append(sim)
    plain, other = runs
    assert plain.contacts_history.count.numpy().sum() > 150, "too few contacts to compare"
    if device == "cpu":
        for name in ("positions", "velocities", "angular_velocities", "forces", "torques"):
            np.testing.assert_array_equal(getattr(other.state, name).numpy(), getattr(plain.state, name).numpy(),
                                          err_msg=name)
        np.testing.assert_array_equal(other.contacts_history.spring.numpy(), plain.contacts_history.spring.numpy())
    else:
        np.testing.assert_array_equal(other.contacts_history.count.numpy(), plain.contacts_history.count.numpy())
        np.testing.assert_allclose(other.state.positions.numpy(), plain.state.positions.numpy(), rtol=0,
                                   atol=1e-6 * R)
        forces = plain.state.forces.numpy()
        np.testing.assert_allclose(other.state.forces.numpy(), forces, rtol=0, atol=2e-3 * np.abs(forces).max())


def test_rows_of_other_widths_read_one_entry_at_a_time_and_step_alike():
    """Neighbour rows of 4k columns are read four entries a load, others one at a time; the rows'
    width flipping between the two rebuilds the kernels. Not full, rows of 16, 18 and 20 columns
    hold the same neighbours: the runs agree to the bit (CPU, both kernels the same code otherwise)."""
    runs = []
    for columns in (16, 18, 20):
        sim = dense_block("cpu", "constant")
        if columns != 16:
            sim.solver.resize_rows(capacity=sim.contacts_history.capacity, neighbor_capacity=columns)
        assert sim.solver.search.neighbors.shape[1] == columns
        assert sim.solver.pair_loop["quad_rows"] == (columns % 4 == 0)
        assert (sim.solver.search.neighbor_quads is None) == (columns % 4 != 0)
        sim.step(60)
        assert sim.solver.search.row_counts().max() < 16, "rows must not be full"
        runs.append(sim)
    for other in runs[1:]:
        for name in ("positions", "velocities", "angular_velocities", "forces", "torques"):
            np.testing.assert_array_equal(getattr(other.state, name).numpy(), getattr(runs[0].state, name).numpy(),
                                          err_msg=name)
