"""Factories: delivered rates (particles/s, kg/s, t/h) measured at a sink, size distributions
(statistical tests with fixed seeds), non-overlapping placement, shortfall reports, removal."""

import math
import warnings

import numpy as np
import pytest

import warpdem as wd

DENSITY = 2500.0  # [kg/m^3]
G = 9.81  # [m/s^2]


pytestmark = pytest.mark.filterwarnings("ignore:dt = .* steps per contact")  # free fall: no impacts


def soft_rock():
    # soft and large: a long time step keeps the CPU runs short (no contacts happen in free fall)
    return wd.Material(density=DENSITY, shear_modulus=1.0e6, poisson_ratio=0.25, restitution=0.5,
                       static_friction=0.5)


def ks_statistic(sample, cdf):
    """Kolmogorov-Smirnov distance between a sample and a continuous CDF."""
    x = np.sort(sample)
    f = cdf(x)
    n = len(x)
    return max(np.max(np.arange(1, n + 1) / n - f), np.max(f - np.arange(n) / n))


def falling_feed(device, sizes, **rate):
    """A factory 0.3 m above a sink: everything it inserts falls into the sink."""
    mat = soft_rock()
    scene = wd.Scene()
    region = wd.Region.box((-0.15, -0.15, 0.0), (0.15, 0.15, 0.1))
    factory = scene.add_factory(region, mat, sizes, stop=2.0, seed=7, **rate)
    scene.add_sink((-1.0, -1.0, -1.0), (1.0, 1.0, -0.3), name="bin")
    scene.set_domain((-2.0, -2.0, -2.0), (2.0, 2.0, 2.0))
    sim = wd.Simulation(scene, device=device, expected_impact_speed=3.0)
    return sim, factory


def measured_rate(sim, t0, t1):
    """(particles/s, kg/s) removed by the sink between t0 and t1 [s]."""
    sim.run(t0 - sim.time)
    n0, m0 = sim.removed()["bin"]
    sim.run(t1 - sim.time)
    n1, m1 = sim.removed()["bin"]
    return (n1 - n0) / (t1 - t0), (m1 - m0) / (t1 - t0)


def test_rate_in_particles_per_second_measured_at_a_sink(device):
    sim, factory = falling_feed(device, wd.Fixed(0.01), particles_per_second=200.0)
    rate, _ = measured_rate(sim, 0.5, 1.5)
    assert rate == pytest.approx(200.0, rel=0.02)
    assert factory.shortfall == 0
    assert sim.removed()["domain"] == (0, 0.0)


def test_rate_in_kg_per_second_and_tonnes_per_hour(device):
    sizes = wd.Uniform(0.008, 0.012)
    sim, factory = falling_feed(device, sizes, kg_per_second=2.0)
    _, mass_rate = measured_rate(sim, 0.5, 1.5)
    assert mass_rate == pytest.approx(2.0, rel=0.02)
    # 7.2 t/h = 2 kg/s: the mass held by the simulation after 1 s, from the model's own masses
    mat = soft_rock()
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    scene.add_factory(wd.Region.box((-0.3, -0.3, -0.3), (0.3, 0.3, 0.3)), mat, sizes, tonnes_per_hour=7.2,
                      stop=1.0, seed=3)
    sim = wd.Simulation(scene, device=device, expected_impact_speed=1.0)
    sim.run(1.0)
    active = sim.active()
    held = sim.model.particle_mass.numpy()[active].sum()
    assert held == pytest.approx(2.0, rel=0.02)
    assert wd.TONNE_PER_HOUR * 7.2 == pytest.approx(2.0)


def test_placement_is_non_overlapping_inside_the_region_with_the_asked_sizes(device):
    """Zero gravity and no velocity: inserted particles stay where the factory put them."""
    mat = soft_rock()
    sizes = wd.Normal(0.01, 0.002, low=0.006, high=0.014)
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    lower, upper = np.array([0.0, 0.0, 0.0]), np.array([0.4, 0.4, 0.2])
    factory = scene.add_factory(wd.Region.box(lower, upper), mat, sizes, particles_per_second=400.0, stop=1.0,
                                seed=11)
    sim = wd.Simulation(scene, device=device, expected_impact_speed=1.0)
    sim.run(1.0)
    active = sim.active()
    assert active.sum() == 400 and factory.inserted == 400
    x = sim.positions()[active]
    r = sim.model.particle_radius.numpy()[active].astype(np.float64)
    assert np.all(x - r[:, None] >= lower - 1e-6) and np.all(x + r[:, None] <= upper + 1e-6)
    gap = np.linalg.norm(x[:, None] - x[None], axis=2) - (r[:, None] + r[None]) + 3.0 * np.eye(len(r))
    assert gap.min() >= -1e-6, "no two inserted particles overlap"
    assert np.abs(sim.velocities()[active]).max() < 1e-9
    # the radii follow the truncated normal (KS test at the 1 % level)
    assert ks_statistic(r, sizes.cdf) < 1.63 / math.sqrt(len(r))


@pytest.mark.parametrize("seed", [1, 2])
def test_size_distributions_follow_their_laws(seed):
    rng = np.random.default_rng(seed)
    n = 20000
    critical = 1.63 / math.sqrt(n)  # KS, 1 %
    uniform = wd.Uniform(0.004, 0.01)
    assert ks_statistic(uniform.sample(rng, n), uniform.cdf) < critical
    normal = wd.Normal(0.008, 0.002)
    draw = normal.sample(rng, n)
    assert draw.min() >= normal.low and draw.max() <= normal.high
    assert ks_statistic(draw, normal.cdf) < critical
    assert wd.Fixed(0.005).sample(rng, 3).tolist() == [0.005] * 3
    # discrete by number: chi-square with 2 degrees of freedom below its 1 % point (9.21)
    by_number = wd.Discrete([0.004, 0.006, 0.01], [0.5, 0.3, 0.2])
    counts = np.array([(by_number.sample(rng, n) == r).sum() for r in by_number.radii])
    expected = n * by_number.fractions
    assert np.sum((counts - expected) ** 2 / expected) < 9.21
    # discrete by mass: number fractions ~ w / r^3, and the drawn mass splits as asked (2 %)
    by_mass = wd.Discrete([0.004, 0.006, 0.01], [0.2, 0.3, 0.5], by="mass")
    draw = by_mass.sample(rng, 10 * n)  # the mass sits in the few large ones: a larger sample
    mass = np.array([np.sum(draw[draw == r] ** 3) for r in by_mass.radii])
    np.testing.assert_allclose(mass / mass.sum(), [0.2, 0.3, 0.5], atol=0.02)
    assert by_mass.mean_cube() == pytest.approx(np.mean(draw**3), rel=0.02)
    assert uniform.mean_cube() == pytest.approx(np.mean(uniform.sample(rng, 10 * n) ** 3), rel=0.01)
    assert normal.mean_cube() == pytest.approx(np.mean(normal.sample(rng, 10 * n) ** 3), rel=0.01)


def test_unplaceable_rate_is_reported(device):
    mat = soft_rock()
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    # a region with room for a few particles only, asked for 1000/s
    factory = scene.add_factory(wd.Region.box((0, 0, 0), (0.05, 0.05, 0.05)), mat, wd.Fixed(0.01),
                                particles_per_second=1000.0, stop=0.1, max_attempts=20, name="crowded")
    sim = wd.Simulation(scene, device=device, expected_impact_speed=1.0)
    with pytest.warns(UserWarning, match="factory 'crowded' placed"):
        sim.run(0.1)
    report = factory.report()
    assert report["inserted"] == sim.active().sum() < 0.5 * report["asked"]
    assert factory.shortfall > 0


def test_removal_counts_mass_and_reuses_slots(device):
    """A feed of 100/s falling into a sink right below runs for 1 s on 20 slots; a particle that
    leaves the domain box is removed and counted too."""
    mat = soft_rock()
    scene = wd.Scene()
    scene.add_factory(wd.Region.box((-0.1, -0.1, 0.0), (0.1, 0.1, 0.05)), mat, wd.Fixed(0.01),
                      particles_per_second=100.0, capacity=20, seed=5)
    scene.add_sink((-1.0, -1.0, -1.0), (1.0, 1.0, -0.05), name="below")
    scene.set_domain((-0.5, -0.5, -1.5), (0.5, 0.5, 1.0))
    scene.add_sphere((0.3, 0.0, 0.5), 0.01, mat, velocity=(5.0, 0.0, 0.0))  # leaves through x = 0.5
    sim = wd.Simulation(scene, device=device, expected_impact_speed=5.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no shortfall: removed slots are reused
        sim.run(1.0)
    removed = sim.removed()
    one = DENSITY * 4.0 / 3.0 * math.pi * 0.01**3
    assert removed["domain"][0] == 1
    assert removed["domain"][1] == pytest.approx(one, rel=1e-5)
    count, mass = removed["below"]
    assert count >= 85  # 100 inserted, those of the last ~0.1 s still falling
    assert mass == pytest.approx(count * one, rel=1e-5)
    assert sim.active().sum() <= 20


def test_factory_input_errors():
    mat = soft_rock()
    scene = wd.Scene()
    box = wd.Region.box((0, 0, 0), (0.1, 0.1, 0.1))
    with pytest.raises(ValueError, match="exactly one of"):
        scene.add_factory(box, mat, wd.Fixed(0.01), stop=1.0)
    with pytest.raises(ValueError, match="exactly one of"):
        scene.add_factory(box, mat, wd.Fixed(0.01), particles_per_second=1.0, kg_per_second=1.0, stop=1.0)
    with pytest.raises(ValueError, match="particles_per_second must be > 0"):
        scene.add_factory(box, mat, wd.Fixed(0.01), particles_per_second=-5.0, stop=1.0)
    with pytest.raises(ValueError, match="region is too small"):
        scene.add_factory(box, mat, wd.Fixed(0.06), particles_per_second=5.0, stop=1.0)
    with pytest.raises(ValueError, match="needs stop"):
        scene.add_factory(box, mat, wd.Fixed(0.01), particles_per_second=5.0)
    with pytest.raises(ValueError, match="stop must exceed start"):
        scene.add_factory(box, mat, wd.Fixed(0.01), particles_per_second=5.0, start=1.0, stop=0.5)
    with pytest.raises(ValueError, match="sizes must be a size distribution"):
        scene.add_factory(box, mat, 0.01, particles_per_second=5.0, stop=1.0)
    with pytest.raises(ValueError, match="region must be a warpdem.Region"):
        scene.add_factory(((0, 0, 0), (1, 1, 1)), mat, wd.Fixed(0.01), particles_per_second=5.0, stop=1.0)
    with pytest.raises(ValueError, match="Normal.low"):
        wd.Normal(0.01, 0.01)
    with pytest.raises(ValueError, match="Uniform.high"):
        wd.Uniform(0.02, 0.01)
    with pytest.raises(ValueError, match="Discrete.fractions"):
        wd.Discrete([0.01, 0.02], [1.0, -1.0])
    with pytest.raises(ValueError, match="Discrete.by"):
        wd.Discrete([0.01], [1.0], by="volume")
    with pytest.raises(ValueError, match="set_domain.upper"):
        scene.set_domain((0, 0, 0), (1, -1, 1))
    with pytest.raises(ValueError, match="add_sink.upper"):
        scene.add_sink((0, 0, 0), (0, 1, 1))
    with pytest.raises(ValueError, match="Region.box.upper"):
        wd.Region.box((0, 0, 0), (0, 1, 1))


def test_free_slots_and_near_particles_match_a_host_reference(device):
    """The device queries of an insertion give what reading every slot would: the free slots in
    ascending order (all slots, or a clump factory's reserved list) and the live particles near
    a region."""
    import warp as wp

    from warpdem.factory import FreeSlots

    rng = np.random.default_rng(2)
    n = 3000
    active = (rng.uniform(size=n) < 0.6).astype(np.int32)
    sphere_body = np.where(rng.uniform(size=n) < 0.2, rng.integers(0, 50, n), -1).astype(np.int32)
    d_active = wp.array(active, dtype=wp.int32, device=device)
    d_body = wp.array(sphere_body, dtype=wp.int32, device=device)
    none = wp.zeros(0, dtype=wp.int32, device=device)
    free = FreeSlots(d_active, d_body, none)
    taken = [free.pop() for _ in range(700)]  # crosses batch boundaries
    assert taken == np.flatnonzero((active == 0) & (sphere_body < 0))[:700].tolist()
    rest = []
    while free:
        rest.append(free.pop())
    assert taken + rest == np.flatnonzero((active == 0) & (sphere_body < 0)).tolist()
    reserved = np.array([5, 17, 18, 400, 2999, 1200], dtype=np.int32)
    listed = FreeSlots(d_active, none, wp.array(reserved, dtype=wp.int32, device=device))
    order = []
    while listed:
        order.append(listed.pop())
    assert order == [int(b) for b in reserved if active[b] == 0]

    # near particles: the settled box of a factory scene, against numpy over every slot
    mat = soft_rock()
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    k = np.arange(512)
    lattice = np.stack([k % 8, (k // 8) % 8, k // 64], axis=1) * 0.045 - 0.16
    scene.add_spheres(lattice + rng.uniform(-0.002, 0.002, lattice.shape), rng.uniform(0.005, 0.02, len(k)), mat)
    scene.add_factory(wd.Region.box((-0.1, -0.1, -0.1), (0.1, 0.1, 0.1)), mat, wd.Fixed(0.01),
                      particles_per_second=10.0, stop=1.0, seed=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = wd.Simulation(scene, device=device, expected_impact_speed=1.0)
    center, reach = np.array([0.02, -0.01, 0.0]), 0.15
    x_near, r_near = sim.factories._near_particles(center, reach)
    x = sim.state.positions.numpy().astype(np.float64)
    r = sim.model.particle_radius.numpy().astype(np.float64)
    near = (sim.model.particle_active.numpy() != 0) & (np.linalg.norm(x - center, axis=1) < reach + r)
    assert 20 < near.sum() < 400
    key = np.lexsort(x_near.T)
    ref = np.lexsort(x[near].T)
    assert np.array_equal(x_near[key], x[near][ref]) and np.array_equal(r_near[key], r[near][ref])


def test_insertion_reads_back_what_it_inserts_not_every_slot(device, monkeypatch):
    """A factory with 20,000 slots inserting a few particles per event copies no per-slot array
    to the host."""
    import warp as wp

    mat = soft_rock()
    scene = wd.Scene()
    scene.add_factory(wd.Region.box((-0.15, -0.15, 0.0), (0.15, 0.15, 0.1)), mat, wd.Fixed(0.01),
                      particles_per_second=200.0, stop=1.0, seed=7, capacity=20000)
    sim = wd.Simulation(scene, device=device, expected_impact_speed=3.0)
    sim.run(0.2)
    largest = []
    original = wp.array.numpy

    def recording(self):
        largest.append(int(np.prod(self.shape)))
        return original(self)

    before = int(sim.active().sum())
    monkeypatch.setattr(wp.array, "numpy", recording)
    sim.factories.insert_due(sim.factories.next_time())
    monkeypatch.undo()
    assert int(sim.active().sum()) > before  # it did insert
    assert largest and max(largest) < 1000


def test_particles_keep_persistent_ids_through_removal_slot_reuse_and_restart(tmp_path):
    """Ids follow particles (not slots), are never reused when a sink frees a slot, and a
    checkpoint restart continues the numbering."""
    from warpdem.checkpoint import load_checkpoint, save_checkpoint

    def build():
        mat = soft_rock()
        scene = wd.Scene()
        scene.add_sphere((2.0, 0.0, 0.5), 0.01, mat)  # a scene particle: id 0 (it falls out of the domain)
        scene.add_factory(wd.Region.box((-0.15, -0.15, 0.0), (0.15, 0.15, 0.1)), mat, wd.Fixed(0.01),
                          particles_per_second=200.0, stop=3.0, seed=7, capacity=60)
        scene.add_sink((-1.0, -1.0, -1.0), (1.0, 1.0, -0.3), name="bin")
        scene.set_domain((-3.0, -3.0, -3.0), (3.0, 3.0, 3.0))
        return wd.Simulation(scene, device="cpu", expected_impact_speed=3.0)

    sim = build()
    seen = {}  # id -> slot
    for _ in range(12):
        sim.run(0.1)
        ids = sim.particle_ids()
        live = np.flatnonzero(ids >= 0)
        assert len(set(ids[live])) == len(live)
        for slot in live:
            assert seen.setdefault(int(ids[slot]), int(slot)) == slot  # an id never moves to another slot
    assert seen[0] == 0
    inserted = sim.factories.factories[0].inserted
    assert sim.removed()["bin"][0] > 0  # slots were freed and refilled
    assert len(seen) == inserted + 1 > 60  # more ids than slots: none reused
    path = str(tmp_path / "ids.ckpt.h5")
    save_checkpoint(sim, path)
    sim.run(0.2)
    restarted = build()
    load_checkpoint(restarted, path)
    restarted.run(0.2)
    assert np.array_equal(restarted.particle_ids(), sim.particle_ids())
