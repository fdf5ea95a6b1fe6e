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
    normal_stiffness: float
    """Linear law only: k_n [N/m]; 0 means derived per contact from Hertz at reference_speed."""
    tangential_stiffness_ratio: float
    """Linear law only: k_t / k_n [-]."""
    reference_speed: float
    """Linear law only: impact speed [m/s] at which a derived k_n matches Hertz's peak overlap."""


@wp.struct
class NormalResponse:
    """What a normal force law returns for one contact."""

    force: float
    """Normal force magnitude [N], >= 0 (repulsive; never attractive)."""
    elastic_force: float
    """Elastic part of the normal force [N] (before damping and clipping)."""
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
    """Energy dissipated this step by the tangential dashpot and by sliding [J]."""
