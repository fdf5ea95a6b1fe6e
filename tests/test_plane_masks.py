"""Plane masks kept with the neighbour skin change no result: the contact kernel tests only the
planes a sphere was near at the last rebuild, and runs with the masks equal runs that test every
plane every step, bit for bit (``warpdem.solver.PLANE_MASKS``). Both runs launch the same kernel
(an empty mask array tests every plane), so the comparison holds on CUDA too, where two kernels
compiled with and without the mask test disagreed (likely FMA contraction by the code's shape)."""

import warnings

import numpy as np
import pytest

import warpdem as wd
import warpdem.solver as solver_module

STATE = ("positions", "position_residuals", "velocities", "angular_velocities", "orientations", "forces",
         "torques", "dissipated")


def rock(rolling_friction=0.05):
    return wd.Material(density=2500.0, shear_modulus=1.0e8, poisson_ratio=0.25, restitution=0.5,
                       static_friction=0.5, rolling_friction=rolling_friction)


def box_scene(rolling_friction):
    """A 5 x 5 x 8 jittered lattice settling in a box, and one sphere thrown at 3 m/s across the
    box above it (it leaves the walls' reach, rebounds off a side wall and comes back)."""
    mat = rock(rolling_friction)
    r = 0.005
    rng = np.random.default_rng(3)
    idx = np.arange(200)
    centers = np.stack([idx % 5, (idx // 5) % 5, idx // 25], axis=1) * (2.0 * r) + r
    centers = centers + rng.uniform(-2e-4, 2e-4, centers.shape)
    scene = wd.Scene()
    scene.add_box((0.0, 0.0, 0.0), (0.05 + 1e-4, 0.05 + 1e-4, 0.3), mat)
    scene.add_spheres(centers, r, mat)
    scene.add_sphere((0.025, 0.025, 0.2), r, mat, velocity=(3.0, 1.0, 0.0))
    return scene


def build(monkeypatch, masks, *, rolling_friction, track_energy, half_pairs=True, device="cpu"):
    monkeypatch.setattr(solver_module, "PLANE_MASKS", masks)
    monkeypatch.setattr(solver_module, "HALF_PAIRS_ON_CPU", half_pairs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return wd.Simulation(box_scene(rolling_friction), device=device, neighbor_skin=0.4, track_energy=track_energy)


@pytest.mark.parametrize("rolling_friction, track_energy, half_pairs", [
    (0.05, True, True), (0.0, False, True), (0.05, True, False)])
def test_a_box_with_plane_masks_equals_the_test_of_every_plane(monkeypatch, device, rolling_friction, track_energy,
                                                               half_pairs):
    """1500 steps of the settling block and the thrown sphere: state, energy ledger and contact
    rows with the masks equal those without, every 100 steps; the masks were in use (the
    interior spheres' are empty) and the thrown sphere met a side wall and left its reach. (CUDA
    has full rows only: its runs of the CPU's half-pair switch are the same run.)"""
    if device != "cpu" and not half_pairs:
        pytest.skip("CUDA always holds full rows")
    runs = [build(monkeypatch, masks, rolling_friction=rolling_friction, track_energy=track_energy,
                  half_pairs=half_pairs, device=device) for masks in (False, True)]
    plain, masked = runs
    assert plain.solver.search.plane_mask.shape == (0,)
    assert masked.solver.search.plane_mask.shape == (masked.model.particle_count,)
    thrown = masked.model.particle_count - 1
    thrown_masks = []
    for _ in range(15):
        for sim in runs:
            sim.step(100)
        for name in STATE:
            np.testing.assert_array_equal(getattr(plain.state, name).numpy(), getattr(masked.state, name).numpy(),
                                          err_msg=name)
        for name in ("count", "other", "spring", "rolling"):
            a, b = getattr(plain.contacts_history, name).numpy(), getattr(masked.contacts_history, name).numpy()
            np.testing.assert_array_equal(a, b, err_msg=name)
        mask = masked.solver.search.plane_mask.numpy()
        thrown_masks.append(int(mask[thrown]))
    assert (mask == 0).sum() >= 20, "interior spheres test no plane"
    assert 0 in thrown_masks and any(m != 0 for m in thrown_masks), "the thrown sphere left the walls' reach and met one"
    assert plain.velocities()[thrown, 0] < 0.0, "the thrown sphere rebounded off the far wall"
    assert masked.solver.search.rebuild_count > 1
    if track_energy:
        assert plain.energy().dissipated == masked.energy().dissipated


def test_plane_masks_need_a_skin_and_few_planes(monkeypatch):
    """No skin (rows rebuilt every step) or more than 32 planes: every plane is tested."""
    monkeypatch.setattr(solver_module, "PLANE_MASKS", True)
    mat = rock()
    scene = box_scene(0.05)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert wd.Simulation(scene, device="cpu", neighbor_skin=0.0).solver.search.plane_mask.shape == (0,)
        many = wd.Scene()
        for k in range(33):
            angle = 2.0 * np.pi * k / 33
            many.add_plane((0.1 * np.cos(angle), 0.1 * np.sin(angle), 0.0), (-np.cos(angle), -np.sin(angle), 0.0), mat)
        many.add_sphere((0.0, 0.0, 0.0), 0.005, mat)
        assert wd.Simulation(many, device="cpu", neighbor_skin=0.4).solver.search.plane_mask.shape == (0,)
