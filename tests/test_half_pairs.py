"""Half pairs on the CPU (each particle pair evaluated once, the reaction added by the same thread)
against the full rows of CUDA, run on the CPU too (``warpdem.solver.HALF_PAIRS_ON_CPU = False``).

The two paths sum a particle's contact forces in different orders, so they agree to float32
round-off, which a dense packing amplifies step by step. Measured (216-sphere block, 6 planes,
EPSD rolling): velocities differ by 8e-8 of the largest speed after one step and 1.2e-4 after 200
steps; nudging the full path's positions by one float32 ulp instead gives 1.5e-4 and 2.4e-4. The
tolerances below are those measurements with a margin of about 10.
"""

import warnings

import numpy as np
import pytest
import warp as wp

import warpdem as wd
from blocks import compressed_block
import warpdem.solver as solver_module
from warpdem.checkpoint import convert_contact_rows, load_checkpoint, save_checkpoint
from warpdem.clumps import ClumpTemplate

R = 0.005  # [m]
ONE_STEP_VELOCITY = 1e-6
"""Largest velocity difference after one step, relative to the largest speed."""
LATER_VELOCITY = 2e-3
"""The same after a few hundred steps."""
LATER_POSITION = 1e-4
"""Largest position difference after a few hundred steps, relative to R."""
ENERGY = 1e-5
"""Each energy channel's difference relative to kinetic + elastic + dissipated."""
CONTACT_FORCE = 2e-2
"""Largest difference of a reported normal force after a few hundred steps, relative to the
largest one (measured 3e-3 on the slope: stiff contacts turn the position round-off into force)."""
HAIR = 1e-5
"""Overlap [R] below which a contact is round-off, in one path and not in the other (measured: one
of 90 contacts of the dense block after 200 steps, at 1.9e-7 R)."""


def dense_block(side=6, layers=6, skin=0.4, device="cpu"):
    """Spheres of a slightly compressed, jittered simple-cubic block in a box, EPSD rolling, skin."""
    rock = wd.Material(density=2500.0, shear_modulus=1.0e8, poisson_ratio=0.25, restitution=0.5,
                       static_friction=0.5, rolling_friction=0.05)
    centers, low, high = compressed_block(side, layers, R, 3, height=layers * 6 * R)
    scene = wd.Scene()
    scene.add_box(low, high, rock)
    scene.add_spheres(centers, R, rock)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return wd.Simulation(scene, contact_model=wd.HertzMindlin(rolling_model="epsd"), rayleigh_fraction=0.2,
                             device=device, neighbor_skin=skin, max_contacts_per_particle=8)


def slope(clumps=False):
    """Three layers of spheres resting on an inclined plane against a wall at its foot, constant
    rolling law, no skin; ``clumps``: two-sphere clumps dropped onto them (same-body pairs excluded,
    losses booked after the clump kick)."""
    rock = wd.Material(density=2500.0, shear_modulus=1.0e8, poisson_ratio=0.25, restitution=0.3,
                       static_friction=0.4, rolling_friction=0.1)
    angle = 0.3  # [rad]
    normal = np.array([np.sin(angle), 0.0, np.cos(angle)])
    uphill = np.array([-np.cos(angle), 0.0, np.sin(angle)])
    scene = wd.Scene()
    scene.add_plane((0, 0, 0), normal, rock)
    scene.add_plane(-0.999 * R * uphill, uphill, rock)  # the wall at the foot
    rng = np.random.default_rng(5)
    grid = np.stack(np.meshgrid(np.arange(6), np.arange(4), np.arange(3), indexing="ij"), -1).reshape(-1, 3)
    spacing = 1.996 * R
    centers = (grid[:, :1] * spacing * uphill + grid[:, 1:2] * spacing * np.array([0.0, 1.0, 0.0])
               + (0.999 * R + grid[:, 2:] * spacing) * normal)
    centers = centers + rng.uniform(-5e-4, 5e-4, centers.shape) * R
    scene.add_spheres(centers, R, rock, velocities=rng.normal(0.0, 0.005, centers.shape))
    if clumps:
        top = centers[(grid[:, 2] == 2) & (grid[:, 0] % 2 == 1) & (grid[:, 1] % 2 == 0)] + 2.02 * R * normal
        scene.add_clumps(ClumpTemplate([((0, 0, 0), R), ((1.2 * R, 0, 0), 0.8 * R)]), top, rock,
                         velocities=np.tile(-0.1 * normal, (len(top), 1)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return wd.Simulation(scene, contact_model=wd.HertzMindlin(rolling_model="constant"), rayleigh_fraction=0.2,
                             device="cpu")


def build(monkeypatch, make, half):
    monkeypatch.setattr(solver_module, "HALF_PAIRS_ON_CPU", half)
    sim = make()
    assert sim.solver.half_pairs == half
    return sim


def velocity_difference(a, b):
    va, vb = a.state.velocities.numpy(), b.state.velocities.numpy()
    return np.abs(va - vb).max() / np.abs(va).max()


ENERGY_CHANNELS = ("kinetic_translational", "kinetic_rotational", "elastic", "dissipated_normal",
                   "dissipated_sliding", "dissipated_rolling")


def assert_paths_agree(full, half, steps):
    full.step(1)
    half.step(1)
    assert velocity_difference(full, half) < ONE_STEP_VELOCITY
    full.step(steps - 1)
    half.step(steps - 1)
    assert velocity_difference(full, half) < LATER_VELOCITY
    assert np.abs(full.positions() - half.positions()).max() < LATER_POSITION * R
    wa, wb = full.state.angular_velocities.numpy(), half.state.angular_velocities.numpy()
    assert np.abs(wa - wb).max() < LATER_VELOCITY * np.abs(wa).max()
    ea, eb = full.energy(), half.energy()
    scale = sum(abs(getattr(ea, name)) for name in ENERGY_CHANNELS)
    for name in ENERGY_CHANNELS:
        assert abs(getattr(ea, name) - getattr(eb, name)) < ENERGY * scale, name
    assert ea.dissipated_rolling > 0.0 and ea.dissipated_sliding > 0.0  # the books have something to compare
    # the same contacts, each listed once, with the same forces; a contact touching by a hair
    # (HAIR of R: a float32 spacing of the positions) may be in one path and not the other
    ca, cb = full.contacts(), half.contacts()
    assert len(ca) > 0
    keep_a, keep_b = ca.overlap > HAIR * R, cb.overlap > HAIR * R
    key_a = list(zip(ca.kind[keep_a], ca.first[keep_a], ca.second[keep_a]))
    key_b = list(zip(cb.kind[keep_b], cb.first[keep_b], cb.second[keep_b]))
    assert sorted(key_a) == sorted(key_b)
    order_a, order_b = np.argsort([str(k) for k in key_a]), np.argsort([str(k) for k in key_b])
    fa, fb = ca.normal_force[keep_a][order_a], cb.normal_force[keep_b][order_b]
    assert np.abs(fa - fb).max() < CONTACT_FORCE * np.abs(fa).max()


def test_cpu_launch_runs_threads_in_ascending_order():
    """What half pairs rely on: a CPU launch runs thread i before thread i + 1 on one host thread
    (Warp's cpu_forward_tasks loop). A non-atomic counter records the order."""

    @wp.kernel(enable_backward=False)
    def record_order(counter: wp.array(dtype=wp.int32), order: wp.array(dtype=wp.int32)):
        i = wp.tid()
        order[i] = counter[0]
        counter[0] = counter[0] + 1

    n = 20000
    counter = wp.zeros(1, dtype=wp.int32, device="cpu")
    order = wp.full(n, -1, dtype=wp.int32, device="cpu")
    wp.launch(record_order, dim=n, inputs=[counter, order], device="cpu")
    assert np.array_equal(order.numpy(), np.arange(n))


def test_half_pairs_match_full_rows_on_a_dense_block(monkeypatch):
    def make():  # a skin thin enough that the rows are rebuilt on the way
        return dense_block(skin=0.01)

    full = build(monkeypatch, make, False)
    half = build(monkeypatch, make, True)
    assert_paths_agree(full, half, 200)
    assert half.solver.search.rebuild_count > 3


@pytest.mark.parametrize("clumps", [False, True])
def test_half_pairs_match_full_rows_with_planes_and_rolling(monkeypatch, clumps):
    full = build(monkeypatch, lambda: slope(clumps), False)
    half = build(monkeypatch, lambda: slope(clumps), True)
    if clumps:
        body = half.model.bodies.sphere_body.numpy()
        report = half.contacts()
        pairs = report.kind == "particle"
        first, second = report.first[pairs], report.second[pairs]
        assert np.any((body[first] >= 0) != (body[second] >= 0))  # clumps touch free spheres
        assert not np.any((body[first] >= 0) & (body[first] == body[second]))  # never their own spheres
    assert_paths_agree(full, half, 300)


def history(sim):
    h = sim.contacts_history
    return {name: getattr(h, name).numpy() for name in ("other", "spring", "rolling", "count")}


def filled(rows):
    """{(row, partner): (spring, rolling)} of the filled entries."""
    out = {}
    for i, c in enumerate(rows["count"]):
        for k in range(c):
            rolling = rows["rolling"][i, k] if rows["rolling"].shape[1] else np.zeros(3)
            out[(i, int(rows["other"][i, k]))] = (rows["spring"][i, k], rolling)
    return out


def test_row_layouts_convert_both_ways(monkeypatch):
    full = build(monkeypatch, dense_block, False)
    half = build(monkeypatch, dense_block, True)
    full.step(30)
    half.step(30)
    n = full.model.particle_count
    rows_full, rows_half = history(full), history(half)
    assert rows_half["count"].sum() < rows_full["count"].sum()  # a pair is held once
    # half -> full: the entries of the full run (both sides), springs equal to round-off
    converted = filled(convert_contact_rows(rows_half, n, "half", "full", "test"))
    reference = filled(rows_full)
    assert sorted(converted) == sorted(reference)
    scale = max(np.abs(s).max() for s, _ in reference.values())
    rolling_scale = max(np.abs(r).max() for _, r in reference.values())
    for key, (spring, rolling) in reference.items():
        assert np.abs(converted[key][0] - spring).max() < 1e-3 * scale
        assert np.abs(converted[key][1] - rolling).max() < 1e-2 * rolling_scale
    # full -> half -> full -> half: the half rows come back bit for bit
    back = convert_contact_rows(convert_contact_rows(rows_half, n, "half", "full", "test"), n, "full", "half", "test")
    assert filled(back).keys() == filled(rows_half).keys()
    for key, (spring, rolling) in filled(rows_half).items():
        assert np.array_equal(filled(back)[key][0], spring) and np.array_equal(filled(back)[key][1], rolling)
    # half rows whose full layout does not fit the columns are refused
    narrow = {name: (v[:, :4] if v.ndim > 1 and v.shape[1] else v) for name, v in rows_half.items()}
    narrow["count"] = np.minimum(rows_half["count"], 4)
    with pytest.raises(ValueError, match="columns"):
        convert_contact_rows(narrow, n, "half", "full", "test")


@pytest.mark.parametrize("writer_half", [True, False])
def test_checkpoint_restarts_on_the_other_layout(monkeypatch, tmp_path, writer_half):
    """A checkpoint of half rows (the CPU) restarts on full rows (CUDA's layout) and vice versa,
    and continues as the writer does (to round-off: the sums run in another order)."""
    writer = build(monkeypatch, dense_block, writer_half)
    writer.step(60)
    path = save_checkpoint(writer, tmp_path / "run.ckpt.h5")
    reader = build(monkeypatch, dense_block, not writer_half)
    load_checkpoint(reader, path)
    assert np.array_equal(reader.positions(), writer.positions())
    writer.step(1)
    reader.step(1)
    assert velocity_difference(writer, reader) < ONE_STEP_VELOCITY
    writer.step(99)
    reader.step(99)
    assert velocity_difference(writer, reader) < LATER_VELOCITY
    assert np.abs(writer.positions() - reader.positions()).max() < LATER_POSITION * R


@pytest.mark.parametrize("skin", [0.4, 0.0], ids=["skin", "no skin"])
def test_shares_copied_by_the_drift_equal_their_own_launch(monkeypatch, skin, device):
    """On full rows, the kick-drift's copy of the contact counts into the rolling caps' shares
    (``DRIFT_COUNTS_SHARES``, one launch fewer a step) against ``count_row_contacts`` before the
    contact kernel: state bit-identical after 300 steps of a dense block with EPSD rolling, with
    a neighbour skin (the kicks fused into the next drift) and without (the drift fills the cell
    list, a kick of its own each step), on the CPU and, where present, on CUDA."""
    monkeypatch.setattr(solver_module, "HALF_PAIRS_ON_CPU", False)
    runs = []
    for copied in (False, True):
        monkeypatch.setattr(solver_module, "DRIFT_COUNTS_SHARES", copied)
        runs.append(dense_block(skin=skin, device=device))
        assert runs[-1].solver.drift_counts_shares == copied
    for sim in runs:
        sim.step(300)
    for name in ("positions", "velocities", "angular_velocities", "orientations"):
        np.testing.assert_array_equal(getattr(runs[0].state, name).numpy(), getattr(runs[1].state, name).numpy(),
                                      err_msg=name)
    assert runs[0].solver.shares_in_records and runs[1].solver.share_count.shape == (0,)
    shares = [sim.solver.share_counts() for sim in runs]  # the angular estimate records' fourth component
    np.testing.assert_array_equal(shares[0], shares[1])
    assert shares[1].max() >= 2, "no particle with several contacts to share a cap"
