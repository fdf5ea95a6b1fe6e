"""Energy ledger: where the energy of a run went, frame by frame, and how well it balances.

The ledger reads the Model and the State (layer 5: no kernel internals) and books

    kinetic (translational, rotational) + gravitational + elastic (held in contact springs)
    + dissipated (normal damping, sliding, rolling)
    = initial mechanical energy + work done by belts and moving walls
      + energy brought in by inserted particles - energy carried out by removed ones

The difference of the two sides is the balance ``residual`` [J]; ``residual_percent`` divides
it by the energy put in so far (see :attr:`LedgerEntry.energy_in`).

Belts and moving walls book their work per particle in ``State.wall_work`` (float64, cumulative
[J]: the wall force on the particle dotted with the wall's surface velocity at the contact, times
dt, summed each step), which the ledger adds to ``work_external`` when the State has it.

Other energy sources plug in through components registered
with :meth:`warpdem.Simulation.register_component` that have an ``energy_terms()`` method
returning a dict with any of the cumulative values [J], counted since t = 0:

``"work"``      work done on particles by belts, moving walls, prescribed motions;
``"inserted"``  kinetic + gravitational energy of the particles a factory inserted;
``"removed"``   kinetic + gravitational energy of the particles a sink or the domain box removed,
                plus the dissipation booked on their slots in ``State.dissipated`` if the
                component clears those slots for re-use.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np

ENERGY_TERM_KEYS = ("work", "inserted", "removed")


@dataclass
class LedgerEntry:
    """Energies at one instant [J]."""

    time: float
    """Simulated time [s]."""
    kinetic_translational: float
    kinetic_rotational: float
    potential: float
    """Gravitational, -sum m g.x (zero at the origin)."""
    elastic: float
    """Held in the normal and tangential springs of the current contacts."""
    dissipated_normal: float
    dissipated_sliding: float
    dissipated_rolling: float
    work_external: float
    """Done on particles by belts and moving walls, since t = 0."""
    inserted: float
    removed: float
    initial: float
    """Mechanical energy (kinetic + gravitational + elastic) at the ledger's first sample."""
    residual: float
    """Energy present and lost minus energy put in [J]; zero for a perfect balance."""
    energy_in: float
    """Scale of the energy that entered the ledger's books so far [J]: the largest (over the run so
    far) of the energy dissipated + |external work| + inserted, the change of gravitational energy
    and the change of kinetic energy since the first sample."""
    residual_percent: float
    """100 * residual / energy_in (0 while nothing has happened)."""

    @property
    def kinetic(self) -> float:
        return self.kinetic_translational + self.kinetic_rotational

    @property
    def mechanical(self) -> float:
        return self.kinetic + self.potential + self.elastic

    @property
    def dissipated(self) -> float:
        return self.dissipated_normal + self.dissipated_sliding + self.dissipated_rolling

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


LEDGER_FIELDS = tuple(f.name for f in fields(LedgerEntry))
LEDGER_UNITS = {name: ("s" if name == "time" else "%" if name == "residual_percent" else "J") for name in LEDGER_FIELDS}


class EnergyLedger:
    """Samples the energy balance of a :class:`warpdem.Simulation`.

    The first :meth:`sample` fixes the initial mechanical energy. Dissipation is summed over
    every particle slot, active or not, so a particle that leaves keeps its losses on the books.
    """

    def __init__(self, sim):
        self.sim = sim
        self.initial: float | None = None
        self._initial_parts: tuple[float, float] | None = None
        self._energy_in = 0.0

    # -- energy sources (belts, factories, sinks) ---------------------------------------------
    def external_terms(self) -> dict[str, float]:
        totals = dict.fromkeys(ENERGY_TERM_KEYS, 0.0)
        for name, component in getattr(self.sim, "components", {}).items():
            terms = getattr(component, "energy_terms", None)
            if terms is None:
                continue
            values = terms()
            for key, value in values.items():
                if key not in totals:
                    raise ValueError(f"component {name!r}: energy_terms() key {key!r} is not one of "
                                     f"{ENERGY_TERM_KEYS}")
                totals[key] += float(value)
        return totals

    def sample(self) -> LedgerEntry:
        """The ledger now (one contact report and a few host copies)."""
        sim = self.sim
        model, state = sim.model, sim.state
        kin_t, kin_r, potential = _mechanical(model, state)
        lost = state.dissipated.numpy().astype(np.float64).sum(axis=0)
        elastic = float(sim.contacts().elastic_energy.sum())
        mechanical = kin_t + kin_r + potential + elastic
        if self.initial is None:
            self.initial = mechanical
        ext = self.external_terms()
        wall_work = getattr(state, "wall_work", None)
        if wall_work is not None:  # belts and moving walls, booked per particle by the wall kernels
            ext["work"] += float(np.sum(wall_work.numpy().astype(np.float64)))
        dissipated = float(lost.sum())
        residual = mechanical + dissipated - (self.initial + ext["work"] + ext["inserted"] - ext["removed"])
        if self._initial_parts is None:
            self._initial_parts = (kin_t + kin_r, potential)
        self._energy_in = max(self._energy_in, abs(dissipated) + abs(ext["work"]) + abs(ext["inserted"]),
                              abs(potential - self._initial_parts[1]), abs(kin_t + kin_r - self._initial_parts[0]))
        percent = 100.0 * residual / self._energy_in if self._energy_in > 0.0 else 0.0
        return LedgerEntry(
            time=float(sim.time), kinetic_translational=kin_t, kinetic_rotational=kin_r, potential=potential,
            elastic=elastic, dissipated_normal=float(lost[0]), dissipated_sliding=float(lost[1]),
            dissipated_rolling=float(lost[2]), work_external=ext["work"], inserted=ext["inserted"],
            removed=ext["removed"], initial=self.initial, residual=float(residual), energy_in=self._energy_in,
            residual_percent=float(percent))

    # -- checkpoint protocol -------------------------------------------------------------------
    def checkpoint_state(self) -> dict:
        return {"initial": self.initial, "energy_in": self._energy_in,
                "initial_parts": None if self._initial_parts is None else list(self._initial_parts)}

    def restore_state(self, data: dict):
        self.initial = None if data["initial"] is None else float(data["initial"])
        self._energy_in = float(data["energy_in"])
        parts = data.get("initial_parts")
        self._initial_parts = None if parts is None else (float(parts[0]), float(parts[1]))


def _mechanical(model, state) -> tuple[float, float, float]:
    """(translational kinetic, rotational kinetic, gravitational) [J] of the active particles.

    Uses :func:`warpdem.simulation.mechanical_energy` where it exists (it counts clumps once, at
    their centre of mass); otherwise sums free spheres from the Model's device arrays."""
    from . import simulation

    shared = getattr(simulation, "mechanical_energy", None)
    if shared is not None:
        return shared(model, state)
    active = model.particle_active.numpy() != 0
    mass = model.particle_mass.numpy().astype(np.float64)[active]
    inertia = _inertia(model)[active]
    x = state.positions.numpy().astype(np.float64)[active]
    v = state.velocities.numpy().astype(np.float64)[active]
    w = state.angular_velocities.numpy().astype(np.float64)[active]
    g = np.asarray(model.gravity, dtype=np.float64)
    return (float(0.5 * np.sum(mass * np.sum(v * v, axis=1))), float(0.5 * np.sum(inertia * np.sum(w * w, axis=1))),
            float(-np.sum(mass * (x @ g))))


def _inertia(model) -> np.ndarray:
    """Scalar moment of inertia of each particle [kg m^2], from the Model's 1/I (0 for 1/I = 0).

    Clumps with a full inertia tensor will need their body-frame form here."""
    inv = model.particle_inv_inertia.numpy().astype(np.float64)
    safe = np.where(inv > 0.0, inv, 1.0)
    return np.where(inv > 0.0, 1.0 / safe, 0.0)
