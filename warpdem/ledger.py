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

The built-in factories and sinks book these themselves, each particle once, at the values it was
written with and at those of the last step it was on the books
(:meth:`warpdem.factory.FactoryRunner.energy_terms`, :meth:`warpdem.factory.Removal.energy_terms`):
the ledger reads two numbers for them, not every slot.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np

from .energy import EnergyReport, mechanical_energy

ENERGY_TERM_KEYS = ("work", "inserted", "removed")


@dataclass
class LedgerEntry(EnergyReport):
    """Energies at one instant [J]: an :class:`EnergyReport` plus what crossed the books."""

    time: float
    """Simulated time [s]."""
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
        # work of belts and moving walls, integrated from contact reports while the wall kernel
        # books no State.wall_work (see wall_power)
        self._wall_work = 0.0
        self._wall_last: tuple[float, float] | None = None
        # slot bookkeeping for factories and sinks that book no energy_terms() of their own
        self._slots: dict | None = None
        self._slot_inserted = 0.0
        self._slot_removed = 0.0

    # -- energy sources (belts, factories, sinks) ---------------------------------------------
    def external_terms(self) -> dict[str, float]:
        totals = dict.fromkeys(ENERGY_TERM_KEYS, 0.0)
        sources = dict(getattr(self.sim, "components", {}))
        # the built-in factories and sinks book what they insert and remove
        for name, builtin in (("factories", getattr(self.sim, "factories", None)),
                              ("removal", getattr(self.sim.model, "removal", None))):
            if builtin is not None and not any(builtin is c for c in sources.values()):
                sources[f"builtin {name}"] = builtin
        for name, component in sources.items():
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

    def _tracks_slots(self) -> bool:
        runner = getattr(self.sim, "factories", None)
        removal = getattr(self.sim.model, "removal", None)
        return (runner is not None and not hasattr(runner, "energy_terms")) or (
            removal is not None and not hasattr(removal, "energy_terms"))

    def _estimates_wall_work(self) -> bool:
        walls = getattr(self.sim.model, "meshes", None)
        return (walls is not None and (getattr(walls, "belts", False) or getattr(walls, "moving", False))
                and getattr(self.sim.state, "wall_work", None) is None)

    def _track_wall_work(self, report=None):
        if not self._estimates_wall_work():
            return
        now = float(self.sim.time)
        power = wall_power(self.sim, report)
        if self._wall_last is not None and now > self._wall_last[0]:
            self._wall_work += 0.5 * (power + self._wall_last[1]) * (now - self._wall_last[0])
        self._wall_last = (now, power)

    def track(self) -> None:
        """Book particles that appeared in or left their slots since the last call (cheap: host
        copies, no contact report). The Recorder calls it at every sensor sample.

        Used when factories or sinks exist that do not report ``energy_terms()``: a newly active
        slot brings its kinetic + gravitational energy plus what it has dissipated since it came;
        a slot that went inactive takes the energy it had at the last call minus what it
        dissipated since. A slot emptied and refilled between two calls (it jumps further than
        1.5 x its speed x the interval + 2 radii, or its ``model.particle_id`` changed) counts as
        both. A sphere of a clump carries 1/n of its clump's energy (n the clump's sphere count), so
        a clump that a factory inserts or a sink removes is booked once, at its centre of mass.
        """
        self._track_wall_work()
        if not self._tracks_slots():
            return
        sim = self.sim
        model, state = sim.model, sim.state
        active = model.particle_active.numpy() != 0
        x = state.positions.numpy().astype(np.float64)
        v = state.velocities.numpy().astype(np.float64)
        energy = _slot_energies(model, state)
        lost = state.dissipated.numpy().astype(np.float64).sum(axis=1)
        ids = getattr(model, "particle_id", None)
        ids = None if ids is None else (ids.numpy() if hasattr(ids, "numpy") else np.array(ids))  # a copy
        now = float(sim.time)
        prev = self._slots
        if prev is not None and len(prev["active"]) == len(active):
            since = lost - prev["lost"]
            came = active & ~prev["active"]
            left = prev["active"] & ~active
            span = max(now - prev["time"], 0.0)
            speed = np.maximum(np.linalg.norm(v, axis=1), prev["speed"])
            reach = 1.5 * speed * span + 2.0 * model.particle_radius.numpy().astype(np.float64)
            swapped = active & prev["active"] & (np.linalg.norm(x - prev["x"], axis=1) > reach)
            if ids is not None and prev["ids"] is not None:
                swapped |= active & prev["active"] & (ids != prev["ids"])
            self._slot_inserted += float(np.sum(energy[came] + since[came]) + np.sum(energy[swapped]))
            self._slot_removed += float(np.sum(prev["energy"][left] - since[left]) + np.sum(prev["energy"][swapped]))
        self._slots = {"active": active, "energy": energy, "lost": lost, "x": x, "speed": np.linalg.norm(v, axis=1),
                       "time": now, "ids": ids}

    def sample(self) -> LedgerEntry:
        """The ledger now (one contact digest and a few host copies)."""
        sim = self.sim
        model, state = sim.model, sim.state
        self.track()
        kin_t, kin_r, potential = _mechanical(model, state)
        lost = state.dissipated.numpy().astype(np.float64).sum(axis=0)
        elastic = sim.elastic_energy()
        mechanical = kin_t + kin_r + potential + elastic
        if self.initial is None:
            self.initial = mechanical
        ext = self.external_terms()
        ext["inserted"] += self._slot_inserted
        ext["removed"] += self._slot_removed
        wall_work = getattr(state, "wall_work", None)
        if wall_work is not None:  # belts and moving walls, booked per particle by the wall kernels
            ext["work"] += float(np.sum(wall_work.numpy().astype(np.float64)))
        else:
            ext["work"] += self._wall_work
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

    def permute_slots(self, order: np.ndarray) -> None:
        """Follow a sort of the slots (slot s now holds old slot ``order[s]``: warpdem.reorder)."""
        if self._slots is not None and len(self._slots["active"]) == len(order):
            self._slots = {k: (v[order] if isinstance(v, np.ndarray) and v.ndim >= 1 and len(v) == len(order) else v)
                           for k, v in self._slots.items()}

    # -- checkpoint protocol -------------------------------------------------------------------
    def checkpoint_state(self) -> dict:
        out = {"initial": self.initial, "energy_in": self._energy_in,
               "initial_parts": None if self._initial_parts is None else list(self._initial_parts),
               "slot_inserted": self._slot_inserted, "slot_removed": self._slot_removed,
               "wall_work": self._wall_work, "wall_last": None if self._wall_last is None else list(self._wall_last)}
        if self._slots is not None:
            out.update({f"slots_{k}": (np.asarray(val) if not isinstance(val, float) else val)
                        for k, val in self._slots.items() if val is not None})
        return out

    def restore_state(self, data: dict):
        self.initial = None if data["initial"] is None else float(data["initial"])
        self._energy_in = float(data["energy_in"])
        parts = data.get("initial_parts")
        self._initial_parts = None if parts is None else (float(parts[0]), float(parts[1]))
        self._slot_inserted = float(data.get("slot_inserted", 0.0))
        self._slot_removed = float(data.get("slot_removed", 0.0))
        self._wall_work = float(data.get("wall_work", 0.0))
        last = data.get("wall_last")
        self._wall_last = None if last is None else (float(last[0]), float(last[1]))
        if "slots_active" in data:
            self._slots = {"active": np.asarray(data["slots_active"]).astype(bool),
                           "energy": np.asarray(data["slots_energy"], dtype=np.float64),
                           "lost": np.asarray(data["slots_lost"], dtype=np.float64),
                           "x": np.asarray(data["slots_x"], dtype=np.float64),
                           "speed": np.asarray(data["slots_speed"], dtype=np.float64),
                           "time": float(data["slots_time"]),
                           "ids": np.asarray(data["slots_ids"]) if "slots_ids" in data else None}


def _mechanical(model, state) -> tuple[float, float, float]:
    """(translational kinetic, rotational kinetic, gravitational) [J] of the active particles, as
    :func:`warpdem.energy.mechanical_energy` counts them (clumps once, at their centre of mass)."""
    return mechanical_energy(model, state)


def _slot_energies(model, state) -> np.ndarray:
    """Kinetic + gravitational energy [J] of each particle slot: a free sphere's own, and for each
    sphere of a clump 1/n of its clump's (translation and rotation of the clump at its centre of
    mass, n its sphere count). A clump sphere's Model mass is its whole clump's (for m* in the
    contact laws), so counting it as a free sphere would book each clump n times."""
    x = state.positions.numpy().astype(np.float64)
    if state.position_residuals is not None:
        x += state.position_residuals.numpy()
    v = state.velocities.numpy().astype(np.float64)
    w = state.angular_velocities.numpy().astype(np.float64)
    mass = model.particle_mass.numpy().astype(np.float64)
    inertia = _inertia(model)
    g = np.asarray(model.gravity, dtype=np.float64)
    energy = 0.5 * mass * np.sum(v * v, axis=1) + 0.5 * inertia * np.sum(w * w, axis=1) - mass * (x @ g)
    bodies = getattr(model, "bodies", None)
    if bodies is None:
        return energy
    sphere_body = np.asarray(bodies.host["sphere_body"])
    member = sphere_body >= 0
    if not member.any():
        return energy
    from .energy import _rotate_inverse

    b = state.bodies
    m = np.asarray(bodies.host["mass"], dtype=np.float64)
    xb = b.positions.numpy().astype(np.float64) + b.position_residuals.numpy()
    vb = b.velocities.numpy().astype(np.float64)
    w_body = _rotate_inverse(b.orientations.numpy().astype(np.float64), b.angular_velocities.numpy().astype(np.float64))
    clump = (0.5 * m * np.sum(vb * vb, axis=1) + 0.5 * np.sum(np.asarray(bodies.host["inertia"]) * w_body * w_body,
                                                                 axis=1) - m * (xb @ g))
    count = np.bincount(sphere_body[member], minlength=len(m))
    energy[member] = clump[sphere_body[member]] / count[sphere_body[member]]
    return energy


def _inertia(model) -> np.ndarray:
    """Scalar moment of inertia of each particle [kg m^2], from the Model's 1/I (0 for 1/I = 0).

    Clumps with a full inertia tensor will need their body-frame form here."""
    inv = model.particle_inv_inertia.numpy().astype(np.float64)
    safe = np.where(inv > 0.0, inv, 1.0)
    return np.where(inv > 0.0, 1.0 / safe, 0.0)


def wall_power(sim, report=None) -> float:
    """Power [W] that belts and moving walls put into the particles now: the sum over mesh contacts
    of the contact force on the particle dotted with the wall's surface velocity at the contact
    point (x + n (r - overlap), n towards the wall), as the mesh contact kernel defines it."""
    walls = getattr(sim.model, "meshes", None)
    if walls is None:
        return 0.0
    report = sim.contacts() if report is None else report
    mask = np.asarray(report.kind) == "mesh"
    if not mask.any():
        return 0.0
    i = np.asarray(report.first)[mask]
    w = np.asarray(report.second)[mask]
    fn = np.asarray(report.normal_force)[mask]
    force = fn + np.asarray(report.tangential_force)[mask]
    n = -fn / np.maximum(np.linalg.norm(fn, axis=1), 1e-300)[:, None]
    x = sim.state.positions.numpy().astype(np.float64)[i]
    r = sim.model.particle_radius.numpy().astype(np.float64)[i]
    contact = x + n * (r - np.asarray(report.overlap)[mask])[:, None]
    velocity = np.zeros_like(contact)
    t = float(sim.time)
    if getattr(walls, "moving", False):
        lin = walls.linear_velocity.numpy().astype(np.float64)[w]
        spin = walls.angular_velocity.numpy().astype(np.float64)[w]
        origin = walls.host["origin"][w]
        velocity += lin + np.cross(spin, contact - (origin + lin * t))
    if getattr(walls, "belts", False):
        speed = walls.belt_speed.numpy().astype(np.float64)[w]
        direction = walls.belt_direction.numpy().astype(np.float64)[w]
        center = walls.belt_pulley_center.numpy().astype(np.float64)[w]
        axis = walls.belt_pulley_axis.numpy().astype(np.float64)[w]
        radius = walls.belt_pulley_radius.numpy().astype(np.float64)[w]
        belt = direction * speed[:, None]
        rel = contact - center
        on_pulley = (radius > 0.0) & (np.sum(rel * direction, axis=1) > 0.0) & (speed != 0.0)
        rel = rel - axis * np.sum(rel * axis, axis=1)[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            pulley = np.cross(axis * (speed / np.where(radius > 0.0, radius, 1.0))[:, None], rel)
        belt = np.where(on_pulley[:, None], pulley, belt)
        velocity += belt
    return float(np.sum(force * velocity))
