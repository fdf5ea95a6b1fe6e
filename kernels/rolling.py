"""Rolling resistance."""

import warp as wp


@wp.func
def rolling_resistance_torque(
    relative_angular_velocity: wp.vec3,
    normal: wp.vec3,
    normal_force: float,
    rolling_friction: float,
    lever: float,
    inv_inertia_sum: float,
    dt: float,
) -> wp.vec3:
    """Constant directional torque (EDEM rolling model type A; Ai et al. 2011, model A).

    tau = -mu_r F_n R omega_r / |omega_r| on the first body, with omega_r the relative angular
    velocity in the tangent plane (twisting excluded). The magnitude is capped so that one step
    cannot reverse omega_r: |tau| <= |omega_r| / (inv_inertia_sum dt), where the caller passes
    inv_inertia_sum = n_1/I_1 + n_2/I_2 with n_k the number of contacts body k may have (each
    body's cap is shared among its contacts, else several capped torques together overshoot and
    chatter). That cap is what stops a rolling sphere without reversing its spin or chattering
    about zero. ``dt = 0`` applies no cap.
    """
    rolling = relative_angular_velocity - normal * wp.dot(normal, relative_angular_velocity)
    speed = wp.length(rolling)
    if speed < 1.0e-20:
        return wp.vec3(0.0)
    magnitude = rolling_friction * normal_force * lever
    if dt > 0.0:
        magnitude = wp.min(magnitude, speed / (inv_inertia_sum * dt))
    return rolling * (-magnitude / speed)
