"""The seed's trial transfer fed with 3-sphere rocks (``shape="rock3"``) at reduced size: rocks,
not spheres, go through the chute onto the second belt; mass is conserved counting each rock once."""

import importlib.util
import os

import numpy as np
import pytest

SCENES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scenes")


def load(name):
    spec = importlib.util.spec_from_file_location(f"scene_{name}", os.path.join(SCENES, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_trial_transfer_shape_option_is_validated():
    trial = load("trial_transfer")
    assert trial.PARAMETERS["shape"][0] == "sphere"  # spheres stay the default
    with pytest.raises(ValueError, match="trial_transfer.shape"):
        trial.build(device="cpu", shape="cube")
    rock = trial.rock_template(0.02)
    assert rock.sphere_count == 3
    assert rock.volume == pytest.approx(4.0 / 3.0 * np.pi * 0.02**3, rel=1e-3)  # same mass as the sphere


@pytest.mark.slow
def test_trial_transfer_with_rocks_two_seconds_reduced_size(device):
    """100 rocks/s (the volume of 20 mm spheres) for 2 s: every rock is a 3-sphere clump with a
    random orientation; they ride the feed belt, go through the chute onto the receiving belt,
    none below it or lost, mass conserved, and they are carried along +y."""
    trial = load("trial_transfer")
    sim = trial.build(device=device, feed_rate=100.0, particle_radius=0.02, duration_hint=2.0, shape="rock3")
    assert sim.model.bodies is not None and np.all(sim.model.bodies.sphere_count.numpy() == 3)
    sim.run(2.0)
    s = trial.summary(sim)
    assert s["inserted"] == 200
    live = sim.clump_active()
    # the leading rocks reach the end of the receiving belt at about 2 s: whether one has been
    # delivered by then depends on round-off (measured: none on the CPU's full rows, one with half pairs)
    delivered = sim.removed()["delivered"][0]
    assert delivered <= 2 and live.sum() + delivered == 200
    assert sim.active().sum() == 3 * live.sum()  # rocks, each with its three spheres
    assert np.all(sim.model.bodies.host["sphere_body"] >= 0), "no free spheres in the rock feed"
    x, v = trial.particle_centres(sim)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(v))
    receiving = sim.belts["receiving_belt"]
    assert s["on_receiving_belt"] > 20, "the rocks went through the chute onto the second belt"
    assert sim.positions()[sim.active()][:, 2].min() > receiving.origin[2], "no rock sphere below the receiving belt"
    assert sim.removed()["domain"][0] == 0, "no rock left the model"
    removed = sum(m for _, m in sim.removed().values())
    assert s["inserted_mass"] == pytest.approx(trial.held_mass(sim) + removed, rel=1e-5)
    # orientations are spread (random at insertion, then tumbled by the chute), not all alike
    q = sim.clump_orientations()[live]
    assert np.abs(q @ q[0]).min() < 0.5
    landed = (x[:, 2] < receiving.origin[2] + 0.1) & (x[:, 1] > 0.4)
    assert landed.sum() >= 5
    assert 0.3 * trial.BELT_SPEED < np.median(v[landed, 1]) < 1.05 * trial.BELT_SPEED
