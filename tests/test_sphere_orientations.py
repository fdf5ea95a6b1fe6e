"""Lone spheres' orientations left out of the step (``Simulation(sphere_orientations=False)``, an
effect a scene need not call for): they stay as placed, and the rest of the step is unchanged to the
bit, since a sphere's orientation enters no force."""

import warnings

import numpy as np
import pytest

import warpdem as wd
from test_one_material import R, rock


def test_sphere_orientations_left_out_change_nothing_else(device):
    """``Simulation(sphere_orientations=False)``: lone spheres keep the orientations they were placed
    with, and everything else steps as with them integrated, to the bit (the orientation enters no
    force). With them integrated, the spheres, thrown into a box at random speeds, turn."""
    runs = []
    for integrated in (True, False):
        scene = wd.Scene()
        stone = rock(shear_modulus=1.0e7)
        scene.add_box((0, 0, 0), (0.06, 0.06, 0.2), stone)
        rng = np.random.default_rng(6)
        idx = np.arange(4 * 4 * 5)
        centers = np.stack([idx % 4, (idx // 4) % 4, idx // 16], axis=1) * 2.3 * R + 2.0 * R
        centers = centers + rng.uniform(-0.1, 0.1, centers.shape) * R
        scene.add_spheres(centers, R, stone, velocities=rng.uniform(-0.3, 0.3, (len(idx), 3)))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sim = wd.Simulation(scene, contact_model=wd.HertzMindlin(rolling_model="constant"), device=device,
                                sphere_orientations=integrated)
        start = sim.orientations()
        sim.run(0.2)
        runs.append((sim, start))
    (on, on_start), (off, off_start) = runs
    assert len(on.contacts()) > 10, "too few contacts to compare"
    for name in ("positions", "velocities", "angular_velocities", "forces", "torques"):
        np.testing.assert_array_equal(getattr(on.state, name).numpy(), getattr(off.state, name).numpy(), err_msg=name)
    np.testing.assert_array_equal(off.orientations(), off_start)
    turned = np.abs(np.abs(np.sum(on.orientations() * on_start, axis=1)) - 1.0)
    assert turned.max() > 1e-3, "no sphere turned with the orientations integrated"


def test_sphere_orientations_must_be_a_flag():
    scene = wd.Scene()
    scene.add_sphere((0, 0, 0), R, rock())
    with pytest.raises(ValueError, match="sphere_orientations"):
        wd.Simulation(scene, device="cpu", sphere_orientations="no")
