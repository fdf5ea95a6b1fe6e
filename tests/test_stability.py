"""Hard cases (issue 6): each test states what "stable" means and measures it.

The figures each test measures are printed as ``stability.<case>.<metric> value`` lines (run
with ``-s`` to see them); docs/stability.md lists them. CPU only, small scenes.
"""

import math
import os
import warnings

import numpy as np
import pytest

import warpdem as wd

STEEL = dict(density=7800.0, youngs_modulus=200.0e9, poisson_ratio=0.3)
ROCK = dict(density=2500.0, shear_modulus=1.0e8, poisson_ratio=0.25)


def report(case, metric, value):
    """Print a measured figure; also append it to $WARPDEM_STABILITY_REPORT if set (xdist hides prints)."""
    line = f"stability.{case}.{metric} {value:.4g}"
    print(line)
    path = os.environ.get("WARPDEM_STABILITY_REPORT")
    if path:
        with open(path, "a") as f:
            f.write(line + "\n")


def column(material, *, nx, ny, layers, radius, gap=0.05, seed=0, jitter=0.025, height=None):
    """Spheres on a lattice of pitch 2 R (1 + gap), jittered sideways by up to ``jitter`` R
    (jitter <= gap: nothing starts overlapping), in a box of planes with a far lid."""
    assert jitter <= gap
    rng = np.random.default_rng(seed)
    scene = wd.Scene()
    d = 2.0 * radius * (1.0 + gap)
    scene.add_box((0.0, 0.0, 0.0), (nx * d, ny * d, height or 10.0 * layers * d), material)
    k, i, j = np.meshgrid(np.arange(layers), np.arange(nx), np.arange(ny), indexing="ij")
    centers = np.stack([(i + 0.5) * d, (j + 0.5) * d, (k + 0.5) * d], axis=-1).reshape(-1, 3)
    centers[:, :2] += rng.uniform(-1.0, 1.0, (len(centers), 2)) * jitter * radius
    scene.add_spheres(centers, radius, material)
    return scene


def mechanical(e):
    return e.kinetic + e.potential + e.elastic


def settle(sim, duration, chunk_steps=500):
    """Run ``duration`` [s]; return (peak overlap / R_min over the run, max mechanical energy seen)."""
    r_min = sim.model.min_radius
    peak, e_max = 0.0, -math.inf
    steps = int(round(duration / sim.dt))
    while steps > 0:
        n = min(chunk_steps, steps)
        sim.step(n)
        steps -= n
        c = sim.contacts()
        peak = max(peak, float(c.overlap.max(initial=0.0)) / r_min)
        e_max = max(e_max, mechanical(sim.energy()))
    return peak, e_max


# -- stiff steel ---------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("fraction, restitution", [(0.2, 0.5), (0.4, 0.5), (0.75, 0.5), (0.4, 0.01), (0.75, 0.01)])
def test_steel_pile_is_stable(fraction, restitution):
    """E = 200 GPa, a dense 3x3x6 pile falling 5 % of a diameter and settling, at 20/40/75 % of
    Rayleigh (75 % is the seed's step). Stable: no watchdog stop, peak overlap < 1 % of R, the
    mechanical energy never exceeds its start, and the energy balance closes within 2 % of the
    released energy, heavily damped (e = 0.01) too (measured: 1.3 % at 75 %, e = 0.5; before the
    losses were booked with the step's final velocities e = 0.01 was off by 3-6x)."""
    steel = wd.Material(**STEEL, restitution=restitution, static_friction=0.5)
    scene = column(steel, nx=3, ny=3, layers=6, radius=0.005)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # 75 % is above the 40 % advice
        sim = wd.Simulation(scene, rayleigh_fraction=fraction, device="cpu")
    e0 = sim.energy()
    peak, e_max = settle(sim, 0.03)
    e1 = sim.energy()
    released = e0.potential - e1.potential
    case = f"steel_{int(fraction * 100)}pct_e{restitution:g}"
    report(case, "peak_overlap_over_R", peak)
    report(case, "mechanical_gain_over_released", (e_max - mechanical(e0)) / released)
    report(case, "balance_error_over_released", (e1.total - e0.total) / released)
    assert peak < 0.01
    assert e_max <= mechanical(e0) + 1e-4 * released
    assert abs(e1.total - e0.total) < 0.02 * released


def test_heavily_damped_steel_was_unstable_without_the_dashpot_cap():
    """The cap (kernels/normal.py limit_damping) is what keeps restitution 0.01 stable: it binds
    on stiff steel at 40 % of Rayleigh (c_t dt / m_t > 1), so removing it would not be a no-op."""
    steel = wd.Material(**STEEL, restitution=0.01, static_friction=0.5)
    scene = column(steel, nx=1, ny=1, layers=2, radius=0.005)
    sim = wd.Simulation(scene, rayleigh_fraction=0.4, device="cpu")
    from warpdem.contact_models import HertzMindlin

    props = sim.model.pair_properties_host[0][0]
    r, m = 0.005, float(sim.model.host["mass"][0])
    delta = wd.hertz_peak_overlap(r / 2, m / 2, props["youngs_modulus_eff"], 1.0)
    s_t = 8.0 * props["shear_modulus_eff"] * math.sqrt(r / 2 * delta)
    c_t = 1.8257418583505538 * props["damping"] * math.sqrt(s_t * m / 2)
    m_t = 1.0 / (2.0 / m + 2.0 * r * r / (0.4 * m * r * r))
    assert isinstance(sim.model.contact_model, HertzMindlin)
    assert c_t * sim.dt / m_t > 2.0  # an uncapped explicit dashpot amplifies here


# -- deep pile at rest ---------------------------------------------------------------------
@pytest.mark.slow
def test_deep_pile_comes_to_rest_and_holds():
    """30 layers x 4 rock spheres (R = 5 mm, G = 1e8 Pa, e = 0.3, mu = 0.5, no rolling
    resistance) in a narrow box at 20 % of Rayleigh: kinetic energy decays to < 1e-4 of the
    potential energy released, peak overlap < 1 % of R, and over a further 0.25 s hold the
    mechanical energy does not rise (< 1e-4 of the released energy).

    What still moves is a sphere held by two sticking contacts only (above and below): rotating
    about the line through those two points neither slides them nor, to first order, changes
    either overlap, so it is a mechanism of the model, restored by gravity at second order and
    damped by nothing when mu_r = 0 (a sphere rolling in a bowl without rolling resistance does
    the same in any DEM code). Measured: sphere 88 orbits 0.15 R about its rest place while
    spinning up to 10 rad/s about a near-vertical axis, period ~2.4 s. So when something moves
    more than 1e-3 R in the hold, the test follows it for 2.5 s more and asserts that this is
    that bounded, energy-conserving oscillation and not a creep or an instability: every sphere's
    distance from its rest place stays < 0.3 R, the pile's kinetic energy does not grow (peak of the second half
    <= 1.5x the first half's), and the pile's mechanical energy never exceeds its value at rest
    (+1e-4 of the released energy). With rolling resistance (mu_r = 0.05, EPSD) the same motion
    decays: docs/stability.md."""
    rock = wd.Material(**ROCK, restitution=0.3, static_friction=0.5)
    scene = column(rock, nx=2, ny=2, layers=30, radius=0.005, jitter=0.05)
    sim = wd.Simulation(scene, rayleigh_fraction=0.2, device="cpu")
    e0 = sim.energy()
    peak, _ = settle(sim, 0.4, chunk_steps=2000)
    e_rest = sim.energy()
    released = e0.potential - e_rest.potential
    x_rest = sim.positions()
    hold_peak, hold_e_max = settle(sim, 0.25, chunk_steps=2000)
    e_end = sim.energy()
    creep = float(np.abs(sim.positions() - x_rest).max()) / 0.005
    report("deep_pile", "kinetic_over_released", e_end.kinetic / released)
    report("deep_pile", "peak_overlap_over_R", max(peak, hold_peak))
    report("deep_pile", "creep_over_R", creep)
    report("deep_pile", "hold_mechanical_gain_over_released", (hold_e_max - mechanical(e_rest)) / released)
    report("deep_pile", "balance_error_over_released", (e_end.total - e0.total) / released)
    assert sim.positions()[:, 2].max() > 25 * 2 * 0.005  # still a 30-layer column
    assert e_end.kinetic < 1e-4 * released
    assert max(peak, hold_peak) < 0.01
    assert hold_e_max <= mechanical(e_rest) + 1e-4 * released
    assert abs(e_end.total - e0.total) < 0.05 * released
    if creep >= 1e-3:
        # what moves: a bounded, undamped rolling oscillation, or a creep / instability?
        kinetic, distance, e_max = [], [], -math.inf
        for _ in range(50):
            sim.step(int(round(0.05 / sim.dt)))
            e = sim.energy()
            kinetic.append(e.kinetic)
            distance.append(float(np.linalg.norm(sim.positions() - x_rest, axis=1).max()) / 0.005)
            e_max = max(e_max, mechanical(e))
        report("deep_pile", "oscillation_amplitude_over_R", max(distance))
        report("deep_pile", "oscillation_kinetic_growth", max(kinetic[25:]) / max(kinetic[:25]))
        assert max(distance) < 0.3, f"a sphere drifts {max(distance):.2g} R from its rest place"
        assert max(kinetic[25:]) <= 1.5 * max(kinetic[:25]), "the residual motion grows"
        assert e_max <= mechanical(e_rest) + 1e-4 * released


# -- wide size ratio -----------------------------------------------------------------------
@pytest.mark.slow
def test_size_ratio_ten_in_one_pile():
    """A 10 mm sphere dropped 2 mm onto a two-layer bed of 1 mm spheres (10:1) in a box: nothing
    leaves the box or pops out faster than 10x the impact speed (a small sphere squeezed out
    sideways from under the big one is legitimately faster than it), peak overlap stays < 5 % of
    the small radius, the mechanical energy never exceeds its start, and the energy balance closes
    within 2 % of the energy dissipated (it was 14x the released energy, as sliding loss, while
    the losses were booked with the end-of-step velocity estimate)."""
    rock = wd.Material(**ROCK, restitution=0.3, static_friction=0.5)
    scene = wd.Scene()
    r, big, width = 0.001, 0.01, 0.024
    scene.add_box((0.0, 0.0, 0.0), (width, width, 1.0), rock)
    d = 2.0 * r * 1.02
    n = int(width / d)
    i, j, k = np.meshgrid(np.arange(n), np.arange(n), np.arange(2), indexing="ij")
    bed = np.stack([(i + 0.5) * d, (j + 0.5) * d, r * 1.01 + k * d], axis=-1).reshape(-1, 3)
    scene.add_spheres(bed, r, rock)
    scene.add_sphere((0.012, 0.012, 2 * d + big + 0.002), big, rock)
    sim = wd.Simulation(scene, rayleigh_fraction=0.3, device="cpu")
    start = sim.energy()
    e0 = mechanical(start)
    impact = math.sqrt(2 * 9.81 * 0.002)
    peak, e_max, v_max = 0.0, -math.inf, 0.0
    for _ in range(24):
        sim.run(0.0025)
        peak = max(peak, float(sim.contacts().overlap.max(initial=0.0)) / r)
        e_max = max(e_max, mechanical(sim.energy()))
        v_max = max(v_max, float(np.linalg.norm(sim.velocities(), axis=1).max()))
    x = sim.positions()
    radii = sim.model.host["radius"]
    inside = np.all((x >= radii[:, None] * 0.9) & (x[:, :2] <= width - radii[:, None] * 0.9).all(axis=1)[:, None])
    report("size_ratio_10", "peak_overlap_over_r_small", peak)
    report("size_ratio_10", "max_speed_over_impact_speed", v_max / impact)
    report("size_ratio_10", "mechanical_gain_over_start", (e_max - e0) / e0)
    end = sim.energy()
    report("size_ratio_10", "balance_error_over_dissipated", (end.total - start.total) / end.dissipated)
    assert abs(end.total - start.total) < 0.02 * end.dissipated
    assert inside
    assert v_max < 10 * impact
    assert peak < 0.05
    assert e_max <= e0 * (1 + 1e-5)


# -- created touching or overlapping ---------------------------------------------------------
def test_touching_spheres_start_quietly():
    """Spheres created exactly touching: no warning, no motion without gravity."""
    rock = wd.Material(**ROCK)
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    scene.add_spheres([(0.0, 0.0, 0.0), (0.02, 0.0, 0.0), (0.04, 0.0, 0.0)], 0.01, rock)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sim = wd.Simulation(scene, device="cpu")
    sim.step(2000)
    assert np.abs(sim.velocities()).max() < 1e-6


def test_overlapping_spheres_are_warned_and_released_gently():
    """A 3x3x3 block at 1.8 R spacing (10 % overlaps): a warning names the deepest; while held,
    no sphere moves faster than initial_overlap_speed; afterwards the block has expanded to
    contact and nothing has exploded (max speed stays below 2x the cap)."""
    rock = wd.Material(**ROCK, restitution=0.5, static_friction=0.5)
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    r = 0.01
    g = np.stack(np.meshgrid(*[np.arange(3) * 1.8 * r] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    scene.add_spheres(g, r, rock)
    with pytest.warns(UserWarning, match="start overlapping .deepest 20.00% .* released at no more than"):
        sim = wd.Simulation(scene, device="cpu", initial_overlap_speed=0.05)
    assert sim.relaxation.active
    vmax_held, vmax = 0.0, 0.0
    e0 = sim.energy()
    for _ in range(60):
        held = sim.relaxation.active
        sim.step(200)
        v = float(np.linalg.norm(sim.velocities(), axis=1).max())
        vmax = max(vmax, v)
        if held and sim.relaxation.active:
            vmax_held = max(vmax_held, v)
    c = sim.contacts()
    depth = float(c.overlap.max(initial=0.0)) / r
    report("initial_overlap", "max_speed_while_held", vmax_held)
    report("initial_overlap", "max_speed", vmax)
    report("initial_overlap", "final_overlap_over_R", depth)
    assert not sim.relaxation.active
    assert vmax_held <= 0.05 * (1 + 1e-4)
    assert vmax < 0.1
    assert depth < 0.02
    e1 = sim.energy()
    report("initial_overlap", "ledger_error_over_stored", (e1.total - e0.total) / e0.elastic)
    assert mechanical(e1) < 0.05 * mechanical(e0)  # the stored energy went, it was not turned into motion


def test_overlap_beyond_the_limit_is_refused():
    rock = wd.Material(**ROCK)
    scene = wd.Scene()
    scene.add_spheres([(0.0, 0.0, 0.0), (0.01, 0.0, 0.0)], 0.01, rock)  # 100 % of R
    with pytest.raises(ValueError, match=r"particle 0 and particle 1 are created overlapping by 100.0%.*overlap_limit"):
        wd.Simulation(scene, device="cpu")


def test_sphere_resting_at_its_static_overlap_is_not_held():
    """A sphere placed at its equilibrium overlap stores too little energy to be held."""
    rock = wd.Material(**ROCK)
    scene = wd.Scene()
    scene.add_plane((0, 0, 0), (0, 0, 1), rock)
    scene.add_sphere((0.0, 0.0, 0.01 - 2e-5), 0.01, rock, velocity=(1.0, 0.0, 0.0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = wd.Simulation(scene, device="cpu")
    assert not sim.relaxation.active


# -- restitution, friction, rolling friction --------------------------------------------------
@pytest.mark.parametrize("restitution", [0.01, 1.0])
def test_extreme_restitution_bounces(restitution):
    """A sphere dropped 10 cm on a floor: e = 1 returns to its height (0.5 %), e = 0.01 stays
    down (rebound height < 1e-3 of the drop); the mechanical energy never rises."""
    rock = wd.Material(**ROCK, restitution=restitution, static_friction=0.5)
    scene = wd.Scene()
    scene.add_plane((0, 0, 0), (0, 0, 1), rock)
    scene.add_sphere((0.0, 0.0, 0.11), 0.01, rock)
    sim = wd.Simulation(scene, device="cpu")
    e0 = mechanical(sim.energy())
    z, e_max = [], -math.inf
    for _ in range(300):
        sim.step(50)
        z.append(sim.positions()[0, 2])
        e_max = max(e_max, mechanical(sim.energy()))
    z = np.array(z)
    first_impact = int(np.argmin(z[:150]))  # lands at t = 0.14 s, sample ~84
    rebound = z[first_impact:first_impact + 120].max() - 0.01  # its apex comes 0.14 s later
    report(f"restitution_{restitution:g}", "rebound_height_over_drop", rebound / 0.1)
    report(f"restitution_{restitution:g}", "mechanical_gain_over_start", (e_max - e0) / e0)
    if restitution == 1.0:
        assert rebound / 0.1 == pytest.approx(1.0, abs=5e-3)
    else:
        assert rebound / 0.1 < 1e-3
    assert e_max <= e0 * (1 + 1e-3)  # Verlet's bounded energy error during contact, no gain after


@pytest.mark.parametrize("friction", [0.0, 1.5])
def test_extreme_friction_slides_or_grips(friction):
    """A sphere launched along a floor at 1 m/s with no spin: mu = 0 slides forever without
    spinning up; mu = 1.5 starts rolling at 5/7 of its speed; energy never rises."""
    rock = wd.Material(**ROCK, restitution=0.5, static_friction=friction)
    scene = wd.Scene()
    scene.add_plane((0, 0, 0), (0, 0, 1), rock)
    r = 0.01
    m = 4 / 3 * math.pi * r**3 * 2500.0
    e_star = rock.youngs_modulus / (2 * (1 - 0.25**2))
    delta = (m * 9.81 / (4 / 3 * e_star * math.sqrt(r))) ** (2 / 3)
    scene.add_sphere((0.0, 0.0, r - delta), r, rock, velocity=(1.0, 0.0, 0.0))
    sim = wd.Simulation(scene, device="cpu")
    e0 = mechanical(sim.energy())
    e_max = -math.inf
    for _ in range(40):
        sim.step(100)
        e_max = max(e_max, mechanical(sim.energy()))
    v, w = sim.velocities()[0], sim.angular_velocities()[0]
    if friction == 0.0:
        assert v[0] == pytest.approx(1.0, rel=1e-4)
        assert abs(w[1]) < 1e-3
    else:
        assert v[0] == pytest.approx(5 / 7, rel=2e-3)
        assert w[1] * r == pytest.approx(v[0], rel=2e-3)  # rolling without slip
    assert e_max <= e0 * (1 + 1e-5)


def roll_to_a_stop(rolling_friction, rolling_model="epsd"):
    """A sphere rolling at 0.5 m/s (omega r = v) with rolling friction mu_r, sampled 300 times
    over 1.5 x the closed-form stopping time v / (5/7 mu_r g). Returns (spins, energy rises)."""
    rock = wd.Material(**ROCK, restitution=0.5, static_friction=0.8, rolling_friction=rolling_friction)
    scene = wd.Scene()
    scene.add_plane((0, 0, 0), (0, 0, 1), rock)
    r = 0.01
    m = 4 / 3 * math.pi * r**3 * 2500.0
    e_star = rock.youngs_modulus / (2 * (1 - 0.25**2))
    delta = (m * 9.81 / (4 / 3 * e_star * math.sqrt(r))) ** (2 / 3)
    scene.add_sphere((0.0, 0.0, r - delta), r, rock, velocity=(0.5, 0.0, 0.0), angular_velocity=(0.0, 50.0, 0.0))
    sim = wd.Simulation(scene, device="cpu", contact_model=wd.HertzMindlin(rolling_model=rolling_model))
    spins, e_last, rises = [], mechanical(sim.energy()), 0
    t_stop = 0.5 / (5.0 / 7.0 * rolling_friction * 9.81)
    chunk = math.ceil(1.5 * t_stop / sim.dt / 300)
    for _ in range(300):
        sim.step(chunk)
        spins.append(sim.angular_velocities()[0, 1])
        e = mechanical(sim.energy())
        rises += e > e_last * (1 + 1e-6) + 1e-12
        e_last = e
    return np.array(spins), rises


@pytest.mark.parametrize("rolling_model", ["epsd", "constant"])
@pytest.mark.parametrize("rolling_friction", [0.1, 0.5])
def test_rolling_friction_stops_without_energy_gain(rolling_friction, rolling_model):
    """Rolling friction up to 0.5, both rolling laws: the spin falls by 99.9 % within 1.5 x the
    closed-form stopping time and the mechanical energy never rises between samples."""
    spins, rises = roll_to_a_stop(rolling_friction, rolling_model)
    report(f"rolling_{rolling_model}_{rolling_friction:g}", "min_spin_rad_s", spins.min())
    report(f"rolling_{rolling_model}_{rolling_friction:g}", "final_spin_rad_s", spins[-1])
    assert np.abs(spins[-30:]).max() < 0.05  # from 50 rad/s
    assert rises == 0


@pytest.mark.xfail(strict=True, reason="the constant rolling torque (EDEM type A): after stopping, the tangential "
                   "spring recoils and the sphere keeps creeping backwards at omega ~ -3e-3 rad/s (mu_r = 0.5), "
                   "nothing holds it; the EPSD law (default) does: docs/stability.md")
@pytest.mark.parametrize("rolling_friction", [0.5])
def test_constant_rolling_torque_stops_without_spin_reversal_or_chatter(rolling_friction):
    """The spin decreases to zero, never changes sign, and stays zero (no chatter)."""
    spins, _ = roll_to_a_stop(rolling_friction, "constant")
    stopped = int(np.argmax(np.abs(spins) < 1e-6)) if np.any(np.abs(spins) < 1e-6) else len(spins)
    assert spins.min() >= -1e-6  # never reversed
    assert stopped < len(spins)
    assert np.abs(spins[stopped:]).max() < 1e-6  # stays stopped


@pytest.mark.parametrize("rolling_friction", [0.1, 0.5])
def test_rolling_spring_stops_with_one_elastic_recoil_and_holds(rolling_friction):
    """EPSD: after the spin first reaches zero the sphere turns back once, by no more than the
    elastic recovery of its springs (R M_max / k_r + F_t / k_t, tests/test_rolling.py checks it
    to 2 %), without oscillating, and then stays stopped: no spin above 1e-6 rad/s over the
    last quarter of the run. (A spring cannot unload without turning back: the strict "never
    changes sign" of the constant law's test does not apply.)"""
    spins, _ = roll_to_a_stop(rolling_friction, "epsd")
    first = int(np.argmax(spins < 1e-6))
    after = spins[first:]
    sign_changes = int(np.sum(np.abs(np.diff(np.sign(after[np.abs(after) > 1e-6])))) // 2)
    report(f"rolling_epsd_{rolling_friction:g}", "recoil_sign_changes", sign_changes)
    assert 0 < first < 225
    assert sign_changes == 0  # one recoil, no rocking
    assert np.abs(spins[225:]).max() < 1e-6


# -- far from the origin ---------------------------------------------------------------------
@pytest.mark.parametrize("offset", [(1000.0, -1000.0, 1000.0)])
def test_scene_far_from_origin_matches_the_scene_at_origin(offset):
    """At the origin and 1 km away on every axis: a sphere thrown onto a floor (it bounces, slides
    and rolls) and two spheres colliding obliquely in flight. After 6000 steps the trajectories
    agree within 1e-4 R (measured: 8e-6 R, from the float32 rounding of separations, which
    differs in the last bit between the two). Plain float32 could not: at 1 km its spacing is
    6e-5 m = 6e-3 R, more than a step's displacement (3e-5 m), so particles there stick or jump."""
    offset = np.asarray(offset)

    def build(shift):
        rock = wd.Material(**ROCK, restitution=0.4, static_friction=0.5)
        scene = wd.Scene()
        scene.add_plane(shift + (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), rock)
        scene.add_plane(shift + (0.3, 0.0, 0.0), (-1.0, 0.0, 0.0), rock)
        scene.add_sphere(shift + (0.0, 0.0, 0.05), 0.01, rock, velocity=(1.0, 0.0, 0.0), angular_velocity=(0, -30, 0))
        scene.add_sphere(shift + (0.0, 0.1, 0.1), 0.01, rock, velocity=(1.0, 0.0, 0.0))
        scene.add_sphere(shift + (0.1, 0.105, 0.1), 0.008, rock, velocity=(-1.0, 0.0, 0.0))
        return wd.Simulation(scene, device="cpu", rayleigh_fraction=0.2)

    near, far = build(np.zeros(3)), build(offset)
    start = near.positions()
    diff = 0.0
    for _ in range(12):
        near.step(500)
        far.step(500)
        diff = max(diff, float(np.abs((far.positions() - offset) - near.positions()).max()))
    moved = np.abs(near.positions() - start).max(axis=1)
    report("far_from_origin", "position_difference_over_R", diff / 0.01)
    assert moved.min() > 0.05
    assert near.energy().dissipated > 0.0  # contacts happened
    assert diff < 1e-4 * 0.01


# -- long elastic run ------------------------------------------------------------------------
def elastic_lanes(fraction, lanes=128, duration=1.0, seed=0):
    """``lanes`` pairs of e = 1, mu = 0 rock spheres (R = 10 mm) moving head-on along x between
    two walls 0.1 m apart, no gravity, lanes 3 R apart (they never touch): each lane's spheres
    hit each other and the walls at random phases within a step. Returns each lane's energy
    change over ``duration`` [s] relative to its energy (lanes still in contact at the end are
    left out). Free flight is exact here (no force, so v is not rounded), so the change is the
    sum of the lane's impacts' errors."""
    rock = wd.Material(**ROCK, restitution=1.0, static_friction=0.0)
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    r, length = 0.01, 0.1
    scene.add_plane((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), rock)
    scene.add_plane((length, 0.0, 0.0), (-1.0, 0.0, 0.0), rock)
    rng = np.random.default_rng(seed)
    x, v = [], []
    for k in range(lanes):
        x += [(rng.uniform(1.01 * r, length / 2 - 1.01 * r), 3 * r * k, 0.0),
              (rng.uniform(length / 2 + 1.01 * r, length - 1.01 * r), 3 * r * k, 0.0)]
        v += [(rng.uniform(0.3, 0.7), 0.0, 0.0), (-rng.uniform(0.3, 0.7), 0.0, 0.0)]
    scene.add_spheres(x, r, rock, velocities=v)
    sim = wd.Simulation(scene, device="cpu", rayleigh_fraction=fraction)
    m = float(sim.model.host["mass"][0])

    def lane_energy():
        u = sim.velocities().astype(np.float64)
        return 0.5 * m * (u * u).sum(axis=1).reshape(-1, 2).sum(axis=1)

    e0 = lane_energy()
    sim.step(int(round(duration / sim.dt)))
    busy = np.zeros(lanes, dtype=bool)
    busy[np.asarray(sim.contacts().first) // 2] = True
    assert busy.sum() < lanes // 4
    return ((lane_energy() - e0) / e0)[~busy]


@pytest.mark.slow
def test_elastic_impacts_have_no_energy_bias():
    """Undamped Hertz impacts under velocity Verlet: each impact's energy error depends on where
    in a step the contact starts and ends (F ~ delta^(3/2) has an unbounded second derivative at
    delta = 0), so a long e = 1 run random-walks. Asserted: over 128 lanes (about 12 impacts of a
    sphere each, half of them sphere-sphere) the mean energy change is zero within 3 standard
    errors at 20 % and 10 % of Rayleigh; the standard error at 20 % is small enough (< 3e-4 of a
    lane's energy) that a bias of 1e-3 per lane-second, about what the gain once suspected in the
    long box run (+1e-2 of its energy per 1e6 steps) would be here, fails the first bound; and the
    rms error falls faster than dt^2 when dt halves (> 4x). Measured: 20 %, mean -1.4e-4 +- 2.6e-4,
    rms 2.9e-3; 10 %, mean +8e-6 +- 4.9e-5, rms 5.6e-4; ratio 5.3 (about dt^2.4)."""
    spread = {}
    for fraction in (0.2, 0.1):
        d = elastic_lanes(fraction)
        mean, rms, se = float(d.mean()), float(d.std()), float(d.std() / math.sqrt(len(d)))
        report(f"elastic_lanes_{int(fraction * 100)}pct", "mean_energy_change", mean)
        report(f"elastic_lanes_{int(fraction * 100)}pct", "standard_error", se)
        report(f"elastic_lanes_{int(fraction * 100)}pct", "rms_energy_change", rms)
        assert abs(mean) < 3.0 * se
        spread[fraction] = rms
        if fraction == 0.2:
            assert se < 3e-4
    report("elastic_lanes", "rms_ratio_20_over_10pct", spread[0.2] / spread[0.1])
    assert spread[0.2] / spread[0.1] > 4.0


@pytest.mark.slow
def test_long_elastic_run_keeps_its_energy():
    """Four e = 1, mu = 0 spheres bouncing in a box under gravity for 1,000,000 steps at 20 %
    of Rayleigh (~1 min on one CPU core with graph replay). The total energy random-walks: each
    impact's Verlet error has zero mean (test_elastic_impacts_have_no_energy_bias) and an rms
    that scales as dt^2.5. Over 256 seeds of this box (a standalone kernel that reproduces this
    run's energies to 1e-8 J, benchmarks/elastic_box_reference.py) the error after 1e6 steps has
    mean +6e-4 +- 4e-4 and rms 7.0e-3 of the energy in motion, and 99 % of seeds stay within
    2.1e-2. This seed (1) ends at +1.03e-2 (straight-line trend 9.2e-3), rank 62 of the 256:
    an upward walk, not a systematic gain (docs/stability.md). The bounds (2e-2) are that 99 %
    spread; a bias would be caught by the lanes test, not here."""
    rock = wd.Material(**ROCK, restitution=1.0, static_friction=0.0)
    scene = wd.Scene()
    scene.add_box((0.0, 0.0, 0.0), (0.1, 0.1, 0.2), rock)
    rng = np.random.default_rng(1)
    scene.add_spheres([(0.03, 0.03, 0.05), (0.07, 0.03, 0.08), (0.03, 0.07, 0.11), (0.07, 0.07, 0.14)], 0.01, rock,
                      velocities=rng.normal(0.0, 0.5, (4, 3)))
    sim = wd.Simulation(scene, device="cpu", rayleigh_fraction=0.2)
    e0 = sim.energy()
    scale = e0.kinetic + (e0.potential - 4 * 0.01 * 9.81 * float(sim.model.host["mass"][0]))
    totals = []
    for _ in range(40):
        sim.step(25_000)
        totals.append(sim.energy().total)
    totals = np.array(totals)
    drift = float(np.abs(totals - e0.total).max()) / scale
    trend = float(np.polyfit(np.arange(len(totals)), totals, 1)[0] * len(totals)) / scale
    report("elastic_1M_steps", "max_energy_error_over_scale", drift)
    report("elastic_1M_steps", "energy_trend_over_scale", trend)
    assert sim.step_count == 1_000_000
    assert sim.energy().dissipated == 0.0
    assert drift < 2e-2
    assert abs(trend) < 2e-2


# -- the watchdog -----------------------------------------------------------------------------
def fast_impact_scene():
    rock = wd.Material(**ROCK, restitution=0.5, static_friction=0.5)
    scene = wd.Scene()
    scene.add_plane((0, 0, 0), (0, 0, 1), rock)
    scene.add_sphere((0.0, 0.0, 0.0101), 0.01, rock, velocity=(0.0, 0.0, -30.0))
    scene.add_sphere((0.5, 0.0, 0.0101), 0.01, rock)
    return scene


def test_watchdog_names_particle_position_time_and_cause_and_keeps_the_last_good_state(tmp_path):
    """30 m/s onto a floor with a step sized for 1 m/s: the run stops with an error naming the
    particle, where and when, and the simulation is put back to the last good state, which
    is also written as a checkpoint that loads."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = wd.Simulation(fast_impact_scene(), device="cpu", dt=3e-4, expected_impact_speed=1.0,
                            watchdog_interval=5, failure_checkpoint=str(tmp_path / "last_good.h5"))
    with pytest.raises(wd.SimulationUnstableError) as info:
        sim.step(5000)
    err = info.value
    assert err.particle == 0
    assert err.position.shape == (3,) and np.all(np.isfinite(err.position))
    assert err.time > err.last_good_time
    assert "particle 0 at (" in str(err) and "by t = " in str(err) and "Likely cause" in str(err)
    assert "dt = 0.0003 s" in str(err)
    assert sim.time == err.last_good_time
    assert np.allclose(sim.positions(), sim.last_good.positions())
    assert np.all(np.isfinite(sim.positions())) and sim.positions()[0, 2] > 0.0
    assert (tmp_path / "last_good.h5").exists() and err.checkpoint is not None

    from warpdem.checkpoint import load_checkpoint

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fresh = wd.Simulation(fast_impact_scene(), device="cpu", dt=3e-4, expected_impact_speed=1.0)
    load_checkpoint(fresh, err.checkpoint)
    assert fresh.time == pytest.approx(err.last_good_time)
    assert np.allclose(fresh.positions(), sim.positions())


def test_watchdog_overlap_alarm_points_at_impact_speed():
    """A soft sphere hitting at 10 m/s sinks beyond the overlap limit: the error says overlap
    and names the impact speed and stiffness as the likely cause."""
    soft = wd.Material(density=2500.0, shear_modulus=1e5, poisson_ratio=0.25, restitution=0.5)
    scene = wd.Scene()
    scene.add_plane((0, 0, 0), (0, 0, 1), soft)
    scene.add_sphere((0.0, 0.0, 0.0101), 0.01, soft, velocity=(0.0, 0.0, -10.0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = wd.Simulation(scene, device="cpu", expected_impact_speed=0.1, overlap_limit=0.2)
    with pytest.raises(wd.SimulationUnstableError, match="overlaps a neighbour or wall by more than 20%.*expected_impact_speed"):
        sim.step(20000)


# -- fast impacts on thin mesh walls -------------------------------------------------------------
@pytest.mark.parametrize("name, start, velocity", [
    ("face", (0.02, -0.02, 0.006), (0.0, 0.0, -20.0)),
    ("face_from_below", (0.02, -0.02, -0.006), (0.0, 0.0, 20.0)),
    ("shared_edge", (0.0, 0.0, 0.006), (0.0, 0.0, -20.0)),
    ("outer_edge", (0.053, 0.0, 0.006), (0.0, 0.0, -20.0)),
    ("vertex", (0.052, 0.052, 0.006), (0.0, 0.0, -20.0)),
    ("oblique", (-0.03, 0.0, 0.006), (14.142, 0.0, -14.142)),
])
def test_fast_impact_on_a_thin_mesh_wall(name, start, velocity):
    """A 5 mm sphere at 20 m/s onto a zero-thickness two-triangle plate (its face from either
    side, the shared diagonal, an outer edge and a corner hit off-centre): no tunnelling (it
    ends on the side it came from), no "popcorn" (it leaves no faster than it came: speed
    after <= speed before), overlap below the watchdog limit; edge and corner hits are
    deflected outwards."""
    rock = wd.Material(**ROCK, restitution=0.5, static_friction=0.5)
    plate = (np.array([[-0.05, -0.05, 0.0], [0.05, -0.05, 0.0], [0.05, 0.05, 0.0], [-0.05, 0.05, 0.0]]),
             np.array([[0, 1, 2], [0, 2, 3]]))
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    scene.add_mesh(plate, rock)
    scene.add_sphere(start, 0.005, rock, velocity=velocity)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # 9 steps per contact at 20 m/s: below the advised 10
        sim = wd.Simulation(scene, device="cpu", rayleigh_fraction=0.2, expected_impact_speed=20.0)
    side = np.sign(start[2])
    peak, crossed_inside = 0.0, False
    x_last = sim.positions()[0]
    for k in range(1000):
        sim.step(1)
        x = sim.positions()[0]
        if np.sign(x[2]) != np.sign(x_last[2]):  # crossed the plate's plane: only beyond its edges
            crossed_inside |= bool(np.all(np.abs(x[:2]) < 0.05) or np.all(np.abs(x_last[:2]) < 0.05))
        x_last = x
        if k % 10 == 0:
            peak = max(peak, float(sim.contacts().overlap.max(initial=0.0)) / 0.005)
    x, v = sim.positions()[0], sim.velocities()[0]
    speed_in, speed_out = float(np.linalg.norm(velocity)), float(np.linalg.norm(v))
    report(f"mesh_impact_{name}", "speed_out_over_in", speed_out / speed_in)
    report(f"mesh_impact_{name}", "peak_overlap_over_R", peak)
    assert not crossed_inside  # no tunnelling through the plate
    assert speed_out <= speed_in * (1 + 1e-4)  # no popcorn
    assert 0.0 < peak < sim.solver.overlap_limit
    if name in ("outer_edge", "vertex"):  # deflected outwards, around the edge or corner
        assert v[0] > 0.0 and (name == "outer_edge" or v[1] > 0.0)
    else:  # bounced back to the side it came from
        assert np.sign(x[2]) == side and np.sign(v[2]) == side


@pytest.mark.parametrize("fraction", [0.4, 0.75])
def test_heavily_damped_steel_on_a_mesh_floor(fraction):
    """A 2x2x3 steel stack (e = 0.01) settling on a two-triangle mesh floor at 40 and 75 % of
    Rayleigh: no watchdog stop, nothing sinks through, mechanical energy never above its start."""
    steel = wd.Material(**STEEL, restitution=0.01, static_friction=0.5)
    scene = wd.Scene()
    half = 0.05
    scene.add_mesh((np.array([[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]]),
                    np.array([[0, 1, 2], [0, 2, 3]])), steel)
    r = 0.005
    d = 2 * r * 1.05
    scene.add_spheres(np.array([((i - 0.5) * d, (j - 0.5) * d, r * 1.05 + k * d)
                                for i in range(2) for j in range(2) for k in range(3)]), r, steel)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = wd.Simulation(scene, rayleigh_fraction=fraction, device="cpu")
    e0 = mechanical(sim.energy())
    peak, e_max = settle(sim, 0.03)
    report(f"mesh_floor_steel_{int(fraction * 100)}pct_e0.01", "peak_overlap_over_R", peak)
    assert sim.positions()[:, 2].min() > 0.99 * r
    assert peak < 0.01
    assert e_max <= e0 * (1 + 1e-6)


def test_last_good_state_is_kept_where_it_fits_and_restores_exactly(device, monkeypatch):
    """The watchdog's copy of the last good state goes to device memory on CUDA while it takes at
    most SNAPSHOT_FREE_FRACTION of the free memory, else to pinned host memory (on the CPU it is
    host memory anyway). From either place a restore puts the state back bit for bit: the chunk
    run again from it ends where the first run ended."""
    from warpdem import watchdog

    class Cuda:
        is_cuda = True
        free_memory = 1000

    cuda = Cuda()
    assert watchdog.snapshot_device(cuda, 250, 0.25) == (str(cuda), False)
    assert watchdog.snapshot_device(cuda, 251, 0.25) == ("cpu", True)
    assert watchdog.snapshot_device(wd.Simulation(fast_impact_scene(), device="cpu").model.device, 1) == ("cpu", False)
    for fraction in (1.0, 0.0):
        monkeypatch.setattr(watchdog, "SNAPSHOT_FREE_FRACTION", fraction)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sim = wd.Simulation(fast_impact_scene(), device=device, expected_impact_speed=30.0)
        sim.step(300)  # the fast sphere hits the floor
        start = sim.positions()
        sim.step(400)  # one chunk: the state at its start is the last good one
        first = sim.positions(), sim.state.velocities.numpy(), sim.contacts_history.spring.numpy()
        assert sim.last_good.on_device == (fraction == 1.0 and sim.model.device.is_cuda)
        assert np.array_equal(sim.last_good.positions(), start)
        sim.last_good.restore(sim)
        assert np.array_equal(sim.positions(), start)
        sim.step(400)
        again = sim.positions(), sim.state.velocities.numpy(), sim.contacts_history.spring.numpy()
        for a, b in zip(first, again):
            np.testing.assert_array_equal(a, b)
        assert not np.array_equal(first[0], start), "the chunk moved the spheres"
        assert np.any(sim.contacts_history.count.numpy() > 0), "the contact rows were part of the state"
