"""Scenes whose particles all have one material: the contact kernel takes that material's pair
constants as an argument (``one_particle_material``) instead of loading the partner's material and
the pair table for each contact. The constants are the table's, so the steps are the same to the bit
as the table kernel's, in both row layouts; a scene with a second particle material (placed, or only
a factory's) keeps the table."""

import warnings

import numpy as np
import pytest

import warpdem as wd
import warpdem.solver as solver_module
from blocks import compressed_block

R = 0.005  # [m]


def rock(**kw):
    values = dict(density=2500.0, shear_modulus=1.0e8, poisson_ratio=0.25, restitution=0.5, static_friction=0.5,
                  rolling_friction=0.05)
    values.update(kw)
    return wd.Material(**values)


def pile(device, rolling_model="constant"):
    """A jittered, compressed block of 125 spheres in a box whose walls are steel: every particle pair
    rock on rock, every plane contact rock on steel."""
    stone, steel = rock(), rock(density=7800.0, shear_modulus=8.0e10, restitution=0.6, static_friction=0.3,
                                rolling_friction=0.02)
    centers, low, high = compressed_block(5, 5, R, 4, height=5 * 4 * R)
    scene = wd.Scene()
    scene.add_box(low, high, steel)
    scene.add_spheres(centers, R, stone)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return wd.Simulation(scene, contact_model=wd.HertzMindlin(rolling_model=rolling_model), rayleigh_fraction=0.2,
                             device=device, neighbor_skin=0.4, max_contacts_per_particle=8)


@pytest.mark.parametrize("half_pairs", [True, False], ids=["half rows", "full rows"])
@pytest.mark.parametrize("rolling_model", ["constant", "epsd"])
def test_one_material_constants_step_as_the_table(device, monkeypatch, half_pairs, rolling_model):
    if device != "cpu" and half_pairs:
        pytest.skip("half rows are the CPU's")
    monkeypatch.setattr(solver_module, "HALF_PAIRS_ON_CPU", half_pairs)
    runs = []
    for specialised in (True, False):
        if not specialised:
            monkeypatch.setattr(solver_module, "one_particle_material", lambda model: None)
        sim = pile(device, rolling_model)
        assert (sim.solver._particle_pair is not None) == specialised
        sim.step(150)
        runs.append(sim)
    one, table = runs
    assert table.contacts_history.count.numpy().sum() > 25, "too few contacts to compare"
    for name in ("positions", "velocities", "angular_velocities", "forces", "torques"):
        np.testing.assert_array_equal(getattr(one.state, name).numpy(), getattr(table.state, name).numpy(), err_msg=name)
    np.testing.assert_array_equal(one.contacts_history.spring.numpy(), table.contacts_history.spring.numpy())


def test_a_second_particle_material_keeps_the_table():
    """A second material among the placed spheres, or only in a factory's slots: no specialisation.
    One particle material with walls of another: specialised, with the particles' own constants."""
    scene = wd.Scene()
    scene.add_plane((0, 0, 0), (0, 0, 1), rock(shear_modulus=5e9))
    scene.add_sphere((0, 0, 0.02), R, rock())
    sim = wd.Simulation(scene, device="cpu")
    pair = sim.solver._particle_pair
    table = sim.model.pair_properties_host[int(sim.model.host["material"][0])][int(sim.model.host["material"][0])]
    assert pair is not None and pair.shear_modulus_eff == pytest.approx(table["shear_modulus_eff"], rel=1e-7)
    scene.add_sphere((0.05, 0, 0.02), R, rock(density=3000.0))
    assert wd.Simulation(scene, device="cpu").solver._particle_pair is None
    fed = wd.Scene()
    fed.add_plane((0, 0, 0), (0, 0, 1), rock())
    fed.add_sphere((0, 0, 0.02), R, rock())
    fed.add_factory(wd.Region.box((-0.02, -0.02, 0.05), (0.02, 0.02, 0.08)), rock(density=3000.0), wd.Fixed(R),
                    particles_per_second=100.0, stop=0.05)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert wd.Simulation(fed, device="cpu").solver._particle_pair is None



@pytest.mark.parametrize("half_pairs", [True, False], ids=["half rows", "full rows"])
@pytest.mark.parametrize("rolling_model", ["constant", "epsd"])
@pytest.mark.parametrize("switch", ["ONE_RADIUS_ARGUMENT", "ONE_KIND_ARGUMENTS"])
def test_one_radius_and_kind_step_as_the_loaded_values(device, monkeypatch, half_pairs, rolling_model, switch):
    """Every particle slot of one radius: the contact kernels take it as an argument (no partner's
    radius loaded), and with one material and no factories also its mass and 1/I (the pair
    quantities once a thread); both step as the kernels that load them, to the bit (on CUDA too:
    the contact arithmetic is the same code)."""
    if device != "cpu" and half_pairs:
        pytest.skip("half rows are the CPU's")
    monkeypatch.setattr(solver_module, "HALF_PAIRS_ON_CPU", half_pairs)
    runs = []
    for argument in (True, False):
        monkeypatch.setattr(solver_module, switch, argument)
        sim = pile(device, rolling_model)
        assert sim.solver._particle_radius == (pytest.approx(R, rel=1e-7) if argument or switch != "ONE_RADIUS_ARGUMENT"
                                               else None)
        assert (sim.solver._particle_kind is not None) == argument  # (one kind needs the one radius)
        sim.step(150)
        runs.append(sim)
    one, loaded = runs
    assert loaded.contacts_history.count.numpy().sum() > 25, "too few contacts to compare"
    for name in ("positions", "velocities", "angular_velocities", "forces", "torques"):
        np.testing.assert_array_equal(getattr(one.state, name).numpy(), getattr(loaded.state, name).numpy(),
                                      err_msg=name)
    np.testing.assert_array_equal(one.contacts_history.spring.numpy(), loaded.contacts_history.spring.numpy())


def test_several_radii_or_clumps_load_the_radii():
    """A second radius (placed, or a factory's size range) or any clump: no radius argument. A
    factory of the placed spheres' one size keeps it, and the one kind's mass and 1/I: the particles
    it inserts have the placed sphere's radius, mass and inverses to the bit (host copies too)."""
    def simulation(scene):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return wd.Simulation(scene, device="cpu")

    stone = rock()  # the particles' one material

    def base():
        scene = wd.Scene()
        scene.add_plane((0, 0, 0), (0, 0, 1), rock())
        scene.add_sphere((0, 0, 0.02), R, stone)
        return scene

    assert simulation(base()).solver._particle_radius == pytest.approx(R, rel=1e-7)
    two = base()
    two.add_sphere((0.05, 0, 0.02), 1.5 * R, rock())
    assert simulation(two).solver._particle_radius is None
    ranged = base()
    ranged.add_factory(wd.Region.box((-0.02, -0.02, 0.05), (0.02, 0.02, 0.08)), rock(), wd.Uniform(0.8 * R, R),
                       particles_per_second=100.0, stop=0.05)
    assert simulation(ranged).solver._particle_radius is None
    clumped = base()
    clumped.add_clump(wd.shapes.rock3(R), (0.1, 0.0, 0.03), rock())
    assert simulation(clumped).solver._particle_radius is None
    fed = base()
    fed.add_factory(wd.Region.box((-0.02, -0.02, 0.05), (0.02, 0.02, 0.08)), stone, wd.Fixed(R),
                    particles_per_second=2000.0, stop=0.05)
    sim = simulation(fed)
    assert sim.solver._particle_radius == pytest.approx(R, rel=1e-7)
    assert sim.solver._particle_kind is not None  # the factory inserts the placed sphere's values
    assert simulation(base()).solver._particle_kind is not None
    assert simulation(two).solver._particle_kind is None
    assert simulation(ranged).solver._particle_kind is None
    sim.run(0.02)
    active = sim.model.particle_active.numpy() != 0
    assert active.sum() > 5
    np.testing.assert_array_equal(sim.model.particle_radius.numpy()[active], np.float32(sim.solver._particle_radius))
    # inserted spheres hold the placed sphere's (slot 0) m, 1/m and 1/I to the bit, and the host copies agree
    for name in ("particle_mass", "particle_inv_mass", "particle_inv_inertia"):
        values = getattr(sim.model, name).numpy()
        np.testing.assert_array_equal(values[active], values[0], err_msg=name)
    for name in ("radius", "mass", "inertia"):
        np.testing.assert_array_equal(sim.model.host[name][active], sim.model.host[name][0], err_msg=name)
