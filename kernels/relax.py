"""Gentle release of particles created overlapping: their speed is capped until they separate."""

import warp as wp


@wp.kernel(enable_backward=False)
def cap_relaxing_speed(
    velocities: wp.array(dtype=wp.vec3),
    angular_velocities: wp.array(dtype=wp.vec3),
    mass: wp.array(dtype=float),
    inv_inertia: wp.array(dtype=float),
    radius: wp.array(dtype=float),
    speed_caps: wp.array(dtype=float),
    dissipated: wp.array(dtype=wp.vec3d),
):
    """For held particles (``speed_caps[i]`` > 0, 0 for the others): |v| <= speed_caps[i] and
    |omega| r <= speed_caps[i] [m/s].

    The kinetic energy removed is booked as normal-damping loss (slot 0 of ``dissipated``), so
    the energy balance still closes while an initial overlap's stored energy is let out slowly.
    """
    i = wp.tid()
    speed_cap = speed_caps[i]
    if speed_cap <= 0.0:
        return
    v = velocities[i]
    w = angular_velocities[i]
    removed = float(0.0)
    speed = wp.length(v)
    if speed > speed_cap:
        v_new = v * (speed_cap / speed)
        removed += 0.5 * mass[i] * (wp.dot(v, v) - wp.dot(v_new, v_new))
        velocities[i] = v_new
    spin_cap = speed_cap / radius[i]
    spin = wp.length(w)
    if spin > spin_cap:
        w_new = w * (spin_cap / spin)
        removed += 0.5 * (wp.dot(w, w) - wp.dot(w_new, w_new)) / inv_inertia[i]
        angular_velocities[i] = w_new
    if removed > 0.0:
        dissipated[i] = dissipated[i] + wp.vec3d(wp.float64(removed), wp.float64(0.0), wp.float64(0.0))
