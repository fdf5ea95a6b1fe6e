"""Time integration: velocity Verlet (kick-drift-kick), as LAMMPS's nve/sphere does.

Contact forces are evaluated at the drifted positions with the half-step velocities.
"""

import warp as wp

from .alarms import ALARM_UNSTABLE


@wp.kernel(enable_backward=False)
def integrate_kick_drift(
    positions: wp.array(dtype=wp.vec3),
    position_residuals: wp.array(dtype=wp.vec3),
    velocities: wp.array(dtype=wp.vec3),
    angular_velocities: wp.array(dtype=wp.vec3),
    orientations: wp.array(dtype=wp.quat),
    forces: wp.array(dtype=wp.vec3),
    torques: wp.array(dtype=wp.vec3),
    inv_mass: wp.array(dtype=float),
    inv_inertia: wp.array(dtype=float),
    active: wp.array(dtype=wp.int32),
    gravity: wp.vec3,
    dt: float,
    velocity_estimates: wp.array(dtype=wp.vec3),
    angular_velocity_estimates: wp.array(dtype=wp.vec3),
):
    """First half kick of v and omega with the last forces, then a full drift of x and q.

    Also writes v and omega extrapolated to the end of the step with the last accelerations
    (v_n + dt a_n). Dashpots use them, which keeps velocity-dependent forces second order in dt
    and the dissipated energy consistent with the kinetic energy the kicks remove.
    """
    i = wp.tid()
    if active[i] == 0:
        return
    im = inv_mass[i]
    g = gravity
    if im == 0.0:
        g = wp.vec3(0.0)
    v = velocities[i] + (0.5 * dt) * (forces[i] * im + g)
    w = angular_velocities[i] + (0.5 * dt) * (torques[i] * inv_inertia[i])
    velocities[i] = v
    angular_velocities[i] = w
    velocity_estimates[i] = v + (0.5 * dt) * (forces[i] * im + g)
    angular_velocity_estimates[i] = w + (0.5 * dt) * (torques[i] * inv_inertia[i])
    # Compensated drift (Fast2Sum): the float32 round-off of x + dt v is kept in
    # position_residuals, so steps far smaller than the spacing of float32 numbers at x
    # (stiff steel at rest; scenes 1 km from the origin) are not lost or biased.
    x = positions[i]
    y = position_residuals[i] + dt * v
    t = x + y
    position_residuals[i] = y - (t - x)
    positions[i] = t
    q = orientations[i]
    dq = wp.quat(w[0], w[1], w[2], 0.0) * q
    orientations[i] = wp.normalize(q + dq * (0.5 * dt))


@wp.kernel(enable_backward=False)
def integrate_kick(
    positions: wp.array(dtype=wp.vec3),
    velocities: wp.array(dtype=wp.vec3),
    angular_velocities: wp.array(dtype=wp.vec3),
    forces: wp.array(dtype=wp.vec3),
    torques: wp.array(dtype=wp.vec3),
    inv_mass: wp.array(dtype=float),
    inv_inertia: wp.array(dtype=float),
    active: wp.array(dtype=wp.int32),
    gravity: wp.vec3,
    dt: float,
    speed_limit: float,
    alarms: wp.array(dtype=wp.int32),
):
    """Second half kick with the new forces; flags the first particle that is non-finite or too fast."""
    i = wp.tid()
    if active[i] == 0:
        return
    im = inv_mass[i]
    g = gravity
    if im == 0.0:
        g = wp.vec3(0.0)
    v = velocities[i] + (0.5 * dt) * (forces[i] * im + g)
    w = angular_velocities[i] + (0.5 * dt) * (torques[i] * inv_inertia[i])
    velocities[i] = v
    angular_velocities[i] = w
    x = positions[i]
    finite = wp.isfinite(x) and wp.isfinite(v) and wp.isfinite(w)
    if not finite or wp.length(v) > speed_limit:
        wp.atomic_min(alarms, ALARM_UNSTABLE, i)
