"""Checkpoint and restart: a restarted run equals the uninterrupted one, bit for bit on the CPU."""

import h5py
import numpy as np
import pytest

from warpdem.checkpoint import load_checkpoint, save_checkpoint
from warpdem.output import Recorder, RunFile
from warpdem.sensors import MassFlowSensor, VelocityGridSensor, WallLoadSensor

from test_io_scenes import pile_simulation


def history_arrays(sim):
    h = sim.contacts_history
    count = h.count.numpy()
    other = h.other.numpy()
    spring = h.spring.numpy()
    mask = np.arange(other.shape[1])[None, :] < count[:, None]
    return count, np.where(mask, other, -1), np.where(mask[..., None], spring, 0.0)


def snapshot(sim):
    s = sim.state
    return [s.positions.numpy(), s.velocities.numpy(), s.angular_velocities.numpy(), s.orientations.numpy(),
            s.forces.numpy(), s.torques.numpy(), s.dissipated.numpy(), *history_arrays(sim)]


class Counter:
    """A component with state of its own (like a factory's random generator)."""

    def __init__(self, seed):
        self.rng = np.random.default_rng(seed)
        self.draws = []

    def draw(self):
        self.draws.append(float(self.rng.random()))

    def checkpoint_state(self):
        return {"rng": self.rng.bit_generator.state, "draws": np.array(self.draws)}

    def restore_state(self, data):
        self.rng.bit_generator.state = data["rng"]
        self.draws = list(data["draws"])


def test_restart_is_bit_identical_on_cpu(tmp_path):
    """Run 4000 steps; checkpoint at 2000; a fresh simulation restored there ends identical."""
    reference = pile_simulation((4, 4, 3))
    ref_counter = Counter(3)
    reference.register_component("counter", ref_counter)
    reference.step(2000)
    path = save_checkpoint(reference, tmp_path / "ckpt.h5")
    for _ in range(8):
        reference.step(250)
        ref_counter.draw()
    assert np.count_nonzero(history_arrays(reference)[0]) > 10, "too few contacts to test the history"
    assert np.any(history_arrays(reference)[2] != 0.0)

    restarted = pile_simulation((4, 4, 3))
    counter = Counter(99)
    restarted.register_component("counter", counter)
    attrs = load_checkpoint(restarted, path)
    assert attrs["step_count"] == 2000 and restarted.step_count == 2000
    assert restarted.time == pytest.approx(2000 * restarted.dt, rel=0, abs=0)
    for _ in range(8):
        restarted.step(250)
        counter.draw()
    assert restarted.time == reference.time
    for got, want in zip(snapshot(restarted), snapshot(reference)):
        np.testing.assert_array_equal(got, want)
    assert counter.draws == ref_counter.draws


def overlapping_spheres(planes: bool, skin: float, rolling_friction: float):
    """60 spheres (R = 10 mm) on a jittered lattice 1 mm apart, so that some are created
    overlapping (the gentle release holds them), thrown in random directions; optionally in a box."""
    import warnings

    import warpdem as wd

    rock = wd.Material(density=2500.0, shear_modulus=1e7, poisson_ratio=0.25, restitution=0.5,
                       static_friction=0.5, rolling_friction=rolling_friction)
    scene = wd.Scene()
    rng = np.random.default_rng(1)
    lattice = np.array([[i % 4, (i // 4) % 4, i // 16] for i in range(60)], dtype=float)
    scene.add_spheres(lattice * 0.021 + 0.01 + rng.uniform(-1e-3, 1e-3, (60, 3)), 0.01, rock,
                      velocities=rng.normal(0.0, 0.3, (60, 3)))
    if planes:
        scene.add_box((-0.05, -0.05, 0.0), (0.15, 0.15, 1.0), rock)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the warning about spheres created overlapping
        return wd.Simulation(scene, device="cpu", neighbor_skin=skin)


@pytest.mark.parametrize("planes, skin, rolling_friction", [(False, 0.0, 0.0), (True, 0.4, 0.1)],
                         ids=["free", "box-skin-rolling"])
@pytest.mark.parametrize("saved_at", [10, 700], ids=["while-held", "after-release"])
def test_restart_around_the_release_and_between_skin_rebuilds_is_bit_identical(tmp_path, planes, skin,
                                                                                rolling_friction, saved_at):
    """Spheres created overlapping are held at the release speed for a while: a checkpoint taken
    while some are held, or after all were let go, restarts bit for bit, and so does one taken
    (with a neighbour skin) between two rebuilds of the neighbour rows. Before, a restart held
    every overlapping sphere again (velocities off by 0.6 m/s one step later); and its rebuild
    of the rows at once moved later rebuilds, which changed results while a contact's share of
    the rolling cap counted the rows' candidates (5e-5 m apart after 900 steps; it now counts
    the touching entries, test_cell_list.py)."""
    reference = overlapping_spheres(planes, skin, rolling_friction)
    assert reference.relaxation.active
    reference.step(saved_at)
    assert reference.relaxation.active == (saved_at == 10)
    path = save_checkpoint(reference, tmp_path / "ckpt.h5")
    reference.step(900)
    restarted = overlapping_spheres(planes, skin, rolling_friction)
    load_checkpoint(restarted, path)
    restarted.step(900)
    for got, want in zip(snapshot(restarted), snapshot(reference)):
        np.testing.assert_array_equal(got, want)


def test_restart_without_checkpoint_diverges(tmp_path):
    """The identity above is not trivial: restoring only positions and velocities is not enough."""
    reference = pile_simulation((4, 4, 3))
    reference.step(700)
    path = save_checkpoint(reference, tmp_path / "ckpt.h5")
    reference.step(800)
    partial = pile_simulation((4, 4, 3))
    load_checkpoint(partial, path)
    partial.contacts_history.spring.zero_()  # particle and plane springs
    partial.step(800)
    assert not np.array_equal(partial.state.positions.numpy(), reference.state.positions.numpy())


def test_recorder_restart_continues_sensors_ledger_and_frames(tmp_path):
    def recorder(sim, name):
        sensors = [MassFlowSensor((0, 0, 0.03), (0, 0, -1)), VelocityGridSensor((0, 0, 0), (0.1, 0.1, 0.1), (2, 2, 2)),
                   WallLoadSensor.planes(sim)]
        return Recorder(sim, frame_interval=0.01, hdf5=tmp_path / f"{name}.h5", sensors=sensors,
                        checkpoint=tmp_path / f"{name}.ckpt.h5", checkpoint_interval=0.04)

    full_sim = pile_simulation((3, 3, 3))
    with recorder(full_sim, "full") as rec:
        interval = rec.frame_interval
        rec.run(8 * interval)
    first_sim = pile_simulation((3, 3, 3))
    with recorder(first_sim, "first") as rec:
        rec.run(4 * interval)  # the checkpoint at close is at frame 4
    second_sim = pile_simulation((3, 3, 3))
    rec = recorder(second_sim, "second")
    rec.restore(tmp_path / "first.ckpt.h5")
    with rec:
        rec.run(4 * interval)
    with RunFile(tmp_path / "full.h5") as full, RunFile(tmp_path / "second.h5") as second:
        assert second.attrs["restarted_from"].endswith("first.ckpt.h5")
        k0 = int(np.argmin(np.abs(full.times - second.times[0])))
        assert full.times[k0] == second.times[0] and full.frame_count - k0 == second.frame_count
        for k in range(second.frame_count):
            np.testing.assert_array_equal(second.frame(k)["position"], full.frame(k0 + k)["position"])
        for name in ("residual", "dissipated_sliding", "initial"):
            np.testing.assert_array_equal(second.energy()[name], full.energy()[name][k0:])
        for sensor, fields in full.sensors().items():
            for field, values in fields.items():
                np.testing.assert_array_equal(second.sensors()[sensor][field][1:], values[k0 + 1:],
                                              err_msg=f"{sensor}/{field}")


def test_checkpoint_refuses_a_different_simulation(tmp_path):
    sim = pile_simulation((3, 3, 2))
    path = save_checkpoint(sim, tmp_path / "ckpt.h5")
    with pytest.raises(ValueError, match="particle_count"):
        load_checkpoint(pile_simulation((3, 3, 3)), path)
    with pytest.raises(ValueError, match="dt"):
        load_checkpoint(pile_simulation((3, 3, 2), rayleigh_fraction=0.2), path)
    other = pile_simulation((3, 3, 2))
    other.register_component("counter", Counter(1))
    with pytest.raises(ValueError, match="counter"):
        load_checkpoint(other, path)
    with pytest.raises(ValueError, match="does not exist"):
        load_checkpoint(sim, tmp_path / "nothing.h5")
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["x"] = 1
    with pytest.raises(ValueError, match="not a warpdem checkpoint"):
        load_checkpoint(sim, tmp_path / "other.h5")
    with pytest.raises(ValueError, match="does not exist"):
        save_checkpoint(sim, tmp_path / "no" / "ckpt.h5")


def test_checkpoint_of_an_older_layout_is_refused_by_name(tmp_path):
    """A checkpoint written before plane contacts moved into the contact rows (format_version 2)
    is refused with its version and what to do, not with a missing-array message."""
    sim = pile_simulation((3, 3, 2))
    path = save_checkpoint(sim, tmp_path / "ckpt.h5")
    load_checkpoint(sim, path)  # the current version loads
    with h5py.File(path, "a") as f:
        f.attrs["format_version"] = 2
    with pytest.raises(ValueError, match=r"format_version 2, this warpdem reads 3 \(the contact rows changed layout\)"):
        load_checkpoint(sim, path)


def test_checkpoint_is_written_atomically(tmp_path):
    sim = pile_simulation((2, 2, 2))

    class Broken:
        def checkpoint_state(self):
            return {"bad": object()}

        def restore_state(self, data):
            pass

    save_checkpoint(sim, tmp_path / "ckpt.h5")
    before = (tmp_path / "ckpt.h5").read_bytes()
    sim.register_component("broken", Broken())
    with pytest.raises(ValueError, match="JSON"):
        save_checkpoint(sim, tmp_path / "ckpt.h5")
    assert (tmp_path / "ckpt.h5").read_bytes() == before


def factory_simulation():
    import warpdem as wd

    rock = wd.Material(density=2500.0, shear_modulus=1.0e6, poisson_ratio=0.25, restitution=0.5)
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    scene.add_box((-0.1, -0.1, 0.0), (0.1, 0.1, 1.0), rock)
    scene.add_factory(wd.Region.box((-0.08, -0.08, 0.2), (0.08, 0.08, 0.3)), rock, wd.Uniform(0.004, 0.006),
                      particles_per_second=400.0, stop=1.0, interval=0.01, seed=11)
    scene.add_sink((-0.1, -0.1, -0.1), (0.1, 0.1, 0.02))
    return wd.Simulation(scene, device="cpu", rayleigh_fraction=0.2)


def test_restart_with_a_factory_and_sink_is_bit_identical(tmp_path):
    """Factory random state, its totals, inserted particles and sink counters survive a restart."""
    import warpdem as wd

    if not hasattr(wd, "Region"):
        pytest.skip("factories (issue 3) are not in this tree")
    reference = factory_simulation()
    reference.run(0.12)
    path = save_checkpoint(reference, tmp_path / "ckpt.h5")
    reference.run(0.12)
    restarted = factory_simulation()
    load_checkpoint(restarted, path)
    restarted.run(0.12)
    assert restarted.step_count == reference.step_count
    ref_f, new_f = reference.factories.factories[0], restarted.factories.factories[0]
    assert ref_f.inserted > 60 and new_f.inserted == ref_f.inserted and new_f.inserted_mass == ref_f.inserted_mass
    for got, want in zip(snapshot(restarted), snapshot(reference)):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(restarted.model.particle_active.numpy(), reference.model.particle_active.numpy())
    np.testing.assert_array_equal(restarted.model.particle_radius.numpy(), reference.model.particle_radius.numpy())
    assert restarted.model.removal.totals() == reference.model.removal.totals()
