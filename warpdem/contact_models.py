"""Contact models: a normal law from ``warpdem.kernels.normal`` plus its per-pair constants.

A model turns a pair of materials and their interaction into a :class:`PairProperties` record,
once, on the host. To add a law: write its ``@wp.func`` in ``kernels/normal.py`` with the
common signature, subclass :class:`ContactModel`, and call :func:`register_contact_model`.

Restitution. Both laws clip the normal force at zero (a contact never pulls). With clipping,
the textbook damping mappings (beta = ln e / sqrt(ln^2 e + pi^2), Tsuji et al. 1992) no longer
give the requested restitution: for e = 0.5 they rebound at 0.55 (Schwager & Poeschel 2007).
Both laws' restitution is independent of impact speed, so each has one dimensionless equation of
motion, y'' = -max(0, f(y) + c g(y) y') (f = y, g = 1 or f = y^(3/2), g = y^(1/4)), whose rebound speed depends on the damping c alone. We
integrate it once for a table of c, and invert the table for the pair's e. The measured
restitution then equals e (tests check 1 % over e = 0.1 ... 1.0).

Rolling resistance. Every model takes ``rolling_model``: ``"epsd"`` (the default) is the
elastic-plastic spring-dashpot (EDEM type C; Ai, Chen, Rotter & Ooi 2011, Powder Technol. 206,
269-282, model C): a per-contact rolling spring k_r = 2.25 k_n mu_r^2 R_r^2 (their eq. 16, as in
LIGGGHTS ``rolling_friction epsd2``) capped at mu_r R_r F_n, plus a dashpot of damping ratio
``rolling_damping`` (eq. 19; critical by default, see :data:`ROLLING_DAMPING_DEFAULT`; 0 turns
it off). ``"constant"`` is the constant directional torque mu_r R_r F_n (EDEM type A). EPSD is
the default because it holds a static moment: a sphere on a slope flatter than the rolling
limit (tan theta < mu_r, for a sphere on a plane) stays put, and a sphere stopped by rolling
friction settles back only by the elastic recovery of its springs (R M_max / k_r + F_t / k_t,
a few micrometres) and then holds, where the constant torque lets it roll back for ever. The constant torque
acts like a viscous damper near rest (its one-step cap leaves almost no torque at small spin),
so such spheres creep. R_r is the rolling lever: the sphere's radius against a wall, 2 R* for a
particle pair (the radius, for equal spheres), as the constant law already used. k_n is the
normal spring's secant stiffness F_el / delta (Hertz: 4/3 E* sqrt(R* delta)).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import warp as wp

from . import _validate as check
from .kernels import normal as normal_laws
from .kernels.restitution import clipped_impact_rebound
from .materials import Interaction, Material, effective_shear_modulus, effective_youngs_modulus
from .timestep import hertz_contact_time, hertz_peak_overlap, linear_contact_time


RESTITUTION_TABLE_DAMPING = np.concatenate([np.linspace(0.0, 1.0, 81)[:-1], np.geomspace(1.0, 25.0, 120)])
"""Dimensionless damping values c [-] of the restitution tables (e from 1 down to about 0.01)."""
RESTITUTION_TABLE_STEP = 4.0e-3
"""RK4 step of the tables' integration, in the impact's scaled time [-]."""
_RESTITUTION_TABLE_MAX_STEPS = 200_000


@functools.cache
def _restitution_table(law: str) -> tuple[np.ndarray, np.ndarray]:
    """(c, e): rebound speed of y'' = -max(0, f(y) + c g(y) y') from y = 0, y' = 1, one Warp
    thread per c on the CPU (``kernels/restitution.py``; a vectorised numpy loop over the same
    RK4 took 1.3 s, most of a short run's start-up)."""
    if law not in ("hertz", "linear"):
        raise ValueError(f"restitution table law must be 'hertz' or 'linear', got {law!r}")
    device = wp.get_device("cpu")
    c = wp.array(RESTITUTION_TABLE_DAMPING, dtype=wp.float64, device=device)
    rebound = wp.empty(len(RESTITUTION_TABLE_DAMPING), dtype=wp.float64, device=device)
    wp.launch(clipped_impact_rebound, dim=len(RESTITUTION_TABLE_DAMPING), device=device,
              inputs=[c, int(law == "hertz"), RESTITUTION_TABLE_STEP, _RESTITUTION_TABLE_MAX_STEPS, rebound])
    e = rebound.numpy()
    done = e >= 0.0
    return RESTITUTION_TABLE_DAMPING[done], e[done]


def calibrated_damping(restitution: float, law: str) -> float:
    """The dimensionless damping c whose clipped impact (``law``: "hertz" or "linear") rebounds with ``restitution``."""
    if restitution >= 1.0:
        return 0.0
    c, e = _restitution_table(law)
    if restitution < e[-1]:
        raise ValueError(f"restitution {restitution:g} is below the smallest supported value {e[-1]:.2g}")
    # e(c) decreases monotonically: interpolate c against log e
    return float(np.interp(-math.log(restitution), -np.log(e), c))


ROLLING_MODELS = ("epsd", "constant")
"""Rolling-resistance laws (see the module docstring); the first is the default."""
ROLLING_DAMPING_DEFAULT = 1.0
"""EPSD rolling dashpot's damping ratio eta_r when none is given: critical for the rocking of a
sphere about its contact point (I_r = I + m r^2), so a sphere stopped by rolling friction
settles back by the springs' elastic recovery without oscillating. Without it (eta_r = 0) the
stopped sphere rocks on its rolling spring for ever (measured: spin amplitude 0.26 rad/s, still
0.03 rad/s 0.07 s later, mu_r = 0.5, R = 10 mm rock). The dashpot is capped (one step cannot
reverse the relative spin), which keeps it stable in dense piles."""


class ContactModel:
    """Base class: a normal force law and the constants it needs per material pair.

    Args:
        rolling_model: ``"epsd"`` (rolling spring with a plastic limit, default) or
            ``"constant"`` (EDEM type A); used where a pair has mu_r > 0.
        rolling_damping: EPSD only: damping ratio eta_r [-] of the rolling dashpot, in [0, 1]
            (0: none; default :data:`ROLLING_DAMPING_DEFAULT`). Refused with ``"constant"``,
            which has no dashpot.
    """

    name = ""
    normal_law = None

    def __init__(self, *, rolling_model: str = "epsd", rolling_damping: float | None = None):
        if rolling_damping is None:
            rolling_damping = ROLLING_DAMPING_DEFAULT if rolling_model == "epsd" else 0.0
        if rolling_model not in ROLLING_MODELS:
            raise ValueError(f"{type(self).__name__}.rolling_model must be one of {ROLLING_MODELS}, "
                             f"got {rolling_model!r}")
        self.rolling_model = rolling_model
        self.rolling_damping = check.in_range(f"{type(self).__name__}.rolling_damping", rolling_damping, 0.0, 1.0,
                                              low_open=False, high_open=False)
        if rolling_model != "epsd" and self.rolling_damping > 0.0:
            raise ValueError(f"{type(self).__name__}.rolling_damping applies to rolling_model='epsd' only "
                             f"(got {self.rolling_damping:g} with {rolling_model!r}); set it to 0")

    def pair_properties(self, a: Material, b: Material, interaction: Interaction) -> dict:
        """Fields of :class:`warpdem.kernels.types.PairProperties` for materials a and b."""
        return {
            "youngs_modulus_eff": effective_youngs_modulus(a, b),
            "shear_modulus_eff": effective_shear_modulus(a, b),
            "damping": self.damping(interaction.restitution),
            "static_friction": interaction.static_friction,
            "rolling_friction": interaction.rolling_friction,
            "rolling_damping": self.rolling_damping,
            "normal_stiffness": 0.0,
            "tangential_stiffness_ratio": 0.0,
            "reference_speed": 0.0,
        }

    def damping(self, restitution: float) -> float:
        raise NotImplementedError

    def contact_time(self, radius_eff: float, mass_eff: float, youngs_modulus_eff: float, impact_speed: float) -> float:
        """Duration [s] of an elastic impact at ``impact_speed`` [m/s], for time-step checks."""
        raise NotImplementedError


class HertzMindlin(ContactModel):
    """Hertz-Mindlin no-slip with the damping of Tsuji et al. (1992) as EDEM states it.

    beta is calibrated (see module docstring) so that the clipped contact rebounds with e.
    """

    name = "hertz_mindlin"
    normal_law = normal_laws.hertz_mindlin_normal

    def damping(self, restitution: float) -> float:
        # y'' = -y^(3/2) - sqrt(5) beta y^(1/4) y' after scaling delta by the peak overlap
        return calibrated_damping(restitution, "hertz") / math.sqrt(5.0)

    def contact_time(self, radius_eff, mass_eff, youngs_modulus_eff, impact_speed):
        return hertz_contact_time(radius_eff, mass_eff, youngs_modulus_eff, impact_speed)


class LinearSpringDashpot(ContactModel):
    """Linear spring-dashpot (Cundall & Strack 1979).

    Args:
        normal_stiffness: k_n [N/m] for every pair; ``None`` derives k_n per contact so that
            the peak overlap at ``reference_speed`` equals Hertz's (so the laws are comparable).
        tangential_stiffness_ratio: k_t / k_n [-], in (0, 1]; 2/7 gives the tangential and
            normal oscillations of a sphere the same period.
        reference_speed: impact speed [m/s] at which a derived k_n matches Hertz.
        rolling_model, rolling_damping: as for :class:`ContactModel`.
    """

    name = "linear"
    normal_law = normal_laws.linear_spring_dashpot_normal

    def __init__(self, *, normal_stiffness: float | None = None, tangential_stiffness_ratio: float = 2.0 / 7.0,
                 reference_speed: float = 1.0, rolling_model: str = "epsd", rolling_damping: float | None = None):
        super().__init__(rolling_model=rolling_model, rolling_damping=rolling_damping)
        self.normal_stiffness = None if normal_stiffness is None else check.positive(
            "LinearSpringDashpot.normal_stiffness", normal_stiffness, "N/m")
        self.tangential_stiffness_ratio = check.in_range(
            "LinearSpringDashpot.tangential_stiffness_ratio", tangential_stiffness_ratio, 0.0, 1.0,
            low_open=True, high_open=False)
        self.reference_speed = check.positive("LinearSpringDashpot.reference_speed", reference_speed, "m/s")

    def pair_properties(self, a, b, interaction):
        props = super().pair_properties(a, b, interaction)
        props["normal_stiffness"] = self.normal_stiffness or 0.0
        props["tangential_stiffness_ratio"] = self.tangential_stiffness_ratio
        props["reference_speed"] = self.reference_speed
        return props

    def damping(self, restitution: float) -> float:
        # y'' = -y - 2 zeta y' in units of sqrt(m*/k_n)
        return 0.5 * calibrated_damping(restitution, "linear")

    def stiffness(self, radius_eff: float, mass_eff: float, youngs_modulus_eff: float) -> float:
        """k_n [N/m] of a contact (mirrors ``linear_normal_stiffness`` in the kernels)."""
        if self.normal_stiffness:
            return self.normal_stiffness
        v = self.reference_speed
        delta = hertz_peak_overlap(radius_eff, mass_eff, youngs_modulus_eff, v)
        return mass_eff * v * v / (delta * delta)

    def contact_time(self, radius_eff, mass_eff, youngs_modulus_eff, impact_speed):
        return linear_contact_time(self.stiffness(radius_eff, mass_eff, youngs_modulus_eff), mass_eff)


CONTACT_MODELS: dict[str, type[ContactModel]] = {}


def register_contact_model(cls: type[ContactModel]) -> type[ContactModel]:
    """Make ``cls`` selectable by its ``name`` in ``Simulation(contact_model=...)``."""
    CONTACT_MODELS[cls.name] = cls
    return cls


register_contact_model(HertzMindlin)
register_contact_model(LinearSpringDashpot)


def resolve_contact_model(spec) -> ContactModel:
    """A :class:`ContactModel` from a name (``"hertz_mindlin"``, ``"linear"``) or an instance."""
    if isinstance(spec, ContactModel):
        return spec
    if isinstance(spec, str) and spec in CONTACT_MODELS:
        return CONTACT_MODELS[spec]()
    raise ValueError(f"contact_model must be one of {sorted(CONTACT_MODELS)} or a ContactModel, got {spec!r}")
