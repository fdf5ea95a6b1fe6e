"""Rolling resistance with a static range (EPSD, EDEM type C; Ai et al. 2011) against closed forms.

A sphere of radius R on a plane with rolling friction mu_r, both normal laws:

* on an incline flatter than the rolling limit (tan theta < mu_r) it holds still: the rolling
  spring carries the moment m g sin(theta) R, where the constant torque (type A) lets it creep;
* on a steeper incline it rolls with a = 5/7 g (sin theta - mu_r cos theta);
* rolled to a stop it settles back by its springs' elastic recovery, R M_max / k_r + F_t / k_t,
  and then holds (no oscillation, no creep back);
* energy: the contact report holds M^2 / (2 k_r) in the rolling spring, and the plastic part
  is booked as rolling loss so that the ledger balances.

The rolling limit (M_max = mu_r R F_n against a wall) and k_r = 2.25 k_n mu_r^2 R^2 (k_n the
normal spring's secant stiffness F_n / delta) are the model's definitions (warpdem.contact_models).
"""

import math

import numpy as np
import pytest

import warpdem as wd
from warpdem.contact_models import HertzMindlin, LinearSpringDashpot
from warpdem.ledger import EnergyLedger

ROCK = dict(density=2500.0, shear_modulus=1.0e8, poisson_ratio=0.25)
R = 0.01  # [m]
G = 9.81  # [m/s^2]
LAWS = ["hertz_mindlin", "linear"]


def contact_model(law, **rolling):
    return HertzMindlin(**rolling) if law == "hertz_mindlin" else LinearSpringDashpot(**rolling)


def sphere_on_floor(law, device, *, mu_r, mu_s=0.8, incline_deg=0.0, velocity=(0.0, 0.0, 0.0), spin=0.0,
                    **rolling):
    """One rock sphere resting on a floor at z = 0; an incline is a tilted gravity (down-slope = +x)."""
    rock = wd.Material(**ROCK, restitution=0.5, static_friction=mu_s, rolling_friction=mu_r)
    theta = math.radians(incline_deg)
    scene = wd.Scene(gravity=(G * math.sin(theta), 0.0, -G * math.cos(theta)))
    scene.add_plane((0, 0, 0), (0, 0, 1), rock)
    mass = 4.0 / 3.0 * math.pi * R**3 * rock.density
    e_star = rock.youngs_modulus / (2.0 * (1.0 - rock.poisson_ratio**2))
    model = contact_model(law, **rolling)
    weight = mass * G * math.cos(theta)
    if law == "hertz_mindlin":  # start at the static overlap, so the sphere does not bounce
        delta = (weight / (4.0 / 3.0 * e_star * math.sqrt(R))) ** (2.0 / 3.0)
    else:
        delta = weight / model.stiffness(R, mass, e_star)
    scene.add_sphere((0.0, 0.0, R - delta), R, rock, velocity=velocity, angular_velocity=(0.0, spin, 0.0))
    return wd.Simulation(scene, device=device, contact_model=model)


def springs(sim):
    """(F_n, delta, secant k_n, k_t) of the sphere's floor contact now."""
    c = sim.contacts()
    assert len(c) == 1
    f_n = float(np.linalg.norm(c.normal_force[0]))
    delta = float(c.overlap[0])
    props = sim.model.pair_properties_host[0][0]
    if isinstance(sim.model.contact_model, HertzMindlin):
        k_t = 8.0 * props["shear_modulus_eff"] * math.sqrt(R * delta)
    else:
        k_t = props["tangential_stiffness_ratio"] * f_n / delta
    return f_n, delta, f_n / delta, k_t


@pytest.mark.parametrize("law", LAWS)
def test_sphere_holds_on_an_incline_flatter_than_the_rolling_limit(law, device):
    """12 deg incline, mu_r = 0.5 (tan 12 deg = 0.21 < mu_r): after 0.05 s of loading its springs the
    sphere moves < 1e-6 m over 1 s, and its rolling spring holds the moment m g sin(theta) R.
    The constant torque (type A) lets the same sphere creep down the slope."""
    sim = sphere_on_floor(law, device, mu_r=0.5, incline_deg=12.0)
    sim.run(0.05)
    x0 = sim.positions()[0].copy()
    sim.run(1.0)
    moved = float(np.linalg.norm(sim.positions()[0] - x0))
    print(f"rolling.incline_hold.{law}.displacement_m {moved:.3g}")
    assert moved < 1e-6
    # the moment it holds: F_t R = m g sin(theta) R (torque balance about the centre)
    mass = float(sim.model.host["mass"][0])
    f_n, delta, k_n, k_t = springs(sim)
    assert f_n == pytest.approx(mass * G * math.cos(math.radians(12.0)), rel=1e-3)
    f_t = float(np.linalg.norm(sim.contacts().tangential_force[0]))
    assert f_t == pytest.approx(mass * G * math.sin(math.radians(12.0)), rel=1e-3)

    creeping = sphere_on_floor(law, device, mu_r=0.5, incline_deg=12.0, rolling_model="constant")
    creeping.run(0.05)
    x0 = creeping.positions()[0].copy()
    creeping.run(1.0)
    crept = float(np.linalg.norm(creeping.positions()[0] - x0))
    print(f"rolling.incline_hold.{law}.constant_law_displacement_m {crept:.3g}")
    assert crept > 100 * max(moved, 1e-7)


@pytest.mark.parametrize("law", LAWS)
def test_sphere_rolls_down_an_incline_steeper_than_the_rolling_limit(law, device):
    """20 deg incline, mu_r = 0.2 (tan 20 deg = 0.36 > mu_r), mu_s = 0.8 (no slip): it rolls with
    a = 5/7 g (sin theta - mu_r cos theta) (from m a = m g sin - F_t, I a / R = F_t R - M_max),
    within 1 %."""
    theta = math.radians(20.0)
    sim = sphere_on_floor(law, device, mu_r=0.2, incline_deg=20.0)
    samples = []
    for _ in range(20):
        sim.run(0.01)
        samples.append((sim.time, sim.velocities()[0, 0], sim.angular_velocities()[0, 1]))
    t, v, w = np.array(samples).T
    late = t > 0.05
    a = np.polyfit(t[late], v[late], 1)[0]
    expected = 5.0 / 7.0 * G * (math.sin(theta) - 0.2 * math.cos(theta))
    print(f"rolling.incline_roll.{law}.acceleration_over_closed_form {a / expected:.5f}")
    assert a == pytest.approx(expected, rel=0.01)
    assert w[-1] * R == pytest.approx(v[-1], rel=1e-3)  # rolling, not sliding


def roll_to_a_stop(law, device, mu_r, **rolling):
    """Rolling at 0.5 m/s (omega R = v), run for 1.5 x the stopping time v / (5/7 mu_r g), sampled
    300 times, and step by step from 0.9 to 1.1 x the stopping time so that the furthest point
    it reaches is caught to within a step. Returns (sim, times, x, spins, furthest x)."""
    sim = sphere_on_floor(law, device, mu_r=mu_r, velocity=(0.5, 0.0, 0.0), spin=0.5 / R, **rolling)
    t_stop = 0.5 / (5.0 / 7.0 * mu_r * G)
    chunk = math.ceil(1.5 * t_stop / sim.dt / 300)
    rows, furthest = [], -math.inf
    for _ in range(300):
        if 0.9 * t_stop < sim.time < 1.1 * t_stop:
            for _ in range(chunk):
                sim.step(1)
                furthest = max(furthest, float(sim.positions()[0, 0]))
        else:
            sim.step(chunk)
        rows.append((sim.time, sim.positions()[0, 0], sim.angular_velocities()[0, 1]))
    t, x, w = np.array(rows).T
    return sim, t, x, w, max(furthest, float(x.max()))


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("mu_r", [0.1, 0.5])
def test_stopped_sphere_settles_back_by_its_elastic_recovery_and_holds(law, mu_r, device):
    """The sphere stops where v^2 / (2 a) puts it (a = 5/7 mu_r g, 1 %); then it moves back by the
    elastic recovery of its two springs, R M_max / k_r + F_t / k_t with M_max = mu_r R F_n and
    F_t = 5/7 M_max / R, within 2 % (measured 0.2 % or better); then it holds: over the last quarter of the run its spin
    stays below 1e-6 rad/s and it moves < 1e-9 m (no rocking, no creeping back)."""
    sim, t, x, w, furthest = roll_to_a_stop(law, device, mu_r)
    f_n, delta, k_n, k_t = springs(sim)
    distance = 0.5**2 / (2.0 * 5.0 / 7.0 * mu_r * G)
    assert furthest == pytest.approx(distance, rel=0.01)
    m_max = mu_r * R * f_n
    k_r = 2.25 * k_n * mu_r**2 * R**2
    recovery = R * m_max / k_r + (5.0 / 7.0 * m_max / R) / k_t
    back = float(furthest - x[-1])
    print(f"rolling.stop.{law}.mu_r{mu_r:g}.recovery_over_closed_form {back / recovery:.4f}")
    print(f"rolling.stop.{law}.mu_r{mu_r:g}.min_spin_rad_s {w.min():.3g}")
    assert back == pytest.approx(recovery, rel=0.02)
    tail = slice(225, 300)
    assert np.abs(w[tail]).max() < 1e-6
    assert np.ptp(x[tail]) < 1e-9


def test_without_the_rolling_dashpot_a_stopped_sphere_keeps_rocking():
    """Why the EPSD dashpot is on by default: with eta_r = 0 the energy the rolling spring holds at
    the stop, M_max^2 / (2 k_r), has nowhere to go, and the sphere rocks on for ever."""
    _, t, x, w, _ = roll_to_a_stop("hertz_mindlin", "cpu", 0.5, rolling_damping=0.0)
    assert np.abs(w[225:]).max() > 1e-3


@pytest.mark.parametrize("law", LAWS)
def test_rolling_spring_energy_is_stored_then_the_plastic_part_is_dissipated(law, device):
    """On the 12 deg incline the contact report holds the rolling spring's M^2 / (2 k_r) (with
    M = m g sin(theta) R) besides the normal and tangential springs' energies (1 %). Rolled to
    a stop, the kinetic energy 0.7 m v^2 leaves as rolling loss and the ledger closes (0.5 %)."""
    theta = math.radians(12.0)
    sim = sphere_on_floor(law, device, mu_r=0.5, incline_deg=12.0)
    sim.run(0.05)
    f_n, delta, k_n, k_t = springs(sim)
    mass = float(sim.model.host["mass"][0])
    moment = mass * G * math.sin(theta) * R
    k_r = 2.25 * k_n * 0.5**2 * R**2
    normal = (0.4 if law == "hertz_mindlin" else 0.5) * f_n * delta
    tangential = (mass * G * math.sin(theta)) ** 2 / (2.0 * k_t)
    rolling = moment**2 / (2.0 * k_r)
    stored = float(sim.contacts().elastic_energy[0])
    print(f"rolling.energy.{law}.rolling_spring_share {rolling / stored:.3f}")
    assert stored == pytest.approx(normal + tangential + rolling, rel=0.01)
    assert rolling > 0.05 * stored  # the rolling spring's part is not negligible here

    sim, t, x, w, _ = roll_to_a_stop(law, device, 0.5)
    mass = float(sim.model.host["mass"][0])
    ledger = EnergyLedger(sim)
    entry = ledger.sample()
    assert entry.dissipated_rolling == pytest.approx(0.7 * mass * 0.5**2, rel=0.02)
    assert entry.kinetic < 1e-9 * entry.dissipated_rolling


@pytest.mark.parametrize("law", LAWS)
def test_ledger_closes_while_a_sphere_rolls_to_a_stop(law, device):
    """The balance of a sphere rolled to a stop by the EPSD law closes within 0.1 % every frame
    (measured 0.02 %)."""
    sim = sphere_on_floor(law, device, mu_r=0.3, velocity=(0.5, 0.0, 0.0), spin=0.5 / R)
    ledger = EnergyLedger(sim)
    ledger.sample()
    worst = 0.0
    t_stop = 0.5 / (5.0 / 7.0 * 0.3 * G)
    for _ in range(15):
        sim.run(0.1 * t_stop)
        entry = ledger.sample()
        worst = max(worst, abs(entry.residual_percent))
    print(f"rolling.ledger.{law}.worst_residual_percent {worst:.3g}")
    assert entry.dissipated_rolling > 0.9 * entry.energy_in
    assert worst < 0.1


def test_rolling_model_choices_are_checked():
    with pytest.raises(ValueError, match=r"HertzMindlin.rolling_model must be one of \('epsd', 'constant'\)"):
        HertzMindlin(rolling_model="viscous")
    with pytest.raises(ValueError, match=r"LinearSpringDashpot.rolling_damping .*\[0, 1\]"):
        LinearSpringDashpot(rolling_damping=1.5)
    with pytest.raises(ValueError, match="rolling_damping applies to rolling_model='epsd' only"):
        HertzMindlin(rolling_model="constant", rolling_damping=0.5)
    assert HertzMindlin().rolling_model == "epsd"
    assert HertzMindlin(rolling_model="constant").rolling_damping == 0.0


def tower(law, device, mu_r, **rolling):
    """A sphere balanced on top of another on the floor, nudged sideways at 2 mm/s; x of the top
    sphere after 0.3 s."""
    rock = wd.Material(**ROCK, restitution=0.5, static_friction=0.8, rolling_friction=mu_r)
    scene = wd.Scene()
    scene.add_plane((0, 0, 0), (0, 0, 1), rock)
    scene.add_spheres([(0.0, 0.0, R), (0.0, 0.0, 3.0 * R)], R, rock, velocities=[(0, 0, 0), (2e-3, 0, 0)])
    sim = wd.Simulation(scene, device=device, contact_model=contact_model(law, **rolling))
    sim.run(0.3)
    return sim.positions()[1, 0] - sim.positions()[0, 0]


@pytest.mark.parametrize("law", LAWS)
def test_pair_rolling_springs_hold_a_two_sphere_tower(law, device):
    """Pairs keep their rolling history in the contact rows: a sphere on top of another, nudged,
    stays on top with EPSD rolling friction (mu_r = 0.3): the rolling springs (k_r ~ mu_r^2 R^2
    m g / delta, far above the toppling m g R) hold it within 1e-3 R, where without rolling
    friction it falls off (its offset grows past 0.1 R)."""
    held = tower(law, device, 0.3)
    print(f"rolling.tower.{law}.offset_over_R {held / R:.3g}")
    assert abs(held) < 1e-3 * R
    assert abs(tower(law, device, 0.0)) > 0.1 * R


def on_floor(kind, law, device, *, incline_deg, velocity=(0.0, 0.0, 0.0), spin=0.0, mu_r=0.5):
    """A sphere on a plane floor or on a two-triangle mesh floor (same material), gravity tilted."""
    rock = wd.Material(**ROCK, restitution=0.5, static_friction=0.8, rolling_friction=mu_r)
    theta = math.radians(incline_deg)
    scene = wd.Scene(gravity=(G * math.sin(theta), 0.0, -G * math.cos(theta)))
    if kind == "plane":
        scene.add_plane((0, 0, 0), (0, 0, 1), rock)
    else:
        half = 0.5
        scene.add_mesh((np.array([[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]]),
                        np.array([[0, 1, 2], [0, 2, 3]])), rock)
    mass = 4.0 / 3.0 * math.pi * R**3 * rock.density
    e_star = rock.youngs_modulus / (2.0 * (1.0 - rock.poisson_ratio**2))
    delta = (mass * G * math.cos(theta) / (4.0 / 3.0 * e_star * math.sqrt(R))) ** (2.0 / 3.0)
    scene.add_sphere((0.0, 0.0, R - delta), R, rock, velocity=velocity, angular_velocity=(0.0, spin, 0.0))
    return wd.Simulation(scene, device=device, contact_model=contact_model(law))


@pytest.mark.parametrize("law", LAWS)
def test_mesh_floor_gives_the_plane_floors_rolling_response(law, device):
    """Mesh walls share the contact response (and keep EPSD rolling history per mesh contact): a
    sphere rolled to a stop on a mesh floor stops where it stops on a plane (within 1e-6 m of
    0.036 m) and holds on the 12 deg incline (< 1e-6 m over 0.5 s) as on the plane."""
    ends = {}
    for kind in ("plane", "mesh"):
        sim = on_floor(kind, law, device, incline_deg=0.0, velocity=(0.5, 0.0, 0.0), spin=0.5 / R)
        sim.run(0.25)
        ends[kind] = float(sim.positions()[0, 0])
        still = on_floor(kind, law, device, incline_deg=12.0)
        still.run(0.05)
        x0 = still.positions()[0].copy()
        still.run(0.5)
        moved = float(np.linalg.norm(still.positions()[0] - x0))
        print(f"rolling.{kind}_floor.{law}.incline_displacement_m {moved:.3g}")
        assert moved < 1e-6
    print(f"rolling.mesh_vs_plane.{law}.stop_difference_m {ends['mesh'] - ends['plane']:.3g}")
    assert ends["plane"] == pytest.approx(0.5**2 / (2.0 * 5.0 / 7.0 * 0.5 * G), rel=0.01)
    assert abs(ends["mesh"] - ends["plane"]) < 1e-6


def test_rolling_caps_are_shared_among_the_contacts_of_the_last_step(device):
    """A body's one-step rolling cap is shared among the contacts its contact row holds from the
    last step (particles and planes; ``Solver.count_shares``, from either row layout: the CPU's
    half pairs hold a pair in its lower index's row only). In a settling box the count equals,
    for every particle, its contacts in the contact report taken at the same positions."""
    from test_cell_list import settling_box

    sim = settling_box(device, 0.4)
    sim.step(8000)  # bouncing: 38 pair and 26 plane contacts then
    sim.solver.count_shares(sim.contacts_history)
    shares = sim.solver.share_counts()
    report = sim.contacts()
    expected = np.zeros(sim.model.particle_count, dtype=np.int64)
    np.add.at(expected, report.first, 1)
    np.add.at(expected, report.second[report.kind == "particle"], 1)
    assert (report.kind == "particle").sum() > 20 and (report.kind == "plane").sum() > 10
    assert np.array_equal(shares, expected)
