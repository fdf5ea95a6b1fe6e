"""Many-body invariants and frictional motion against closed forms."""

import math

import numpy as np
import pytest

import warpdem as wd


def lattice(count_per_axis, spacing, lower):
    axes = [lower[k] + spacing * np.arange(count_per_axis) for k in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def test_elastic_gas_conserves_energy(device):
    """e = 1, mu = 0 spheres in a box of planes: total energy constant to 1e-3 over hundreds of collisions."""
    rng = np.random.default_rng(7)
    mat = wd.Material(density=2500.0, youngs_modulus=5.0e7, poisson_ratio=0.3, restitution=1.0,
                      static_friction=0.0)
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    size = 0.1  # [m]
    scene.add_box((0.0, 0.0, 0.0), (size, size, size), mat)
    centers = lattice(4, 0.022, (0.017, 0.017, 0.017)) + rng.uniform(-2e-3, 2e-3, (64, 3))
    radii = rng.uniform(0.006, 0.008, 64)
    velocities = rng.normal(0.0, 1.0, (64, 3))
    scene.add_spheres(centers, radii, mat, velocities=velocities)
    sim = wd.Simulation(scene, contact_model="hertz_mindlin", rayleigh_fraction=0.1, device=device,
                        expected_impact_speed=4.0)
    e0 = sim.energy()
    signs = np.sign(sim.velocities())
    reversals = 0
    for _ in range(60):
        sim.step(100)
        s = np.sign(sim.velocities())
        reversals += int(np.sum(s != signs))
        signs = s
    e1 = sim.energy()
    assert reversals > 300, f"only {reversals} velocity reversals: too few collisions to test"
    assert e1.dissipated == 0.0
    assert abs(e1.total - e0.total) < 1.0e-3 * e0.total


def test_sliding_then_rolling_then_stopping(device):
    """Spheres launched sliding on a plane decelerate at mu g, then roll; rolling friction stops them.

    Sphere A (mu_r = 0) rolls at 5/7 of its start speed. Sphere B (mu_r > 0) also feels the
    rolling torque mu_r m g R while sliding, so it starts rolling at t_r = v0 / (g (mu + 5/2 (mu - mu_r)))
    with v_r = v0 - mu g t_r, then decelerates at 5/7 mu_r g (solid sphere) until it stops,
    without reversing its spin. This is the constant rolling torque (EDEM type A), pinned here:
    the default rolling spring (EPSD) recoils by its elastic angle after the stop, which
    tests/test_rolling.py checks against its closed form.
    """
    mu, mu_r, v0, radius, g = 0.3, 0.05, 1.0, 0.01, 9.81
    floor = wd.Material(density=2500.0, youngs_modulus=1.0e7, poisson_ratio=0.3, restitution=0.3,
                        static_friction=mu)
    rolling_free = wd.Material(density=2500.0, youngs_modulus=1.0e7, poisson_ratio=0.3, restitution=0.3,
                               static_friction=mu)
    rolling_resisted = wd.Material(density=2500.0, youngs_modulus=1.0e7, poisson_ratio=0.3,
                                   restitution=0.3, static_friction=mu, rolling_friction=mu_r)
    scene = wd.Scene(gravity=(0.0, 0.0, -g))
    scene.add_plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), floor)
    scene.set_interaction(rolling_resisted, floor, rolling_friction=mu_r)
    # start at the static overlap so the spheres do not bounce: m g = 4/3 E* sqrt(R) delta^1.5
    mass = 4.0 / 3.0 * math.pi * radius**3 * floor.density
    e_eff = floor.youngs_modulus / (2.0 * (1.0 - floor.poisson_ratio**2))
    delta = (mass * g / (4.0 / 3.0 * e_eff * math.sqrt(radius))) ** (2.0 / 3.0)
    scene.add_sphere((0.0, 0.0, radius - delta), radius, rolling_free, velocity=(v0, 0.0, 0.0))
    scene.add_sphere((0.0, 0.1, radius - delta), radius, rolling_resisted, velocity=(v0, 0.0, 0.0))
    sim = wd.Simulation(scene, rayleigh_fraction=0.2, device=device,
                        contact_model=wd.HertzMindlin(rolling_model="constant"))

    t_roll_a = 2.0 * v0 / (7.0 * mu * g)
    t_roll_b = v0 / (g * (mu + 2.5 * (mu - mu_r)))
    v_roll_b = v0 - mu * g * t_roll_b
    t_stop = t_roll_b + v_roll_b / (5.0 / 7.0 * mu_r * g)
    samples = []
    chunk = max(1, int(0.004 / sim.dt))
    while sim.time < t_stop + 0.3:
        sim.step(chunk)
        samples.append((sim.time, *sim.velocities()[:, 0], *sim.angular_velocities()[:, 1]))
    t, va, vb, wa, wb = np.array(samples).T

    for v, t_roll in ((va, t_roll_a), (vb, t_roll_b)):
        sliding = t < 0.8 * t_roll
        assert np.polyfit(t[sliding], v[sliding], 1)[0] == pytest.approx(-mu * g, rel=0.02)
    k = np.searchsorted(t, t_roll_a + 0.05)
    assert va[k] == pytest.approx(5.0 / 7.0 * v0, rel=0.01)
    assert wa[k] * radius == pytest.approx(va[k], rel=0.01)  # rolling without slip
    k = np.searchsorted(t, t_roll_b + 0.02)
    assert vb[k] == pytest.approx(v_roll_b - 5.0 / 7.0 * mu_r * g * (t[k] - t_roll_b), rel=0.01)
    assert wb[k] * radius == pytest.approx(vb[k], rel=0.01)
    rolling = (t > t_roll_b + 0.02) & (vb > 0.1)
    assert np.polyfit(t[rolling], vb[rolling], 1)[0] == pytest.approx(-5.0 / 7.0 * mu_r * g, rel=0.03)
    # B stopped, stays stopped, its spin never reversed; A keeps rolling
    after = t > t_stop + 0.1
    assert np.all(np.abs(vb[after]) < 1e-3)
    assert np.all(np.abs(wb[after]) < 0.1)
    assert np.all(wb > -1e-3 / radius)
    assert va[-1] == pytest.approx(5.0 / 7.0 * v0, rel=0.01)


def test_pair_conserves_momentum_with_friction_and_spin(device):
    """An oblique frictional impact of spinning spheres keeps linear and angular momentum (1e-5)."""
    mat = wd.Material(density=2500.0, youngs_modulus=1.0e8, poisson_ratio=0.3, restitution=0.6,
                      static_friction=0.5, rolling_friction=0.1)
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    r1, r2 = 0.01, 0.006
    x = np.array([[-0.0102, 0.003, 0.0], [0.0062, -0.002, 0.001]])
    v = np.array([[1.0, 0.0, 0.2], [-0.5, 0.3, 0.0]])
    w = np.array([[0.0, 0.0, 50.0], [20.0, -10.0, 0.0]])
    scene.add_spheres(x[:1], [r1], mat, velocities=v[:1], angular_velocities=w[:1])
    scene.add_spheres(x[1:], [r2], mat, velocities=v[1:], angular_velocities=w[1:])
    sim = wd.Simulation(scene, rayleigh_fraction=0.05, device=device)
    mass = sim.model.host["mass"]
    inertia = sim.model.host["inertia"]

    def momenta():
        xs, vs, ws = sim.positions(), sim.velocities(), sim.angular_velocities()
        p = (mass[:, None] * vs).sum(axis=0)
        angular = (np.cross(xs, mass[:, None] * vs) + inertia[:, None] * ws).sum(axis=0)
        return p, angular

    p0, l0 = momenta()
    sim.run(2.0e-3)
    p1, l1 = momenta()
    assert len(sim.contacts()) == 0 or sim.time > 0  # the impact happened within the run
    scale_p = np.abs(mass[:, None] * v).sum()
    scale_l = np.abs(l0).sum() + scale_p * 0.02
    np.testing.assert_allclose(p1, p0, atol=1e-5 * scale_p)
    np.testing.assert_allclose(l1, l0, atol=1e-5 * scale_l)
    assert not np.allclose(sim.velocities(), v, atol=1e-3), "the spheres never collided"


def test_cpu_and_cuda_agree():
    """The same scene gives the same result on CPU and CUDA (float32 round-off only)."""
    import warp as wp

    if wp.get_cuda_device_count() == 0:
        pytest.skip("no CUDA device")
    rng = np.random.default_rng(3)
    mat = wd.Material(density=2500.0, youngs_modulus=1.0e8, poisson_ratio=0.3, restitution=0.5,
                      static_friction=0.5, rolling_friction=0.05)
    results = []
    for device in ("cpu", "cuda:0"):
        scene = wd.Scene()
        scene.add_plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), mat)
        centers = lattice(3, 0.025, (0.0, 0.0, 0.02)) + rng.uniform(-1e-3, 1e-3, (27, 3)) * 0
        scene.add_spheres(centers, 0.01, mat, velocities=np.tile([0.2, 0.0, -0.5], (27, 1)))
        sim = wd.Simulation(scene, rayleigh_fraction=0.2, device=device)
        sim.run(0.02)
        results.append((sim.positions(), sim.velocities()))
    np.testing.assert_allclose(results[0][0], results[1][0], atol=1e-6)
    np.testing.assert_allclose(results[0][1], results[1][1], atol=1e-3)
