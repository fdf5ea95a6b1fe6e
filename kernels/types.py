"""Structs shared by the force laws and the contact kernels."""

import warp as wp


@wp.struct
class PairProperties:
    """Interaction constants of one material pair, precomputed once on the host."""

    youngs_modulus_eff: float
    """E* [Pa]: 1/E* = (1-nu_1^2)/E_1 + (1-nu_2^2)/E_2."""
    shear_modulus_eff: float
    """G* [Pa]: 1/G* = (2-nu_1)/G_1 + (2-nu_2)/G_2."""
    damping: float
    """Dimensionless damping coefficient (>= 0) calibrated so that a head-on impact rebounds
    with the pair's restitution: beta for Hertz-Mindlin, zeta for the linear law."""
    static_friction: float
    """Coulomb coefficient mu_s [-]."""
    rolling_friction: float
    """Rolling friction coefficient mu_r [-]."""
    rolling_damping: float
    """Rolling spring-dashpot (EPSD) only: viscous damping ratio eta_r [-] of the rolling
    dashpot, C_r = 2 eta_r sqrt(I_r k_r) (Ai et al. 2011, eq. 19); 0 switches it off."""
    normal_stiffness: float
    """Linear law only: k_n [N/m]; 0 means derived per contact from Hertz at reference_speed."""
    tangential_stiffness_ratio: float
    """Linear law only: k_t / k_n [-]."""
    reference_speed: float
    """Linear law only: impact speed [m/s] at which a derived k_n matches Hertz's peak overlap."""


def pair_properties_of(values: dict) -> PairProperties:
    """A :class:`PairProperties` of a material pair's constants (a contact law's
    ``pair_properties`` dict, SI units)."""
    pair = PairProperties()
    for key, value in values.items():
        setattr(pair, key, float(value))
    return pair


@wp.struct
class NormalResponse:
    """What a normal force law returns for one contact."""

    force: float
    """Normal force magnitude [N], >= 0 (repulsive; never attractive)."""
    elastic_force: float
    """Elastic part of the normal force [N] (before damping and clipping)."""
    secant_stiffness: float
    """F_el / delta [N/m]: the normal spring's secant stiffness (Hertz: 4/3 E* sqrt(R* delta), 2/3
    of the tangent stiffness S_n; linear: k_n), without dividing by the overlap."""
    elastic_energy: float
    """Energy stored by the normal spring [J]."""
    normal_damping: float
    """c_n [N s/m] of the normal dashpot (after :func:`limit_damping`, the value applied)."""
    tangential_stiffness: float
    """k_t or S_t [N/m] for the tangential spring of this contact."""
    tangential_damping: float
    """c_t [N s/m] for the tangential dashpot of this contact."""


@wp.struct
class TangentialResponse:
    """What the tangential (Coulomb-capped spring-dashpot) law returns for one contact."""

    force: wp.vec3
    """Tangential force on the first body [N]."""
    spring: wp.vec3
    """Updated tangential displacement (history) [m], in the current tangent plane."""
    elastic_energy: float
    """Energy stored by the tangential spring [J]."""
    dissipated: float
    """Energy dissipated this step by the tangential dashpot and by sliding [J], from the
    end-of-step velocity estimate (the kernels book the work with the step's final velocities
    instead: see :class:`LossTerms`)."""
    stored_change: float
    """Change this step of the spring's stored energy [J] (before: at the previous step's k_t)."""


@wp.struct
class RollingResponse:
    """What a rolling-resistance law returns for one contact."""

    torque: wp.vec3
    """Rolling torque on the first body [N m] (spring, plus dashpot where one is set)."""
    spring: wp.vec3
    """Updated rolling-spring torque (history) [N m], in the current tangent plane; zero for
    laws without history."""
    elastic_energy: float
    """Energy held by the rolling spring [J]: |M_r|^2 / (2 k_r)."""
    stored_change: float
    """Change of that energy this step [J] (the spring's energy before the step at the previous
    step's stiffness), so that the kernels can book the plastic loss as work minus storage."""


@wp.struct
class ContactResponse:
    """What the shared contact response (normal, tangential, rolling) returns for one contact."""

    normal_force: wp.vec3
    """Normal force on the first body [N] (-F_n n, n from the first body towards the second)."""
    tangential_force: wp.vec3
    """Tangential force on the first body [N]."""
    torque: wp.vec3
    """Torque on the first body about its centre [N m]: lever x F_t plus the rolling torque."""
    rolling_torque: wp.vec3
    """The rolling part of ``torque`` [N m]."""
    spring: wp.vec3
    """Updated tangential displacement [m] (history)."""
    rolling_spring: wp.vec3
    """Updated rolling-spring torque [N m] (history; zero without a rolling spring)."""
    elastic_energy: float
    """Energy held by the normal, tangential and rolling springs [J]."""
    damping_force: wp.vec3
    """The part of ``normal_force`` beyond the elastic force [N] (dashpot and clipping at zero):
    the losses book its work."""
    tangential_stored_change: float
    """Change this step of the tangential spring's stored energy [J]."""
    rolling_stored_change: float
    """Change this step of the rolling spring's stored energy [J] (see RollingResponse)."""
    normal_damping: float
    """c_n applied [N s/m] (after the dashpot cap)."""


@wp.struct
class LossTerms:
    """What one particle's contacts did this step, for the energy books (written by the contact
    kernels, booked by ``book_contact_losses`` after the second half kick).

    The loss of a channel is minus the work its forces do on the particle over the step,
    W = (F . v + tau . omega) dt with v, omega the velocities the particle ends the step with,
    plus the work the walls did on that channel (moving walls, belts), minus what its springs
    stored. In velocity Verlet, F_n . v_n dt is exactly the kinetic energy F_n adds between the
    mid-steps n - 1/2 and n + 1/2, so the booked losses match the kinetic energy the kicks remove
    to within a non-accumulating boundary term; the end-of-step estimate v + dt/2 a_(n-1) that the
    dashpots use overshoots where damping is heavy (restitution 0.01: 3-6x)."""

    normal_force: wp.vec3
    """Sum of the normal dashpot (and clipping) forces on the particle [N]. They act along the
    contact normal, through the centre of a sphere, so they have no torque about it: no term."""
    tangential_force: wp.vec3
    """Sum of the tangential forces [N]."""
    tangential_torque: wp.vec3
    """Their torque [N m]."""
    rolling_torque: wp.vec3
    """Sum of the rolling torques [N m]."""
    wall_power: wp.vec3
    """Power [W] the walls' surface velocities put into the (normal, tangential, rolling) forces:
    F . v_wall and tau_r . omega_wall, summed over mesh contacts."""
    stored_tangential: float
    """Change of the tangential springs' energy this step [J] (half of each pair's per side)."""
    stored_rolling: float
    """Change of the rolling springs' energy this step [J] (half of each pair's per side)."""


@wp.struct
class ContactSummary:
    """Per-particle digest of the current contacts, written by the report kernels instead of (or
    besides) one record per contact: what the start-up overlap check needs, at a few bytes per
    particle (a full report holds ~36 bytes per row column). Arrays of particle_count, zeroed
    before the launches, which only raise or add to them; empty arrays: no digest.

    Pairs: in the full layout each side digests the pair from its own row; with half pairs the
    lower index's thread digests it for both (see :mod:`.contacts`)."""

    deepest: wp.array(dtype=float)
    """Largest overlap over the smaller radius [-] of the particle's contacts."""
    deepest_partner: wp.array(dtype=wp.int32)
    """That contact's partner: a particle j, plane p as particle_count + p, mesh wall w as
    ``wall_partner_base`` + w."""
    deep_overlap: wp.array(dtype=float)
    """Largest overlap [m] of its contacts deeper than ``tolerance`` (0 if none)."""
    deep_count: wp.array(dtype=wp.int32)
    """Its contacts deeper than ``tolerance``, each pair counted once (by its lower index)."""
    stored: wp.array(dtype=float)
    """Elastic energy [J] its contacts hold (a pair's energy counts for both particles)."""
    elastic: wp.array(dtype=float)
    """Its share of the elastic energy [J]: half of each pair's, all of each wall contact's (the
    shares sum to the energy the contacts hold)."""
    tolerance: float
    """Overlap over the smaller radius [-] above which a contact is deep."""
    wall_partner_base: int
    """particle_count + plane_count: mesh wall w is partner wall_partner_base + w."""
