"""Neighbour search against brute force; time-step checks; bad input; feature selection."""

import math
import warnings

import numpy as np
import pytest
import warp as wp

import warpdem as wd
import warpdem.solver
from warpdem.kernels.alarms import ALARM_COUNT
from warpdem.solver import NeighborSearch


def rock(**kw):
    values = dict(density=2500.0, shear_modulus=1.0e8, poisson_ratio=0.25)
    values.update(kw)
    return wd.Material(**values)


def polydisperse_scene(rng, count=300, ratio=6.0, r_min=0.002):
    scene = wd.Scene()
    radii = r_min * np.exp(rng.uniform(0.0, math.log(ratio), count))
    radii[0], radii[1] = r_min, r_min * ratio  # the extremes are present
    centers = rng.uniform(0.0, 0.08, (count, 3))
    scene.add_spheres(centers, radii, rock())
    return scene, centers, radii


def brute_force_pairs(centers, radii, skin=0.0):
    d = np.linalg.norm(centers[:, None, :] - centers[None, :, :], axis=2)
    reach = radii[:, None] + radii[None, :] + skin
    i, j = np.nonzero((d < reach) & ~np.eye(len(radii), dtype=bool))
    return set(zip(i.tolist(), j.tolist()))


@pytest.mark.parametrize("cell_in_r_min", [0.7, 2.0, 5.0, 12.0, 20.5, 40.5])
def test_neighbor_search_matches_brute_force(device, cell_in_r_min):
    """Exactly the pairs an O(N^2) check finds, for a 6:1 size ratio and any cell size."""
    rng = np.random.default_rng(11)
    scene, centers, radii = polydisperse_scene(rng)
    model, state = scene.finalize(device=device)
    search = NeighborSearch(model, cell_size=cell_in_r_min * model.min_radius, capacity=64)
    alarms = wp.zeros(ALARM_COUNT, dtype=wp.int32, device=device)
    search.update(state, alarms)
    assert alarms.numpy()[3] == 0
    rows, counts = search.neighbors.numpy(), search.row_counts()
    found = {(i, int(rows[i, k])) for i in range(len(radii)) for k in range(counts[i])}
    # positions went through float32: compare with the same rounding
    expected = brute_force_pairs(centers.astype(np.float32).astype(np.float64),
                                 radii.astype(np.float32).astype(np.float64))
    assert len(expected) > 100
    assert found == expected


def test_neighbor_skin_rows_keep_every_contact(device):
    """With a skin, rows are rebuilt rarely, yet every touching pair is in them at every step."""
    rng = np.random.default_rng(4)
    mat = rock(restitution=0.5, static_friction=0.5)
    scene = wd.Scene()
    scene.add_box((0.0, 0.0, 0.0), (0.06, 0.06, 0.5), mat)
    k = np.arange(120)
    centers = np.stack([k % 5, (k // 5) % 5, k // 25], axis=1) * 0.0105 + 0.008
    radii = rng.uniform(0.004, 0.005, len(k))
    scene.add_spheres(centers + rng.uniform(-5e-4, 5e-4, centers.shape), radii, mat)
    sim = wd.Simulation(scene, rayleigh_fraction=0.2, device=device, neighbor_skin=0.4)
    r = sim.model.host["radius"]
    touching_seen = 0
    for _ in range(200):
        sim.step(25)
        x = sim.positions()
        rows, counts = sim.solver.search.neighbors.numpy(), sim.solver.search.row_counts()
        listed = {(i, int(rows[i, c])) for i in range(len(r)) for c in range(counts[i])}
        touching = brute_force_pairs(x, r)
        touching_seen += len(touching)
        assert touching <= listed
    assert touching_seen > 5_000
    assert 2 <= sim.solver.search.rebuild_count < sim.step_count / 5


def test_neighbor_overflow_is_reported_with_the_size_needed():
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    centers = np.random.default_rng(0).uniform(0.0, 0.01, (40, 3))  # a clump of heavy overlaps
    scene.add_spheres(centers, 0.005, rock())
    with pytest.raises(wd.CapacityError, match="max_contacts_per_particle >= "):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            wd.Simulation(scene, device="cpu", max_contacts_per_particle=8, overlap_limit=1.0, neighbor_skin=0.0)


def test_neighbor_row_overflow_names_its_own_setting():
    """Neighbour rows can be sized apart from contact rows: a full neighbour row asks for
    max_neighbors_per_particle, with the count needed."""
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    # 3 x 3 x 3 lattice, slightly overlapping: the centre sphere has 6 neighbours, all in contact
    centers = np.stack(np.meshgrid(*[np.arange(3) * 0.0099] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    scene.add_spheres(centers, 0.005, rock())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = wd.Simulation(scene, device="cpu", max_contacts_per_particle=6, max_neighbors_per_particle=6,
                            neighbor_skin=0.0)
        assert sim.contacts_history.capacity == 6 and sim.solver.search.neighbors.shape[1] == 6
    with pytest.raises(wd.CapacityError, match=r"neighbour rows hold 5: pass max_neighbors_per_particle >= 6"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            wd.Simulation(scene, device="cpu", max_contacts_per_particle=4, max_neighbors_per_particle=5,
                          neighbor_skin=0.0)
    with pytest.raises(wd.CapacityError, match=r"6 contacts \(particles and planes\) but contact rows hold 4: pass max_contacts_per_particle >= 6"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            wd.Simulation(scene, device="cpu", max_contacts_per_particle=4, max_neighbors_per_particle=6,
                          neighbor_skin=0.0)


def test_plane_contacts_share_the_contact_rows():
    """Plane contacts follow the particle contacts in the same row, plane p listed as partner
    particle_count + p, ascending: a sphere in a box corner touching another sphere holds one
    particle and three plane entries; rows of 3 ask for max_contacts_per_particle >= 4."""
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    planes = scene.add_box((0.0, 0.0, 0.0), (0.1, 0.1, 0.1), rock())
    scene.add_spheres([(0.0049, 0.0049, 0.0049), (0.0148, 0.0049, 0.0049)], 0.005, rock())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = wd.Simulation(scene, device="cpu")
        sim.step(2)
    h = sim.contacts_history
    assert h.other.shape == (2, 8) and not hasattr(h, "plane_spring")
    assert h.count.numpy()[0] == 4
    row = h.other.numpy()[0, :4]
    assert list(row) == [1] + [2 + p for p in (planes[0], planes[2], planes[4])]  # the lower x, y, z planes
    assert np.all(np.linalg.norm(h.spring.numpy()[0, :4], axis=1) > 0.0)  # each entry carries its history
    report = sim.contacts()
    assert sorted(report.kind[report.first == 0]) == ["particle", "plane", "plane", "plane"]
    assert sorted(report.second[(report.first == 0) & (report.kind == "plane")]) == sorted(row[1:] - 2)
    with pytest.raises(wd.CapacityError, match=r"4 contacts \(particles and planes\) but contact rows hold 3: "
                                               r"pass max_contacts_per_particle >= 4"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            wd.Simulation(scene, device="cpu", max_contacts_per_particle=3).step(2)


def test_default_rows_of_equal_spheres():
    """Equal spheres: contact rows of 8 (a dense packing holds about 6 contacts a sphere; the rows
    grow where one needs more, see test_rows.py); neighbour rows as many without a skin (the
    neighbours are then the contacts), 8 + skin_margin(8) = 16 with one (rows.DEFAULT_SKIN_NEIGHBOR_COLUMNS),
    the default skin of 0.4 R_min included, more for a skin above 0.4 R_min (rows.skin_volume_factor)."""
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    scene.add_spheres([(0.0, 0.0, 0.0), (0.02, 0.0, 0.0)], 0.005, rock())
    sim = wd.Simulation(scene, device="cpu", neighbor_skin=0.0)
    assert sim.contacts_history.capacity == 8 and sim.solver.search.neighbors.shape[1] == 8
    sim = wd.Simulation(scene, device="cpu")
    assert sim.solver.search.skin == pytest.approx(0.4 * 0.005)
    assert sim.contacts_history.capacity == 8 and sim.solver.search.neighbors.shape[1] == 16
    sim = wd.Simulation(scene, device="cpu", neighbor_skin=0.2)
    assert sim.contacts_history.capacity == 8 and sim.solver.search.neighbors.shape[1] == 16
    # a larger skin reaches more neighbours: 8 x ((2 + 1.2) / 2.4)^3 = 18.96, so 19 + max(8, 9)
    sim = wd.Simulation(scene, device="cpu", neighbor_skin=1.2)
    assert sim.contacts_history.capacity == 8 and sim.solver.search.neighbors.shape[1] == 19 + 9


def test_rayleigh_time_step_formula():
    """T_R = pi R sqrt(rho/G) / (0.1631 nu + 0.8766)."""
    t = wd.rayleigh_time_step(radius=0.005, density=2500.0, shear_modulus=1.0e8, poisson_ratio=0.25)
    assert t == pytest.approx(math.pi * 0.005 * math.sqrt(2500.0 / 1.0e8) / (0.1631 * 0.25 + 0.8766), rel=1e-12)
    scene = wd.Scene()
    scene.add_spheres([[0, 0, 0], [0.1, 0, 0]], [0.005, 0.003], rock())
    sim = wd.Simulation(scene, rayleigh_fraction=0.25, device="cpu")
    smallest = wd.rayleigh_time_step(0.003, 2500.0, 1.0e8, 0.25)
    assert sim.rayleigh_time == pytest.approx(smallest, rel=1e-12)
    assert sim.dt == pytest.approx(0.25 * smallest, rel=1e-12)
    assert sim.rayleigh_percent == pytest.approx(25.0)


def test_time_step_warnings_give_numbers():
    scene = wd.Scene()
    scene.add_plane((0, 0, 0), (0, 0, 1), rock())
    scene.add_sphere((0, 0, 1.0), 0.005, rock())
    with pytest.warns(UserWarning, match=r"75 % of the Rayleigh time"):
        wd.Simulation(scene, rayleigh_fraction=0.75, device="cpu")
    # a stiff, fast impact: too few steps per contact
    steel = wd.Material(density=7800.0, youngs_modulus=2.0e11, poisson_ratio=0.3)
    fast = wd.Scene()
    fast.add_plane((0, 0, 0), (0, 0, 1), steel)
    fast.add_sphere((0, 0, 0.01), 0.005, steel, velocity=(0, 0, -50.0))
    with pytest.warns(UserWarning, match=r"steps per contact at the expected impact speed"):
        wd.Simulation(fast, rayleigh_fraction=0.3, device="cpu")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        wd.Simulation(scene, rayleigh_fraction=0.2, device="cpu")


@pytest.mark.parametrize("make, field", [
    (lambda: rock(shear_modulus=-1.0), "Material.shear_modulus"),
    (lambda: wd.Material(density=2500.0, youngs_modulus=-5.0, poisson_ratio=0.3), "Material.youngs_modulus"),
    (lambda: rock(poisson_ratio=0.5), "Material.poisson_ratio"),
    (lambda: rock(poisson_ratio=-1.0), "Material.poisson_ratio"),
    (lambda: rock(restitution=0.0), "Material.restitution"),
    (lambda: rock(restitution=1.2), "Material.restitution"),
    (lambda: rock(density=0.0), "Material.density"),
    (lambda: rock(static_friction=-0.1), "Material.static_friction"),
    (lambda: wd.Material(density=2500.0, poisson_ratio=0.3), "youngs_modulus or shear_modulus"),
    (lambda: wd.Scene().add_sphere((0, 0, 0), 0.0, rock()), "radius"),
    (lambda: wd.Scene().add_spheres([[0, 0, 0], [1, 0, 0]], [0.1, -0.2], rock()), r"radii\[1\]"),
    (lambda: wd.Scene().add_sphere((0, 0, float("nan")), 0.1, rock()), "center"),
    (lambda: wd.Scene().add_plane((0, 0, 0), (0, 0, 0), rock()), "normal"),
    (lambda: wd.rayleigh_time_step(-1.0, 2500.0, 1e8, 0.25), "radius"),
    (lambda: wd.LinearSpringDashpot(normal_stiffness=0.0), "normal_stiffness"),
])
def test_bad_input_names_the_field(make, field):
    with pytest.raises(ValueError, match=field):
        make()


@pytest.mark.parametrize("settings, field", [
    (dict(dt=0.0), "dt"), (dict(dt=-1e-6), "dt"), (dict(rayleigh_fraction=0.0), "rayleigh_fraction"),
    (dict(rayleigh_fraction=1.5), "rayleigh_fraction"), (dict(grid_cell=0.0), "grid_cell"),
    (dict(contact_model="hooke"), "contact_model"), (dict(max_contacts_per_particle=0), "max_contacts_per_particle"),
    (dict(max_neighbors_per_particle=0), "max_neighbors_per_particle"),
    (dict(max_contacts_per_particle=8, max_neighbors_per_particle=6), "max_neighbors_per_particle"),
])
def test_bad_simulation_settings_name_the_field(settings, field):
    scene = wd.Scene()
    scene.add_sphere((0, 0, 0), 0.01, rock())
    with pytest.raises(ValueError, match=field):
        wd.Simulation(scene, device="cpu", **settings)


def test_empty_scene_is_refused():
    with pytest.raises(ValueError, match="no particles"):
        wd.Simulation(wd.Scene(), device="cpu")


def test_only_the_effects_a_scene_uses_are_compiled(monkeypatch):
    """No rolling friction, no planes: the kernel specialisation leaves both out. No mesh walls
    or clumps either: the contact kernel books the losses itself, so no loss-term array is held
    (on the full rows of CUDA; the CPU's half pairs keep the reactions' terms there)."""
    scene = wd.Scene(gravity=(0, 0, 0))
    scene.add_sphere((0, 0, 0), 0.01, rock(rolling_friction=0.0))
    sim = wd.Simulation(scene, device="cpu")
    assert sim.model.features == wd.model.Features(rolling_friction=False, planes=False)
    from warpdem.kernels.contacts import make_contact_kernel
    from warpdem.kernels.normal import hertz_mindlin_normal

    assert sim.solver.half_pairs == wd.solver.HALF_PAIRS_ON_CPU  # the CPU (unless it makes CUDA's choices)
    assert sim.solver._contact_kernel is make_contact_kernel(
        hertz_mindlin_normal, rolling=False, planes=False, track_energy=True, report=False,
        capacity=sim.contacts_history.capacity, book_losses=True, half_pairs=wd.solver.HALF_PAIRS_ON_CPU,
        one_particle_material=True, one_particle_radius=True, one_particle_kind=True,
        quad_rows=sim.solver.search.neighbors.shape[1] % 4 == 0)
    assert sim.solver.search.neighbors.shape[1] == 16  # the default rows: read four entries a load
    assert sim.solver.books_in_contact_kernel and sim.solver._losses.shape == ((1,) if sim.solver.half_pairs else (0,))
    monkeypatch.setattr(warpdem.solver, "HALF_PAIRS_ON_CPU", False)
    sim = wd.Simulation(scene, device="cpu")
    assert sim.solver._contact_kernel is make_contact_kernel(
        hertz_mindlin_normal, rolling=False, planes=False, track_energy=True, report=False,
        capacity=sim.contacts_history.capacity, book_losses=True, one_particle_material=True, one_particle_radius=True,
        one_particle_kind=True, quad_rows=True)
    assert sim.solver.books_in_contact_kernel and sim.solver._losses.shape == (0,)
    rolling = wd.Scene()
    rolling.add_plane((0, 0, 0), (0, 0, 1), rock(rolling_friction=0.1))
    rolling.add_sphere((0, 0, 0.02), 0.01, rock(rolling_friction=0.1))
    assert wd.Simulation(rolling, device="cpu").model.features == wd.model.Features(rolling_friction=True, planes=True)


def test_unstable_run_names_particle_and_cause():
    """A step far too large for the stiffness blows up; the watchdog says who, where and why."""
    steel = wd.Material(density=7800.0, youngs_modulus=2.0e11, poisson_ratio=0.3)
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    scene.add_sphere((0.0, 0.0, 0.0), 0.005, steel, velocity=(50.0, 0.0, 0.0))
    scene.add_sphere((0.0105, 0.0, 0.0), 0.005, steel, velocity=(-50.0, 0.0, 0.0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = wd.Simulation(scene, dt=1.0e-4, device="cpu")
    with pytest.raises(wd.SimulationUnstableError, match=r"particle \d at \(.*\) m (overlaps|moves at) .* Rayleigh"):
        sim.step(20)


def test_contact_kernel_cuda_options_are_checked_and_keyed():
    """The contact kernel's CUDA code-generation options (a register cap, shared-memory spills):
    an unknown option or a cap outside [16, 255] is refused by name; the same options in any
    order give the same cached kernel, other options another."""
    from warpdem.kernels.contacts import make_contact_kernel
    from warpdem.kernels.normal import hertz_mindlin_normal

    def build(options):
        return make_contact_kernel(hertz_mindlin_normal, rolling=False, planes=False, track_energy=False,
                                   report=False, capacity=8, cuda_options=options)

    with pytest.raises(ValueError, match="unknown.*max_regs"):
        build((("max_regs", 64),))
    with pytest.raises(ValueError, match=r"cuda_max_registers must be in \[16, 255\], got 300"):
        build((("cuda_max_registers", 300),))
    spills = build((("enable_cuda_smem_spilling", True), ("launch_bounds", 256)))
    assert spills is build((("launch_bounds", 256), ("enable_cuda_smem_spilling", True)))
    assert build((("cuda_max_registers", 128),)) is not build(()) is not spills
