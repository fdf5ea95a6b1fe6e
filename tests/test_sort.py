"""Particles sorted by cell (warpdem.reorder): every per-slot array moves with its particle, the
contact history to the bit, and the run goes on as the unsorted one does."""

import os
import sys

import numpy as np
import pytest
import warp as wp

import warpdem as wd
from warpdem.checkpoint import contact_rows_layout, convert_contact_rows
from warpdem.kernels.reorder import spread_bits
from warpdem.output import Recorder, RunFile
from warpdem.reorder import cell_order
from warpdem.sensors import MassFlowSensor, WallLoadSensor

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks"))
from bench_settling import build  # noqa: E402


def shuffled_block(device, count=1500, *, rolling_model="epsd", steps=40):
    """The benchmark's dense block (Hertz-Mindlin, rolling friction, skin 0.4 R_min) in a random
    slot order, after ``steps`` steps (contacts with tangential and rolling history; for the
    first few, the start-up release still holds the particles created overlapping)."""
    sim = build(count, device, 0.4, shuffle=True, rolling_model=rolling_model, max_contacts=None)
    sim.step(steps)
    return sim


def by_id(sim) -> dict:
    """Every per-particle quantity keyed by persistent id, and each contact's history keyed by
    (id, partner id or plane)."""
    ids = sim.model.host["particle_id"]
    active = sim.active()
    out = {}
    for name in ("positions", "position_residuals", "velocities", "angular_velocities", "orientations", "forces",
                 "torques", "dissipated"):
        values = getattr(sim.state, name).numpy()
        out[name] = {int(i): values[s].tolist() for s, i in enumerate(ids) if active[s]}
    for name in ("radius", "mass", "inertia", "material"):
        out[name] = {int(i): float(sim.model.host[name][s]) for s, i in enumerate(ids) if active[s]}
    h = sim.contacts_history
    n = sim.model.particle_count
    rows = convert_contact_rows({k: getattr(h, k).numpy() for k in ("other", "spring", "rolling", "count")}, n,
                                contact_rows_layout(sim), "full", "test")
    contacts = {}
    for s in range(n):
        for k in range(rows["count"][s]):
            partner = int(rows["other"][s, k])
            key = (int(ids[s]), int(ids[partner]) if partner < n else f"plane {partner - n}")
            rolling = rows["rolling"][s, k].tolist() if rows["rolling"].shape[1] else None
            contacts[key] = (rows["spring"][s, k].tolist(), rolling)
    out["contacts"] = contacts
    relaxation = sim.relaxation
    if relaxation.active:  # the start-up release of particles created overlapping
        caps = relaxation.speed_caps.numpy()
        out["held"] = {int(i): (bool(relaxation.held[s]), float(relaxation.caps[s]), float(caps[s]))
                       for s, i in enumerate(ids) if active[s]}
    return out


@wp.kernel
def spread(values: wp.array(dtype=wp.uint64), out: wp.array(dtype=wp.uint64)):
    i = wp.tid()
    out[i] = spread_bits(values[i])


def test_morton_bits_are_spread_to_every_third_bit():
    """Bit k of a cell coordinate goes to bit 3k (x, y and z then interleave in the key)."""
    values = [0, 1, 2, 3, 5, 2**20, 2**21 - 1, 2**21]
    out = wp.zeros(len(values), dtype=wp.uint64, device="cpu")
    wp.launch(spread, dim=len(values), inputs=[wp.array(values, dtype=wp.uint64, device="cpu"), out], device="cpu")
    expected = [sum(((v >> b) & 1) << (3 * b) for b in range(21)) for v in values]
    assert out.numpy().tolist() == expected
    assert expected[-1] == 0, "bits above the 21st are dropped"


def test_cell_order_puts_the_active_particles_first_in_cell_order():
    x = np.array([[0.35, 0.0, 0.0], [9.0, 9.0, 9.0], [0.05, 0.0, 0.0], [0.15, 0.0, 0.0], [0.0, 0.0, 0.0]])
    active = np.array([True, False, True, True, False])
    assert cell_order(x, active, 0.1).tolist() == [2, 3, 0, 1, 4]


@pytest.mark.parametrize("rolling_model", ["epsd", "constant"])
def test_a_sort_moves_every_particle_and_contact_history_exactly(device, rolling_model):
    """After a sort, each particle (by id) has its state, constants, accumulated losses and
    start-up speed cap to the bit, and each contact (by the ids of its pair, or its plane) its
    tangential and rolling springs to the bit; the active particles fill the first slots, in cell order, so the launches cover
    only them. On the CPU the rows hold each pair once (half layout), on CUDA twice."""
    sim = shuffled_block(device, rolling_model=rolling_model, steps=5)
    before = by_id(sim)
    assert sum(held for held, _, _ in before["held"].values()) > 50, "the start-up release holds particles"
    assert len(before["contacts"]) > 3 * len(before["positions"]), "too few contacts to compare"
    assert sim.sort_particles()
    after = by_id(sim)
    for name, values in before.items():
        assert after[name] == values, name
    active = sim.active()
    count = int(active.sum())
    assert active[:count].all()
    assert sim.solver.search.span < 2 * count
    x = sim.state.positions.numpy()[:count]
    assert cell_order(x, np.ones(count, dtype=bool), sim.solver.search.cell_size).tolist() == list(range(count))
    assert not sim.sort_particles(), "in cell order already"


def test_a_sorted_run_goes_on_as_the_unsorted_one(device):
    """Two runs of the shuffled block, one sorted after 40 steps: 60 steps later every particle
    (by id) is within 1e-6 m and 1e-4 m/s of its twin (the contact forces are summed in another
    order), and the dissipated energy agrees within 1e-5."""
    runs = [shuffled_block(device) for _ in range(2)]
    assert runs[1].sort_particles()
    for sim in runs:
        sim.step(60)
    a, b = (by_id(sim) for sim in runs)
    keys = sorted(a["positions"])
    for name, tolerance in (("positions", 1e-6), ("velocities", 1e-4)):
        va = np.array([a[name][k] for k in keys])
        vb = np.array([b[name][k] for k in keys])
        np.testing.assert_allclose(vb, va, rtol=0.0, atol=tolerance, err_msg=name)
    lost = [sim.state.dissipated.numpy().sum() for sim in runs]
    assert lost[1] == pytest.approx(lost[0], rel=1e-5)
    assert lost[0] > 0.0


def test_the_sensors_per_slot_state_follows_a_sort():
    """The wall-load sensor's touching (slot, plane) pairs and last velocities, and the mass-flow
    sensor's last sides, positions and ids, are those it would record from the sorted slots; a
    sensor update straight after the sort sees no crossing and no new impact."""
    sim = shuffled_block("cpu", count=600)
    floor = WallLoadSensor.planes(sim, name="floor")
    flow = MassFlowSensor((0.0, 0.0, 0.02), (0.0, 0.0, -1.0), name="flow")
    for sensor in (floor, flow):
        sensor.update(sim)
        sim.follow_slots(sensor)
    assert len(floor._touching) > 20 and 0 < flow._side.sum() < len(flow._side)
    assert sim.sort_particles()
    first, element, _ = floor._contacts(sim)
    assert floor._touching == set(zip(first.tolist(), element.tolist()))
    np.testing.assert_array_equal(floor._v_prev, sim.state.velocities.numpy())
    np.testing.assert_array_equal(flow._x, sim.state.positions.numpy().astype(np.float64))
    np.testing.assert_array_equal(flow._side, (sim.state.positions.numpy().astype(np.float64)[:, 2] <= 0.02))
    impact = floor._impact.copy()
    floor.update(sim)
    flow.update(sim)
    np.testing.assert_array_equal(floor._impact, impact)
    assert flow._window_mass == 0.0 and flow.total_count == 0.0


def feed_scene(sort_interval):
    """A factory feeding 0.5 kg/s through a mass-flow plane onto a floor plane, particles leaving
    the domain at its sides (a box of planes would hold them): slots are emptied and refilled."""
    rock = wd.Material(density=2500.0, shear_modulus=1.0e6, poisson_ratio=0.25, restitution=0.5,
                       static_friction=0.5, rolling_friction=0.05)
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    scene.add_factory(wd.Region.box((-0.05, -0.05, 0.3), (0.05, 0.05, 0.35)), rock, wd.Fixed(0.005),
                      kg_per_second=0.5, velocity=(1.0, 0.0, -1.0), interval=0.01, seed=4, capacity=200)
    scene.add_plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), rock)
    scene.set_domain((-0.3, -0.3, -0.05), (0.3, 0.3, 0.5))
    return wd.Simulation(scene, device="cpu", rayleigh_fraction=0.15, neighbor_skin=0.4, sort_interval=sort_interval)


def test_factory_sinks_and_sensors_follow_the_sorts(tmp_path):
    """A feed whose particles cross a mass-flow plane, land and slide on a floor and leave the
    domain, recorded with a mass-flow and a floor-load sensor and the energy ledger, sorted every
    150 steps (about 13 sorts), against the same run unsorted, over 0.4 s: the file's ids follow
    the particles from frame to frame, every particle (by id) within 1 mm of its twin, the same particles inserted and removed, the same mass through the
    plane to 1 %, floor loads and impact energies within 5 %, and a ledger residual as small.
    (The runs agree to the bit until the first landings, then the collisions amplify the rounding
    of forces summed in another order, about tenfold each 0.05 s: a longer run diverges.)"""
    results = []
    for interval in (0, 150):
        sim = feed_scene(interval)
        flow = MassFlowSensor((0.0, 0.0, 0.2), (0.0, 0.0, -1.0), name="flow")
        floor = WallLoadSensor.planes(sim, name="floor")
        path = tmp_path / f"run_{interval}.h5"
        sorts = []
        if interval:
            original = sim.sort_particles
            sim.sort_particles = lambda: sorts.append(original()) or sorts[-1]
        with Recorder(sim, frame_interval=0.05, hdf5=path, sensors=[flow, floor], samples_per_frame=10) as rec:
            rec.run(0.4)
        with RunFile(path) as run:
            sensors = run.sensors()
            energy = run.energy()
            frames = [run.frame(k) for k in range(run.frame_count)]
        # the files' ids follow the particles: between frames 0.05 s apart, an id moves at most
        # what 3 m/s allows (slot numbers would jump, as factories refill slots and sorts move them)
        for before, after in zip(frames, frames[1:]):
            assert len(np.unique(after["id"])) == len(after["id"])
            x0 = dict(zip(before["id"].tolist(), before["position"]))
            jumps = [np.linalg.norm(x - x0[i]) for i, x in zip(after["id"].tolist(), after["position"]) if i in x0]
            assert max(jumps, default=0.0) < 0.15
        results.append({"inserted": sim.factories.factories[0].inserted, "removed": sim.removed(),
                        "flow": sensors["flow"]["mass_total_kg"][-1], "floor": sensors["floor"],
                        "residual": np.abs(energy["residual_percent"]).max(), "sorts": sum(map(bool, sorts)),
                        "ids": sim.model.host["particle_id"][sim.active()],
                        "x": dict(zip(sim.model.host["particle_id"][sim.active()].tolist(),
                                      sim.state.positions.numpy()[sim.active()]))})
    plain, sorted_run = results
    assert sorted_run["sorts"] >= 5
    assert len(np.unique(sorted_run["ids"])) == len(sorted_run["ids"])
    assert sorted(sorted_run["x"]) == sorted(plain["x"])
    assert max(np.abs(sorted_run["x"][i] - x).max() for i, x in plain["x"].items()) < 1e-3
    assert sorted_run["inserted"] == plain["inserted"]
    assert sorted_run["removed"]["domain"][0] == plain["removed"]["domain"][0] > 0
    assert sorted_run["flow"] == pytest.approx(plain["flow"], rel=0.01)
    assert plain["flow"] > 0.1
    for key in ("normal_force_mean", "impact_energy"):
        assert np.sum(sorted_run["floor"][key]) == pytest.approx(np.sum(plain["floor"][key]), rel=0.05), key
        assert np.sum(plain["floor"][key]) > 0.0, key
    assert sorted_run["residual"] < max(2.0 * plain["residual"], 0.5)


def test_a_component_that_keeps_slots_without_following_them_stops_the_sort():
    class PerSlot:
        def checkpoint_state(self):
            return {"last_x": np.zeros((sim.model.particle_count, 3))}

        def restore_state(self, data):
            pass

    sim = shuffled_block("cpu", count=300)
    sim.register_component("per_slot", PerSlot())
    with pytest.raises(ValueError, match=r"PerSlot keeps state per particle slot.*permute_slots.*sort_interval=0"):
        sim.sort_particles()


def test_sort_interval_is_checked():
    with pytest.raises(ValueError, match="sort_interval must be an integer >= 0, got -1"):
        wd.Simulation(wd.Scene(), device="cpu", sort_interval=-1)


def test_scenes_with_clumps_are_not_sorted():
    mat = wd.Material(density=2500.0, shear_modulus=1.0e7, poisson_ratio=0.25, restitution=0.5)
    scene = wd.Scene()
    scene.add_clump(wd.shapes.pair(0.01), (0.5, 0.0, 0.5), mat)
    with pytest.raises(ValueError, match="sort_interval must be 0 for a scene with clumps"):
        wd.Simulation(scene, device="cpu", sort_interval=100)
    sim = wd.Simulation(scene, device="cpu")
    with pytest.raises(ValueError, match="scenes with clumps are not sorted"):
        sim.sort_particles()


def test_a_restart_of_a_sorted_run_sorts_when_the_uninterrupted_run_does(tmp_path):
    """The checkpoint keeps the step of the last sort: a run sorted every 150 steps, restarted
    from a checkpoint written between two sorts, equals the uninterrupted run to the bit."""
    from warpdem.checkpoint import load_checkpoint, save_checkpoint

    reference = feed_scene(150)
    reference.run(0.2)
    path = save_checkpoint(reference, tmp_path / "sorted.h5")
    assert reference.step_count > reference._last_sort > 0, "written between two sorts"
    reference.run(0.15)
    restarted = feed_scene(150)
    load_checkpoint(restarted, path)
    restarted.run(0.15)
    assert restarted.step_count == reference.step_count and restarted._last_sort == reference._last_sort
    for name in ("positions", "velocities", "angular_velocities", "dissipated"):
        np.testing.assert_array_equal(getattr(restarted.state, name).numpy(), getattr(reference.state, name).numpy())
    np.testing.assert_array_equal(restarted.model.host["particle_id"], reference.model.host["particle_id"])
