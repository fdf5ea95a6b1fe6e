"""Tangential contact force: a history spring and dashpot capped at Coulomb's limit."""

import warp as wp

from .types import TangentialResponse


@wp.func
def rotate_into_tangent_plane(spring: wp.vec3, normal: wp.vec3) -> wp.vec3:
    """Project a stored tangential displacement [m] onto the current tangent plane, keeping its
    length (one square root: the ratio of the squared lengths; a projection shorter than 1e-18 m,
    whose square float32 no longer resolves, is dropped)."""
    projected = spring - normal * wp.dot(normal, spring)
    projected_sq = wp.dot(projected, projected)
    if projected_sq > 1.0e-36:
        return projected * wp.sqrt(wp.dot(spring, spring) / projected_sq)
    return wp.vec3(0.0)


@wp.func
def tangential_spring_force(
    spring_old: wp.vec3,
    normal: wp.vec3,
    slip: wp.vec3,
    tangential_velocity: wp.vec3,
    dt: float,
    stiffness: float,
    damping: float,
    normal_force: float,
    friction: float,
    stiffness_before: float,
) -> TangentialResponse:
    """Mindlin no-slip tangential force with Coulomb truncation (Cundall & Strack 1979; EDEM manual).

    delta_t += slip (the tangential displacement of this step [m], after rotating delta_t into the
    current tangent plane), F_t = -k_t delta_t - c_t v_t, and where |F_t| > mu_s F_n the force is
    scaled to mu_s F_n and the spring reset to -F_t / k_t (sliding: the dashpot does no work),
    shortened to no more than its stretch before the reset. Without that limit a heavily damped
    contact that opens with c_n d(delta)/dt >> k_n delta (restitution 0.01, the dashpot capped at
    m/dt) had its spring reset to mu_s F_n / k_t of that dashpot force, 100x its stretch, storing
    energy the contact never received (found by the energy ledger: 5-10 % of the energy put in).
    ``v_t`` [m/s] is the tangential velocity at the end of the step; ``dt`` [s] only weighs the
    dissipated power. A zero slip and dt evaluate the force without advancing the history: the
    force is capped, the spring (and the elastic energy reported) stays as stored, since the
    dashpot part at the evaluation's velocities is not what the step applied.

    ``stiffness_before`` is k_t at the previous step's overlap. Hertz-Mindlin's k_t grows with
    sqrt(overlap), so the stored 1/2 k_t |delta_t|^2 changes with the overlap although the
    tangential force does no work; ``dissipated`` books that change too (it may be negative), so
    that kinetic + elastic + dissipated energy balances step by step.
    """
    spring = rotate_into_tangent_plane(spring_old, normal)
    stored_before = 0.5 * stiffness_before * wp.dot(spring, spring)
    spring = spring + slip
    force = -stiffness * spring - damping * tangential_velocity
    limit = friction * normal_force
    magnitude_sq = wp.dot(force, force)
    if magnitude_sq > limit * limit:  # |F_t| > mu_s F_n (limit >= 0): a root only where it slides
        magnitude = wp.sqrt(magnitude_sq)
        if magnitude > 0.0:
            force = force * (limit / magnitude)
        else:
            force = wp.vec3(0.0)
        if dt > 0.0:  # an evaluation without a step (dt = 0: reports) leaves the spring as stored
            stretch = wp.length(spring)
            if stiffness > 0.0:
                spring = -force / stiffness
            else:
                spring = wp.vec3(0.0)
            # the spring takes the sliding force, but never more stretch than it had: the
            # dashpot's share of the force is not elastic
            reset = wp.length(spring)
            if reset > stretch:
                spring = spring * (stretch / reset)
    r = TangentialResponse()
    r.force = force
    r.spring = spring
    r.elastic_energy = 0.5 * stiffness * wp.dot(spring, spring)
    r.stored_change = r.elastic_energy - stored_before
    r.dissipated = -wp.dot(force, tangential_velocity) * dt - r.stored_change
    return r
