"""Energy ledger: the balance closes for a settling pile, and external work enters the books."""

import numpy as np
import pytest

import warpdem as wd
from warpdem.ledger import EnergyLedger

from test_io_scenes import pile_simulation


@pytest.mark.slow
@pytest.mark.parametrize("contact_model", ["hertz_mindlin", "linear"])
def test_settling_pile_balance_closes_within_one_percent(contact_model):
    """80 spheres fall, collide, rub and roll to rest: residual < 1 % of the energy put in, every frame.

    At 5 % of the Rayleigh time the worst frame is ~0.5 % (the first, when little energy has moved);
    at 10 % it is ~1.2 % there and 0.2-0.3 % once settled (velocity-Verlet error, ~dt^2)."""
    sim = pile_simulation(contact_model=contact_model, rayleigh_fraction=0.05)
    ledger = EnergyLedger(sim)
    first = ledger.sample()
    assert first.residual == pytest.approx(0.0, abs=1e-12)
    worst = 0.0
    for _ in range(30):
        sim.run(0.01)
        entry = ledger.sample()
        worst = max(worst, abs(entry.residual_percent))
    # the pile really settled, and every loss channel took part
    assert entry.kinetic < 1e-2 * entry.energy_in
    assert entry.dissipated_normal > 0.0 and entry.dissipated_sliding > 0.0 and entry.dissipated_rolling > 0.0
    assert entry.energy_in > 0.3 * (first.potential - entry.potential)
    assert worst < 1.0, f"energy balance residual reached {worst:.3f} % of the energy put in"


def test_hertz_tangential_spring_stiffening_is_booked():
    """An oblique frictional Hertz impact (k_t grows with sqrt(overlap)): the balance closes to 0.1 %."""
    mat = wd.Material(density=2500.0, shear_modulus=1.0e7, poisson_ratio=0.25, restitution=0.7,
                      static_friction=0.8)
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    scene.add_sphere((0.0, 0.0, 0.0), 0.01, mat, velocity=(1.0, 0.0, 0.0), angular_velocity=(0.0, 0.0, 30.0))
    scene.add_sphere((0.03, 0.012, 0.0), 0.01, mat, velocity=(-1.0, 0.0, 0.0))
    sim = wd.Simulation(scene, rayleigh_fraction=0.05, device="cpu")
    ledger = EnergyLedger(sim)
    ledger.sample()
    sim.run(0.03)
    entry = ledger.sample()
    assert entry.dissipated_sliding > 0.0 and entry.dissipated_normal > 0.0
    assert abs(entry.residual_percent) < 0.5


class Kicker:
    """Adds a velocity to every particle between steps and books the work it did."""

    def __init__(self, sim, dv):
        self.sim, self.dv, self.work = sim, np.asarray(dv, dtype=np.float32), 0.0

    def kick(self):
        state, model = self.sim.state, self.sim.model
        v = state.velocities.numpy()
        m = model.particle_mass.numpy().astype(np.float64)
        before = 0.5 * np.sum(m * np.sum(v.astype(np.float64) ** 2, axis=1))
        v = v + self.dv
        after = 0.5 * np.sum(m * np.sum(v.astype(np.float64) ** 2, axis=1))
        state.velocities.assign(v)
        self.work += after - before

    def energy_terms(self):
        return {"work": self.work}


def test_external_work_enters_the_balance():
    sim = pile_simulation((3, 3, 2))
    kicker = Kicker(sim, (0.05, 0.0, 0.0))
    sim.register_component("kicker", kicker)
    ledger = EnergyLedger(sim)
    ledger.sample()
    for _ in range(10):
        sim.run(0.005)
        kicker.kick()
    entry = ledger.sample()
    assert entry.work_external == pytest.approx(kicker.work)
    assert abs(entry.work_external) > 0.05 * entry.energy_in
    assert abs(entry.residual_percent) < 1.0
    # a ledger that ignored the work would not balance
    sim.components.clear()
    assert abs(ledger.sample().residual) > 10 * abs(entry.residual)


def test_bad_energy_term_key_is_refused():
    sim = pile_simulation((2, 2, 1))

    class Bad:
        def energy_terms(self):
            return {"heat": 1.0}

    sim.register_component("bad", Bad())
    with pytest.raises(ValueError, match="heat"):
        EnergyLedger(sim).sample()


@pytest.mark.slow
def test_balance_with_a_factory_and_a_sink():
    """Particles inserted and removed: the factory books each particle's energy as it writes it, the
    sink as it takes it (their energy_terms). Half the floor is a sink, the other half collects a pile: the residual
    stays within 1 % of the energy put in every frame and of the energy dissipated at the end
    (measured: 0.12 % and 0.54 %)."""
    if not hasattr(wd, "Region"):
        pytest.skip("factories (issue 3) are not in this tree")
    rock = wd.Material(density=2500.0, shear_modulus=1.0e6, poisson_ratio=0.25, restitution=0.5,
                       static_friction=0.5)
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    scene.add_box((-0.1, -0.1, 0.0), (0.1, 0.1, 1.0), rock)
    scene.add_factory(wd.Region.box((-0.08, -0.08, 0.1), (0.08, 0.08, 0.15)), rock, wd.Uniform(0.004, 0.006),
                      particles_per_second=400.0, velocity=(0.0, 0.0, -0.5), stop=1.0, interval=0.01, seed=11)
    scene.add_sink((0.0, -0.1, -0.1), (0.1, 0.1, 0.03))
    sim = wd.Simulation(scene, device="cpu", rayleigh_fraction=0.1)
    ledger = EnergyLedger(sim)
    ledger.sample()
    worst = 0.0
    for _ in range(30):
        for _ in range(5):
            sim.run(0.002)
            ledger.track()
        entry = ledger.sample()
        worst = max(worst, abs(entry.residual_percent))
    assert sim.model.removal.totals()["sink0"][0] > 10
    assert entry.inserted > 0.0 and entry.removed > 0.0 and entry.dissipated > 0.0
    assert worst < 1.0, f"residual reached {worst:.3f} % of the energy put in"
    assert abs(entry.residual) < 0.01 * entry.dissipated
    # without these books the balance would be off by the energy the particles brought and took
    assert abs(entry.inserted - entry.removed) > 100 * abs(entry.residual)


def belt_simulation():
    mat = wd.Material(density=2500.0, shear_modulus=1.0e7, poisson_ratio=0.25, restitution=0.5, static_friction=0.5,
                      rolling_friction=0.05)
    scene = wd.Scene()
    scene.add_conveyor(length=1.0, width=0.3, speed=2.0, head_pulley_radius=0.1, material=mat)
    k = np.arange(6)
    scene.add_spheres(np.stack([0.1 + 0.03 * (k % 3), -0.03 + 0.06 * (k // 3), 0.02 + 0.01 * k], 1), 0.008, mat)
    return wd.Simulation(scene, device="cpu", rayleigh_fraction=0.1)


def test_belt_driven_balance_closes():
    """Spheres dropped on a 2 m/s belt are dragged up to belt speed; the belt's work (State.wall_work,
    booked by the mesh kernel each step) balances the books. Measured at 10 % of Rayleigh: worst
    frame 0.52 % (first impacts), 0.07 % at the end."""
    if not hasattr(wd.Scene, "add_conveyor"):
        pytest.skip("belts (issue 3) are not in this tree")
    sim = belt_simulation()
    ledger = EnergyLedger(sim)
    ledger.sample()
    worst = 0.0
    while sim.time < 0.25:
        sim.step(20)
        entry = ledger.sample()
        worst = max(worst, abs(entry.residual_percent))
    v = sim.velocities()
    assert np.all(np.abs(v[:, 0]) > 0.5), "the belt did not carry the spheres"
    assert entry.work_external > 0.4 * entry.energy_in
    assert worst < 1.0 and abs(entry.residual_percent) < 0.5, (worst, entry.residual_percent)


def test_wall_power_integral_matches_the_kernels_wall_work():
    """The host-side estimate (used when a State has no wall_work) agrees with the kernel's books."""
    from warpdem.ledger import wall_power

    if not hasattr(wd.Scene, "add_conveyor"):
        pytest.skip("belts (issue 3) are not in this tree")
    sim = belt_simulation()
    if getattr(sim.state, "wall_work", None) is None:
        pytest.skip("the mesh kernel books no wall_work in this tree")
    work, last = 0.0, (sim.time, wall_power(sim))
    while sim.time < 0.1:
        sim.step(1)
        power = wall_power(sim)
        work += 0.5 * (power + last[1]) * (sim.time - last[0])
        last = (sim.time, power)
    booked = float(sim.state.wall_work.numpy().sum())
    assert booked > 0.01
    assert work == pytest.approx(booked, rel=0.01)


def test_balance_with_a_clump_factory_and_a_sink():
    """Three-sphere rocks from a factory fall into a sink: each clump enters and leaves the books once, with its energy at its centre of mass (each of its
    spheres carries 1/3; a clump sphere's Model mass is the whole clump's, so booking spheres as
    free spheres counted each clump three times). The residual stays within 0.1 % of the energy
    put in, every frame."""
    if not hasattr(wd, "shapes") or not hasattr(wd, "Region"):
        pytest.skip("clump factories are not in this tree")
    mat = wd.Material(density=2500.0, shear_modulus=1.0e6, poisson_ratio=0.25, restitution=0.5, static_friction=0.5)
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    scene.add_factory(wd.Region.box((-0.15, -0.15, 0.0), (0.15, 0.15, 0.1)), mat, None, template=wd.shapes.rock3(0.01),
                      particles_per_second=200.0, velocity=(0.3, 0.0, -0.5), angular_velocity=(0.0, 5.0, 0.0),
                      stop=0.4, seed=5, interval=0.02)
    scene.add_sink((-1.0, -1.0, -1.0), (1.0, 1.0, -0.3), name="bin")
    scene.set_domain((-2.0, -2.0, -2.0), (2.0, 2.0, 2.0))
    sim = wd.Simulation(scene, device="cpu", expected_impact_speed=3.0)
    ledger = EnergyLedger(sim)
    ledger.sample()
    worst = 0.0
    for _ in range(16):
        for _ in range(5):
            sim.run(0.01)
            ledger.track()
        entry = ledger.sample()
        worst = max(worst, abs(entry.residual_percent))
    removed_count = sim.removed()["bin"][0]
    assert removed_count >= 10 and sim.model.bodies is not None
    assert entry.inserted > 0.0 and entry.removed > 0.0
    print(f"ledger.clump_factory.worst_residual_percent {worst:.3g}")
    assert worst < 0.1, f"residual reached {worst:.3f} % of the energy put in"


@pytest.mark.parametrize("contact_model", ["hertz_mindlin", "linear"])
def test_heavily_damped_pile_balance_closes(contact_model):
    """Restitution 0.01: the dashpots (damping ratio ~5, capped at m/dt) take nearly all of the
    energy. Their losses are booked with the velocities each particle ends the step with, which
    is the kinetic energy velocity Verlet's kicks remove; the residual stays within 1 % of the
    energy put in at every frame (the end-of-step estimate the dashpots use booked 3-6x the
    released energy on a steel pile)."""
    sim = pile_simulation((3, 3, 3), contact_model=contact_model, rayleigh_fraction=0.2, restitution=0.01)
    ledger = EnergyLedger(sim)
    ledger.sample()
    worst = 0.0
    for _ in range(12):
        sim.run(0.01)
        entry = ledger.sample()
        worst = max(worst, abs(entry.residual_percent))
    print(f"ledger.restitution_0.01.{contact_model}.worst_residual_percent {worst:.3g}")
    assert entry.dissipated_normal > 0.3 * entry.energy_in
    assert worst < 1.0, f"residual reached {worst:.3f} % of the energy put in"


@pytest.mark.parametrize("clumps", [False, True])
def test_factories_and_sinks_book_the_energy_each_particle_brings_and_takes(clumps):
    """In free flight (no contacts) the mechanical energy changes only where a particle comes or
    goes: across each step that inserts or removes, the change equals what the factory booked
    minus what the sink booked, to 1e-5 of it (float32 state, float64 sums; measured about 1e-6
    for spheres, 1e-5 for clumps). The ledger then reads these books and tracks no slots, so a
    sample reads no per-slot array for them."""
    from warpdem.energy import mechanical_energy

    rock = wd.Material(density=2500.0, shear_modulus=1.0e6, poisson_ratio=0.25, restitution=0.5, static_friction=0.5)
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    region = wd.Region.box((-0.15, -0.15, 0.0), (0.15, 0.15, 0.1))
    spin = dict(velocity=(0.3, 0.0, -0.5), angular_velocity=(0.0, 5.0, 0.0))
    if clumps:
        scene.add_factory(region, rock, None, template=wd.shapes.rock3(0.01), particles_per_second=100.0, stop=0.1,
                          seed=5, interval=0.02, **spin)
    else:
        scene.add_factory(region, rock, wd.Uniform(0.004, 0.006), particles_per_second=100.0, stop=0.1, seed=5,
                          interval=0.02, **spin)
    scene.add_sink((-1.0, -1.0, -1.0), (1.0, 1.0, -0.3), name="bin")
    scene.set_domain((-2.0, -2.0, -2.0), (2.0, 2.0, 2.0))
    sim = wd.Simulation(scene, device="cpu", expected_impact_speed=3.0)
    removal, runner = sim.model.removal, sim.factories
    events = {"inserted": 0, "removed": 0}
    while sim.time < 0.45:
        before = sum(mechanical_energy(sim.model, sim.state))
        booked_before = runner.inserted_energy - removal.energy_terms()["removed"]
        count_before = int(removal.removed_count.numpy().sum())
        sim.step(1)
        change = sum(mechanical_energy(sim.model, sim.state)) - before
        booked = runner.inserted_energy - removal.energy_terms()["removed"] - booked_before
        if booked != 0.0:
            events["inserted" if booked > 0.0 else "removed"] += 1
            assert abs(change - booked) <= 1e-5 * abs(booked), (sim.step_count, change, booked)
        elif int(removal.removed_count.numpy().sum()) == count_before:  # nothing came or went
            assert abs(change) <= 1e-9 + 1e-6 * abs(before)
    assert events["inserted"] >= 4 and events["removed"] >= 3, events
    ledger = EnergyLedger(sim)
    assert not ledger._tracks_slots()
    terms = ledger.external_terms()
    assert terms["inserted"] == runner.inserted_energy and terms["removed"] == removal.energy_terms()["removed"]
