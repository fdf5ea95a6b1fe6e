"""The shipped scenes run: the seed's trial transfer for 2 simulated seconds at reduced size, the
3-belt layout for a short while; particles stay finite, on the belts and above the lower belt."""

import importlib.util
import os

import numpy as np
import pytest

import warpdem as wd

SCENES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scenes")


def load(name):
    spec = importlib.util.spec_from_file_location(f"scene_{name}", os.path.join(SCENES, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def mass_is_conserved(sim):
    """Fed mass = mass in the model + mass the sinks and the domain box removed [kg]."""
    fed = sum(f.inserted_mass for f in sim.factories.factories)
    held = float(sim.model.particle_mass.numpy()[sim.active()].astype(np.float64).sum())
    removed = sum(m for _, m in sim.removed().values())
    return fed == pytest.approx(held + removed, rel=1e-5)


def test_trial_chute_is_a_cad_file_the_scene_loads():
    trial = load("trial_transfer")
    vertices, faces = wd.load_mesh(os.path.join(SCENES, trial.CHUTE_FILE), scale=trial.CHUTE_SCALE)
    assert len(faces) > 1000
    np.testing.assert_allclose(vertices.min(axis=0), [-0.35, -0.35, -1.05], atol=1e-9)
    np.testing.assert_allclose(vertices.max(axis=0), [0.55, 0.35, 0.4], atol=1e-9)


def test_trial_feed_zone_is_where_its_parameters_put_it():
    """The factory's region runs along the feed belt from feed_start for feed_length [m] (both
    checked against the 2 m belt, with errors that name the parameter)."""
    trial = load("trial_transfer")
    for start, length in [(0.1, 0.8), (0.7, 0.7), (0.6, 1.3)]:
        sim = trial.build(device="cpu", feed_start=start, feed_length=length)
        region = sim.factories.factories[0].region
        tail = -trial.FEED_BELT_LENGTH  # the feed belt's tail sits at x = -2 m, heading +x
        assert region.center[0] - region.half_extents[0] == pytest.approx(tail + start, abs=1e-9)
        assert 2.0 * region.half_extents[0] == pytest.approx(length, abs=1e-9)
    with pytest.raises(ValueError, match="trial_transfer.feed_length must be in"):
        trial.build(device="cpu", feed_start=1.5, feed_length=0.8)
    with pytest.raises(ValueError, match="trial_transfer.feed_start must be in"):
        trial.build(device="cpu", feed_start=-0.1)


@pytest.mark.slow
def test_trial_transfer_two_seconds_reduced_size(device):
    """100 particles/s of 20 mm spheres for 2 s: fed on the first belt, through the chute onto the
    second; all finite, none below the receiving belt, none lost through a wall, mass conserved."""
    trial = load("trial_transfer")
    sim = trial.build(device=device, feed_rate=100.0, particle_radius=0.02, duration_hint=2.0)
    sim.run(2.0)
    receiving = sim.belts["receiving_belt"]
    active = sim.active()
    x, v = sim.positions()[active], sim.velocities()[active]
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(v))
    s = trial.summary(sim)
    assert s["inserted"] == 200
    assert s["on_receiving_belt"] > 20, "the stream went through the chute onto the second belt"
    assert x[:, 2].min() > receiving.origin[2], "no particle below the receiving belt"
    assert sim.removed()["domain"][0] == 0, "no particle left the model (through a wall or off a belt)"
    assert mass_is_conserved(sim)
    # on the receiving belt the particles are carried along +y, not faster than the belt (rolling
    # spheres catch up with the belt only slowly, through rolling friction)
    landed = (x[:, 2] < receiving.origin[2] + 0.1) & (x[:, 1] > 0.4)  # past the chute outlet
    assert landed.sum() >= 5
    assert 0.3 * trial.BELT_SPEED < np.median(v[landed, 1]) < 1.05 * trial.BELT_SPEED


def test_actual_layout_builds_and_runs(device):
    layout = load("actual_layout")
    sim = layout.build(device=device, feed_rate=100.0, particle_radius=0.02, duration_hint=0.3)
    assert sim.model.meshes.count == 15  # 3 belts with skirts and tail plates, 3 chutes
    assert set(sim.belts) == {"belt1", "belt2", "belt3"}
    sim.run(0.3)
    x = sim.positions()[sim.active()]
    assert np.all(np.isfinite(x))
    assert sim.factories.factories[0].inserted == 30
    assert mass_is_conserved(sim)
