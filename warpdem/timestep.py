"""Time-step estimates: Rayleigh wave time and contact durations."""

from __future__ import annotations

import math

from . import _validate as check

# Hertz contact duration t_c = HERTZ_DURATION_FACTOR * delta_max / v (Johnson 1985, sec. 11.4):
# 2 * integral_0^1 (1 - x^(5/2))^(-1/2) dx = 2 * B(2/5, 1/2) / (5/2).
HERTZ_DURATION_FACTOR = 2.0 * (math.gamma(0.4) * math.gamma(0.5) / math.gamma(0.9)) / 2.5


def rayleigh_time_step(radius: float, density: float, shear_modulus: float, poisson_ratio: float) -> float:
    """Rayleigh time T_R [s] = pi R sqrt(rho / G) / (0.1631 nu + 0.8766) (Li et al. 2005; EDEM).

    Args:
        radius: particle radius R [m].
        density: rho [kg/m^3].
        shear_modulus: G [Pa].
        poisson_ratio: nu [-] in (-1, 0.5).
    """
    radius = check.positive("radius", radius, "m")
    density = check.positive("density", density, "kg/m^3")
    shear_modulus = check.positive("shear_modulus", shear_modulus, "Pa")
    poisson_ratio = check.in_range("poisson_ratio", poisson_ratio, -1.0, 0.5, low_open=True, high_open=True)
    return math.pi * radius * math.sqrt(density / shear_modulus) / (0.1631 * poisson_ratio + 0.8766)


def hertz_peak_overlap(radius_eff: float, mass_eff: float, youngs_modulus_eff: float, impact_speed: float) -> float:
    """delta_max [m] = (15 m* v^2 / (16 E* sqrt(R*)))^(2/5) of an elastic Hertz impact."""
    return (15.0 * mass_eff * impact_speed**2 / (16.0 * youngs_modulus_eff * math.sqrt(radius_eff))) ** 0.4


def hertz_contact_time(radius_eff: float, mass_eff: float, youngs_modulus_eff: float, impact_speed: float) -> float:
    """Duration [s] of an elastic Hertz impact at ``impact_speed`` [m/s]."""
    delta = hertz_peak_overlap(radius_eff, mass_eff, youngs_modulus_eff, impact_speed)
    return HERTZ_DURATION_FACTOR * delta / impact_speed


def hertz_peak_force(radius_eff: float, mass_eff: float, youngs_modulus_eff: float, impact_speed: float) -> float:
    """Peak force [N] = 4/3 E* sqrt(R*) delta_max^(3/2) of an elastic Hertz impact."""
    delta = hertz_peak_overlap(radius_eff, mass_eff, youngs_modulus_eff, impact_speed)
    return 4.0 / 3.0 * youngs_modulus_eff * math.sqrt(radius_eff) * delta**1.5


def linear_contact_time(stiffness: float, mass_eff: float) -> float:
    """Duration [s] pi sqrt(m* / k) of an undamped linear-spring impact."""
    return math.pi * math.sqrt(mass_eff / stiffness)
