"""Normal contact force laws.

Each law is a ``@wp.func`` with the same signature::

    law(overlap, approach_speed, radius_eff, mass_eff, props) -> NormalResponse

``overlap`` delta [m] > 0, ``approach_speed`` d(delta)/dt [m/s] (> 0 while closing),
``radius_eff`` R* [m], ``mass_eff`` m* [kg], ``props`` the pair's :class:`PairProperties`.
The returned force is clipped at zero (a contact never pulls); the damping coefficient in
``props`` is calibrated on the host for that clipping (see ``warpdem.contact_models``), so the
measured restitution equals the requested one.

To add a law: write one function here with this signature and register it in
``warpdem.contact_models``.
"""

import warp as wp

from .types import NormalResponse, PairProperties

# 2 * sqrt(5/6): the damping prefactor of Hertz-Mindlin (EDEM 2.x theory manual; Tsuji et al. 1992).
HERTZ_MINDLIN_DAMPING_FACTOR = wp.constant(1.8257418583505538)


@wp.func
def hertz_mindlin_normal(
    overlap: float, approach_speed: float, radius_eff: float, mass_eff: float, props: PairProperties
) -> NormalResponse:
    """Hertz-Mindlin no-slip (Hertz 1882; Mindlin 1949; Tsuji et al. 1992 damping).

    F_n = 4/3 E* sqrt(R*) delta^(3/2) + 2 sqrt(5/6) beta sqrt(S_n m*) d(delta)/dt,
    S_n = 2 E* sqrt(R* delta), S_t = 8 G* sqrt(R* delta),
    c_t = 2 sqrt(5/6) beta sqrt(S_t m*); secant stiffness F_el / delta = 2/3 S_n.
    """
    sqrt_rd = wp.sqrt(radius_eff * overlap)
    stiffness_n = 2.0 * props.youngs_modulus_eff * sqrt_rd
    stiffness_t = 8.0 * props.shear_modulus_eff * sqrt_rd
    secant = (2.0 / 3.0) * stiffness_n
    elastic = secant * overlap
    damping_n = HERTZ_MINDLIN_DAMPING_FACTOR * props.damping * wp.sqrt(stiffness_n * mass_eff)
    r = NormalResponse()
    r.normal_damping = damping_n
    r.force = wp.max(elastic + damping_n * approach_speed, 0.0)
    r.elastic_force = elastic
    r.secant_stiffness = secant
    r.elastic_energy = 0.4 * elastic * overlap
    r.tangential_stiffness = stiffness_t
    r.tangential_damping = HERTZ_MINDLIN_DAMPING_FACTOR * props.damping * wp.sqrt(stiffness_t * mass_eff)
    return r


@wp.func
def linear_normal_stiffness(radius_eff: float, mass_eff: float, props: PairProperties) -> float:
    """k_n [N/m]: the pair's fixed value, or matched to Hertz's peak overlap at the reference speed.

    Hertz peak overlap (Johnson 1985, eq. 11.23): delta_max = (15 m* v^2 / (16 E* sqrt(R*)))^(2/5);
    a linear spring reaches the same overlap when k_n = m* v^2 / delta_max^2.
    """
    if props.normal_stiffness > 0.0:
        return props.normal_stiffness
    v2 = props.reference_speed * props.reference_speed
    delta_max = wp.pow(15.0 * mass_eff * v2 / (16.0 * props.youngs_modulus_eff * wp.sqrt(radius_eff)), 0.4)
    return mass_eff * v2 / (delta_max * delta_max)


@wp.func
def linear_spring_dashpot_normal(
    overlap: float, approach_speed: float, radius_eff: float, mass_eff: float, props: PairProperties
) -> NormalResponse:
    """Linear spring-dashpot (Cundall & Strack 1979): F_n = k_n delta + c_n d(delta)/dt.

    c_n = 2 zeta sqrt(k_n m*), k_t = ratio k_n, c_t = 2 zeta sqrt(k_t m*).
    """
    k_n = linear_normal_stiffness(radius_eff, mass_eff, props)
    k_t = props.tangential_stiffness_ratio * k_n
    elastic = k_n * overlap
    r = NormalResponse()
    r.normal_damping = 2.0 * props.damping * wp.sqrt(k_n * mass_eff)
    r.force = wp.max(elastic + r.normal_damping * approach_speed, 0.0)
    r.elastic_force = elastic
    r.secant_stiffness = k_n
    r.elastic_energy = 0.5 * elastic * overlap
    r.tangential_stiffness = k_t
    r.tangential_damping = 2.0 * props.damping * wp.sqrt(k_t * mass_eff)
    return r


@wp.func
def limit_damping(
    r: NormalResponse, approach_speed: float, mass_normal: float, mass_tangential: float, dt: float
) -> NormalResponse:
    """Cap the dashpots so that one step cannot reverse a contact's relative velocity.

    c_n <= m_n / dt and c_t <= m_t / dt, with m_n the pair's reduced mass and m_t the reduced
    mass of the tangential motion at the contact point (rotation included:
    1/m_t = 1/m_1 + 1/m_2 + r_1^2/I_1 + r_2^2/I_2). An explicit dashpot with c dt / m > 2 grows
    instead of damping; heavily damped pairs (restitution 0.01: damping ratio about 5, and about
    9 for the tangential motion) went unstable on stiff steel below 40 % of the Rayleigh step
    without this cap. The cap binds only where fewer than about 3 / zeta steps resolve one
    damping time, so calibrated restitution is unchanged at the usual steps (see
    docs/stability.md). ``dt = 0`` (evaluation without a step) applies no cap. The tests are
    c dt > m, so a cap that does not bind costs no division.
    """
    if dt > 0.0:
        if r.normal_damping * dt > mass_normal:
            cap_n = mass_normal / dt
            r.normal_damping = cap_n
            r.force = wp.max(r.elastic_force + cap_n * approach_speed, 0.0)
        if r.tangential_damping * dt > mass_tangential:
            r.tangential_damping = mass_tangential / dt
    return r
