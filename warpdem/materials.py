"""Materials and the interaction properties of material pairs."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from . import _validate as check


@dataclass(eq=False)
class Material:
    """A bulk or wall material.

    Give exactly one of ``youngs_modulus`` or ``shear_modulus``; the other follows from
    G = E / (2 (1 + nu)). ``restitution``, ``static_friction`` and ``rolling_friction`` are the
    material's values against itself; unlike pairs take the mean of the two materials unless
    :meth:`warpdem.Scene.set_interaction` overrides them (as EDEM's interaction table does).
    Materials compare by identity.
    """

    density: float
    """rho [kg/m^3] > 0."""
    poisson_ratio: float
    """nu [-] in (-1, 0.5)."""
    youngs_modulus: float | None = None
    """E [Pa] > 0."""
    shear_modulus: float | None = None
    """G [Pa] > 0."""
    restitution: float = 0.5
    """Coefficient of restitution e [-] in (0, 1]."""
    static_friction: float = 0.5
    """Coulomb friction coefficient mu_s [-] >= 0."""
    rolling_friction: float = 0.0
    """Rolling friction coefficient mu_r [-] >= 0."""
    name: str = field(default="material")

    def __post_init__(self):
        self.density = check.at_most("Material.density", check.positive("Material.density", self.density, "kg/m^3"),
                                     check.MAX_DENSITY, "kg/m^3")
        self.poisson_ratio = check.in_range(
            "Material.poisson_ratio", self.poisson_ratio, -1.0, 0.5, low_open=True, high_open=True
        )
        if (self.youngs_modulus is None) == (self.shear_modulus is None):
            raise ValueError("Material needs exactly one of youngs_modulus or shear_modulus [Pa]")
        if self.youngs_modulus is not None:
            self.youngs_modulus = check.at_most("Material.youngs_modulus", check.positive(
                "Material.youngs_modulus", self.youngs_modulus, "Pa"), check.MAX_MODULUS, "Pa")
            self.shear_modulus = self.youngs_modulus / (2.0 * (1.0 + self.poisson_ratio))
        else:
            self.shear_modulus = check.at_most("Material.shear_modulus", check.positive(
                "Material.shear_modulus", self.shear_modulus, "Pa"), check.MAX_MODULUS, "Pa")
            self.youngs_modulus = 2.0 * self.shear_modulus * (1.0 + self.poisson_ratio)
        self.restitution = check_restitution("Material.restitution", self.restitution)
        self.static_friction = check.non_negative("Material.static_friction", self.static_friction)
        self.rolling_friction = check.non_negative("Material.rolling_friction", self.rolling_friction)


def check_restitution(field_name: str, value) -> float:
    return check.in_range(field_name, value, 0.0, 1.0, low_open=True, high_open=False)


@dataclass(frozen=True)
class Interaction:
    """Restitution and friction of one material pair [-]."""

    restitution: float
    static_friction: float
    rolling_friction: float


def default_interaction(a: Material, b: Material) -> Interaction:
    """A material's own values for a like pair; the mean of the two materials' values otherwise."""
    return Interaction(
        restitution=0.5 * (a.restitution + b.restitution),
        static_friction=0.5 * (a.static_friction + b.static_friction),
        rolling_friction=0.5 * (a.rolling_friction + b.rolling_friction),
    )


def effective_youngs_modulus(a: Material, b: Material) -> float:
    """E* [Pa]: 1/E* = (1 - nu_a^2)/E_a + (1 - nu_b^2)/E_b (Johnson 1985, eq. 4.22)."""
    return 1.0 / ((1.0 - a.poisson_ratio**2) / a.youngs_modulus + (1.0 - b.poisson_ratio**2) / b.youngs_modulus)


def effective_shear_modulus(a: Material, b: Material) -> float:
    """G* [Pa]: 1/G* = (2 - nu_a)/G_a + (2 - nu_b)/G_b (Mindlin 1949; EDEM theory manual)."""
    return 1.0 / ((2.0 - a.poisson_ratio) / a.shear_modulus + (2.0 - b.poisson_ratio) / b.shear_modulus)


def solid_sphere_mass(radius, density):
    """(m = 4/3 pi r^3 rho [kg], I = 2/5 m r^2 [kg m^2]) of solid spheres of ``radius`` [m] and
    ``density`` [kg/m^3] (float64 arrays or floats). The scene's placed spheres and a factory's
    inserted ones both take theirs from here, so that one radius and material give the same values
    to the bit."""
    mass = 4.0 / 3.0 * math.pi * radius**3 * density
    return mass, 0.4 * mass * radius**2
