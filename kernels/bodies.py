"""Rigid multi-sphere bodies (clumps): integration, and the links between bodies and their spheres.

Translation is velocity Verlet, as for spheres. Rotation is the symplectic, time-reversible
splitting of Dullweber, Leimkuhler & McLachlan (J. Chem. Phys. 107, 5840, 1997): the torque
kicks the body-frame angular momentum, and the free rotation over a step is composed of exact
rotations about the principal axes, x(h/2) y(h/2) z(h) y(h/2) x(h/2). It keeps |L| exactly, the
quaternion unit, and the kinetic energy of a torque-free asymmetric body without drift.
"""

import warp as wp

from .alarms import ALARM_UNSTABLE
from .integrate import acceleration, compensated_drift, estimate_record, runaway


@wp.struct
class Rotation:
    orientation: wp.quat
    """Body-to-world rotation."""
    momentum: wp.vec3d
    """Angular momentum in the body frame [kg m^2/s], float64: the same small rotation repeats
    every step, so float32 round-off in it would bias |L| (measured: 5e-4 over 10,000 steps)."""


@wp.func
def rotate_about_body_axis(r: Rotation, axis: int, angle: wp.float64) -> Rotation:
    """Turn the body by ``angle`` about its principal axis ``axis``; L stays fixed in the world."""
    c = wp.cos(angle)
    s = wp.sin(angle)
    m = r.momentum
    a = (axis + 1) % 3
    b = (axis + 2) % 3
    out = Rotation()
    out.momentum = m
    out.momentum[a] = c * m[a] + s * m[b]
    out.momentum[b] = c * m[b] - s * m[a]
    half = wp.float64(0.5) * angle
    e = wp.vec3(0.0)
    e[axis] = float(wp.sin(half))
    turn = wp.quat(e[0], e[1], e[2], float(wp.cos(half)))
    out.orientation = wp.normalize(r.orientation * turn)
    return out


@wp.func
def free_rotation(r: Rotation, inertia: wp.vec3, h: float) -> Rotation:
    """Torque-free rotation over h [s] by the symmetric principal-axis splitting."""
    half = wp.float64(0.5) * wp.float64(h)
    r = rotate_about_body_axis(r, 0, half * r.momentum[0] / wp.float64(inertia[0]))
    r = rotate_about_body_axis(r, 1, half * r.momentum[1] / wp.float64(inertia[1]))
    r = rotate_about_body_axis(r, 2, wp.float64(h) * r.momentum[2] / wp.float64(inertia[2]))
    r = rotate_about_body_axis(r, 1, half * r.momentum[1] / wp.float64(inertia[1]))
    r = rotate_about_body_axis(r, 0, half * r.momentum[0] / wp.float64(inertia[0]))
    return r


@wp.func
def world_angular_velocity(q: wp.quat, momentum: wp.vec3, inertia: wp.vec3) -> wp.vec3:
    return wp.quat_rotate(q, wp.cw_div(momentum, inertia))


@wp.kernel(enable_backward=False)
def integrate_bodies_kick_drift(
    positions: wp.array(dtype=wp.vec3),
    position_residuals: wp.array(dtype=wp.vec3),
    velocities: wp.array(dtype=wp.vec3),
    angular_momenta: wp.array(dtype=wp.vec3),
    angular_velocities: wp.array(dtype=wp.vec3),
    orientations: wp.array(dtype=wp.quat),
    forces: wp.array(dtype=wp.vec3),
    torques: wp.array(dtype=wp.vec3),
    inv_mass: wp.array(dtype=float),
    inertia: wp.array(dtype=wp.vec3),
    active: wp.array(dtype=wp.int32),
    gravity: wp.vec3,
    dt: float,
    velocity_estimates: wp.array(dtype=wp.vec3),
    angular_velocity_estimates: wp.array(dtype=wp.vec3),
):
    """Half kick with the last loads, drift, and end-of-step velocity estimates (for dashpots).

    The body-frame angular momentum is the state variable; the world angular velocity is
    derived from it (never converted back, which would accumulate round-off).
    """
    b = wp.tid()
    if active[b] == 0:
        return
    a = acceleration(forces[b], inv_mass[b], gravity)
    v = velocities[b] + (0.5 * dt) * a
    velocities[b] = v
    velocity_estimates[b] = v + (0.5 * dt) * a
    compensated_drift(positions, position_residuals, b, dt * v)  # as for spheres

    inertia_b = inertia[b]
    q = orientations[b]
    r = Rotation()
    r.orientation = q
    r.momentum = wp.vec3d(angular_momenta[b] + (0.5 * dt) * wp.quat_rotate_inv(q, torques[b]))
    r = free_rotation(r, inertia_b, dt)
    momentum = wp.vec3(r.momentum)
    orientations[b] = r.orientation
    angular_momenta[b] = momentum
    angular_velocities[b] = world_angular_velocity(r.orientation, momentum, inertia_b)
    kicked = momentum + (0.5 * dt) * wp.quat_rotate_inv(r.orientation, torques[b])
    angular_velocity_estimates[b] = world_angular_velocity(r.orientation, kicked, inertia_b)


@wp.kernel(enable_backward=False)
def integrate_bodies_kick(
    positions: wp.array(dtype=wp.vec3),
    velocities: wp.array(dtype=wp.vec3),
    angular_momenta: wp.array(dtype=wp.vec3),
    angular_velocities: wp.array(dtype=wp.vec3),
    orientations: wp.array(dtype=wp.quat),
    forces: wp.array(dtype=wp.vec3),
    torques: wp.array(dtype=wp.vec3),
    inv_mass: wp.array(dtype=float),
    inertia: wp.array(dtype=wp.vec3),
    active: wp.array(dtype=wp.int32),
    gravity: wp.vec3,
    dt: float,
    speed_limit: float,
    alarms: wp.array(dtype=wp.int32),
):
    """Second half kick with the new loads; flags the first non-finite or too fast body."""
    b = wp.tid()
    if active[b] == 0:
        return
    v = velocities[b] + (0.5 * dt) * acceleration(forces[b], inv_mass[b], gravity)
    velocities[b] = v
    q = orientations[b]
    inertia_b = inertia[b]
    momentum = angular_momenta[b] + (0.5 * dt) * wp.quat_rotate_inv(q, torques[b])
    angular_momenta[b] = momentum
    w = world_angular_velocity(q, momentum, inertia_b)
    angular_velocities[b] = w
    if runaway(positions[b], v, w, speed_limit):
        wp.atomic_min(alarms, ALARM_UNSTABLE, b)


@wp.kernel(enable_backward=False)
def scatter_bodies_to_spheres(
    sphere_body: wp.array(dtype=wp.int32),
    body_active: wp.array(dtype=wp.int32),
    sphere_offset: wp.array(dtype=wp.vec3),
    body_positions: wp.array(dtype=wp.vec3),
    body_position_residuals: wp.array(dtype=wp.vec3),
    body_velocities: wp.array(dtype=wp.vec3),
    body_angular_velocities: wp.array(dtype=wp.vec3),
    body_orientations: wp.array(dtype=wp.quat),
    body_velocity_estimates: wp.array(dtype=wp.vec3),
    body_angular_velocity_estimates: wp.array(dtype=wp.vec3),
    with_estimates: int,
    sphere_positions: wp.array(dtype=wp.vec3),
    sphere_position_residuals: wp.array(dtype=wp.vec3),
    sphere_velocities: wp.array(dtype=wp.vec3),
    sphere_angular_velocities: wp.array(dtype=wp.vec3),
    sphere_orientations: wp.array(dtype=wp.quat),
    sphere_velocity_estimates: wp.array(dtype=wp.vec4),
    sphere_angular_velocity_estimates: wp.array(dtype=wp.vec4),
):
    """Place each component sphere from its body: x = X + R(q) r_body, v = V + omega x r.

    Spheres of inactive bodies (factory slots not yet filled, removed clumps) stay parked."""
    s = wp.tid()
    b = sphere_body[s]
    if b < 0:
        return
    if body_active[b] == 0:
        return
    q = body_orientations[b]
    arm = wp.quat_rotate(q, sphere_offset[s])
    w = body_angular_velocities[b]
    x = body_positions[b]
    t = x + arm
    sphere_positions[s] = t
    sphere_position_residuals[s] = body_position_residuals[b] + (arm - (t - x))
    sphere_velocities[s] = body_velocities[b] + wp.cross(w, arm)
    sphere_angular_velocities[s] = w
    sphere_orientations[s] = q
    if with_estimates != 0:
        w_est = body_angular_velocity_estimates[b]
        # estimate records (integrate.estimate_record): the velocities are the clump's, the fourth
        # components stay as the spheres' kick-drift of this step wrote them (the clump's mass, and
        # 1/I or the rolling caps' share)
        sphere_velocity_estimates[s] = estimate_record(body_velocity_estimates[b] + wp.cross(w_est, arm),
                                                       sphere_velocity_estimates[s][3])
        sphere_angular_velocity_estimates[s] = estimate_record(w_est, sphere_angular_velocity_estimates[s][3])


@wp.kernel(enable_backward=False)
def gather_sphere_loads(
    body_active: wp.array(dtype=wp.int32),
    body_first_sphere: wp.array(dtype=wp.int32),
    body_sphere_count: wp.array(dtype=wp.int32),
    body_positions: wp.array(dtype=wp.vec3),
    sphere_positions: wp.array(dtype=wp.vec3),
    sphere_forces: wp.array(dtype=wp.vec3),
    sphere_torques: wp.array(dtype=wp.vec3),
    body_forces: wp.array(dtype=wp.vec3),
    body_torques: wp.array(dtype=wp.vec3),
):
    """Sum the contact loads of each body's spheres at its centre of mass (one thread per body)."""
    b = wp.tid()
    if body_active[b] == 0:
        body_forces[b] = wp.vec3(0.0)
        body_torques[b] = wp.vec3(0.0)
        return
    x = body_positions[b]
    force = wp.vec3(0.0)
    torque = wp.vec3(0.0)
    first = body_first_sphere[b]
    for s in range(first, first + body_sphere_count[b]):
        f = sphere_forces[s]
        force = force + f
        torque = torque + sphere_torques[s] + wp.cross(sphere_positions[s] - x, f)
    body_forces[b] = force
    body_torques[b] = torque
