"""Rolling resistance: two laws, chosen per scene (``ContactModel(rolling_model=...)``).

* ``"constant"``: a constant directional torque (EDEM type A; Ai et al. 2011, model A).
* ``"epsd"``: an elastic-plastic spring-dashpot with per-contact history (EDEM type C; Ai, Chen,
  Rotter & Ooi 2011, Powder Technol. 206, 269-282, model C, eqs. 16-21; LIGGGHTS
  ``rolling_friction epsd2``). Unlike the constant torque it holds a static moment, so a sphere
  on a slope flatter than the rolling limit stays put and a stopped sphere does not roll back.
"""

import warp as wp

from .tangential import rotate_into_tangent_plane
from .types import RollingResponse

ROLLING_STIFFNESS_FACTOR = wp.constant(2.25)
"""k_r = 2.25 k_n mu_r^2 R_r^2 (Ai et al. 2011, eq. 16; LIGGGHTS epsd2 uses the same form)."""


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
    inv_inertia_sum = n_1/I_1 + n_2/I_2 with n_k the number of contacts body k had in the last
    step, at least one (each body's cap is shared among its contacts, else several capped torques
    together overshoot and chatter). That cap is what stops a rolling sphere without reversing its spin or chattering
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


@wp.func
def inverse_rolling_inertia(inv_inertia: float, mass: float, radius: float) -> float:
    """1 / (I + m r^2) [1/(kg m^2)]: one body's term of the EPSD dashpot's equivalent inertia,
    1/I_r = 1/(I_1 + m_1 r_1^2) + 1/(I_2 + m_2 r_2^2) (Ai et al. 2011, eq. 20; a wall adds no term),
    from its inverse inertia [1/(kg m^2)], mass [kg] and radius [m]. Written (1/I) / (1 + m r^2 / I):
    one division, and 0 for a body whose inverse inertia is 0."""
    return inv_inertia / (1.0 + mass * (radius * radius * inv_inertia))


@wp.func
def rolling_spring_stiffness(normal_stiffness: float, rolling_friction: float, radius: float) -> float:
    """k_r [N m/rad] = 2.25 k_n mu_r^2 R_r^2 (Ai et al. 2011, eq. 16), k_n [N/m] the normal stiffness."""
    return ROLLING_STIFFNESS_FACTOR * normal_stiffness * rolling_friction * rolling_friction * radius * radius


@wp.func
def rolling_spring_torque(
    spring_old: wp.vec3,
    normal: wp.vec3,
    relative_angular_velocity: wp.vec3,
    dt: float,
    stiffness: float,
    stiffness_before: float,
    normal_force: float,
    rolling_friction: float,
    radius: float,
    damping: float,
) -> RollingResponse:
    """Elastic-plastic spring-dashpot rolling torque (EDEM type C; Ai et al. 2011, model C).

    The spring torque M_k [N m] is history: rotated into the current tangent plane (keeping its
    length, like the tangential spring), then M_k -= k_r dtheta_r (eq. 17) with dtheta_r =
    omega_r dt the relative rolling rotation of this step [rad] (``relative_angular_velocity``
    omega_r [rad/s] = omega_1 - omega_2 at mid-step, twisting removed). A dashpot adds
    M_d = -C_r omega_r (eq. 19; ``damping`` C_r [N m s/rad], 0 for none). Where the total exceeds
    the plastic limit M_max = mu_r R_r F_n (eq. 18) it is scaled to M_max and the spring takes all
    of it (the dashpot is off while fully mobilised: eq. 21 with f = 0). Capping the total, as the
    tangential law caps spring plus dashpot at Coulomb's limit, keeps a dashpot that wakes up when
    F_n grows by a little from braking a fast-rolling sphere by more than M_max.
    ``stiffness`` k_r [N m/rad] now, ``stiffness_before`` at the
    previous step's overlap (Hertz's k_r changes with the overlap; the stored energy is booked
    at each). ``dt = 0`` evaluates the torque without advancing the history.
    """
    spring = rotate_into_tangent_plane(spring_old, normal)
    rolling = relative_angular_velocity - normal * wp.dot(normal, relative_angular_velocity)
    stored_before = float(0.0)
    if stiffness_before > 0.0:
        stored_before = 0.5 * wp.dot(spring, spring) / stiffness_before
    spring = spring - rolling * (stiffness * dt)
    torque = spring - rolling * damping
    limit = rolling_friction * radius * normal_force
    magnitude = wp.length(torque)
    if magnitude > limit:
        # fully mobilised: spring and dashpot together carry mu_r R_r F_n, all of it in the spring
        if magnitude > 0.0:
            torque = torque * (limit / magnitude)
        if dt > 0.0:  # an evaluation without a step (reports) leaves the spring as stored
            spring = torque
    r = RollingResponse()
    r.torque = torque
    r.spring = spring
    r.elastic_energy = float(0.0)
    if stiffness > 0.0:
        r.elastic_energy = 0.5 * wp.dot(spring, spring) / stiffness
    r.stored_change = r.elastic_energy - stored_before
    return r
