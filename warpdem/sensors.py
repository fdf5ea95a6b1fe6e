"""Sensors: measurements taken while a simulation runs, stored as time series per output frame.

A sensor has a ``name`` and four methods (the :class:`Sensor` protocol):

``fields()``      {field: (shape, unit)}: what :meth:`record` returns (the HDF5 datasets).
``describe()``    {attribute: value}: the sensor's settings, stored as attributes.
``update(sim)``   called several times per frame (``Recorder(samples_per_frame=...)``).
``record(sim)``   called once per frame; returns {field: value} for the frame and starts the next
                  averaging window.

plus ``checkpoint_state()`` / ``restore_state(data)`` so a restarted run continues its windows.
Sensors read the Model, the State and ``Simulation.contacts()`` (layer 5: no kernel internals).
"""

from __future__ import annotations

import numpy as np

from . import _validate as check

TONNES_PER_HOUR_PER_KG_PER_S = 3.6


class Sensor:
    """Base class: a named measurement (see the module docstring)."""

    name = "sensor"

    def fields(self) -> dict[str, tuple[tuple, str]]:
        raise NotImplementedError

    def describe(self) -> dict:
        return {}

    def update(self, sim) -> None:
        pass

    def record(self, sim) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def checkpoint_state(self) -> dict:
        return {}

    def restore_state(self, data: dict) -> None:
        pass


def _active(sim) -> np.ndarray:
    return sim.read_once("active", lambda: sim.model.particle_active.numpy() != 0)


def _positions(sim) -> np.ndarray:
    """Sphere centres [m], float64 (one host copy per reading scope: do not change it in place)."""
    return sim.read_once("positions64", lambda: sim.state.positions.numpy().astype(np.float64))


def _velocities(sim) -> np.ndarray:
    """Sphere velocities [m/s], float64 (one host copy per reading scope)."""
    return sim.read_once("velocities64", lambda: sim.state.velocities.numpy().astype(np.float64))


def _particle_ids(sim) -> np.ndarray | None:
    """Persistent particle ids per slot when the model assigns them (``model.particle_id``)."""
    ids = getattr(sim.model, "particle_id", None)
    if ids is None:
        return None
    # a copy: the model's host array changes in place (factories number refilled slots, sorts move them)
    return ids.numpy() if hasattr(ids, "numpy") else np.array(ids)


def _name(value, default):
    if value is None:
        return default
    if not isinstance(value, str) or not value or "/" in value:
        raise ValueError(f"sensor name must be a non-empty string without '/', got {value!r}")
    return value


class MassFlowSensor(Sensor):
    """Mass flow [kg/s, t/h] through a plane: particles whose centre crosses it between samples.

    Args:
        point: a point on the plane [m].
        normal: the direction of positive flow (normalised here).
        lower, upper: optional box [m]; only crossings whose position (mid-way between the two
            samples) lies inside count, so the plane can be cut down to a chute's cross-section.
        name: dataset group name.

    A crossing in the normal's direction adds the particle's mass, one against it subtracts it
    (the net flow). Each frame records the mean rate over the frame, the cumulative mass and
    particle count. Samples must be close enough that no particle crosses twice between them.
    A slot that a sink emptied and a factory refilled between two samples is not a crossing: it
    is recognised by a changed ``model.particle_id`` when the model has one, and otherwise by a
    move further than 1.5 x its speed x the time between samples + 2 radii.
    """

    def __init__(self, point, normal, *, lower=None, upper=None, name: str | None = None):
        self.point = check.vector3("MassFlowSensor.point", point)
        normal = check.vector3("MassFlowSensor.normal", normal)
        length = float(np.linalg.norm(normal))
        if length == 0.0:
            raise ValueError("MassFlowSensor.normal must be a non-zero vector")
        self.normal = normal / length
        if (lower is None) != (upper is None):
            raise ValueError("MassFlowSensor needs both lower and upper, or neither")
        self.lower = None if lower is None else check.vector3("MassFlowSensor.lower", lower)
        self.upper = None if upper is None else check.vector3("MassFlowSensor.upper", upper)
        if self.lower is not None and np.any(self.upper <= self.lower):
            raise ValueError(f"MassFlowSensor.upper must exceed lower on every axis, got {self.lower} and {self.upper}")
        self.name = _name(name, "mass_flow")
        self._side: np.ndarray | None = None
        self._x: np.ndarray | None = None
        self._active: np.ndarray | None = None
        self._speed: np.ndarray | None = None
        self._time = 0.0
        self._ids: np.ndarray | None = None
        self.total_mass = 0.0
        self.total_count = 0.0
        self._window_mass = 0.0
        self._window_start: float | None = None

    def fields(self):
        return {"mass_flow_kg_s": ((), "kg/s"), "mass_flow_t_h": ((), "t/h"), "mass_total_kg": ((), "kg"),
                "particles_total": ((), "")}

    def describe(self):
        out = {"point": self.point, "normal": self.normal}
        if self.lower is not None:
            out.update(lower=self.lower, upper=self.upper)
        return out

    def update(self, sim):
        x = _positions(sim)
        v = _velocities(sim)
        active = _active(sim)
        side = (x - self.point) @ self.normal >= 0.0
        ids = _particle_ids(sim)
        now = float(sim.time)
        if self._window_start is None:
            self._window_start = now
        if self._side is not None and len(self._side) == len(side):
            both = active & self._active
            if ids is not None and self._ids is not None:
                both &= ids == self._ids
            # a slot that a sink emptied and a factory refilled between two samples "moves" far
            # further than its speed allows: not a crossing
            span = max(now - self._time, 0.0)
            reach = np.maximum(np.linalg.norm(v, axis=1), self._speed) * span * 1.5
            reach += 2.0 * sim.model.particle_radius.numpy().astype(np.float64)
            both &= np.linalg.norm(x - self._x, axis=1) <= reach
            crossed = both & (side != self._side)
            if self.lower is not None:
                mid = 0.5 * (x + self._x)
                crossed &= np.all((mid >= self.lower) & (mid <= self.upper), axis=1)
            if crossed.any():
                mass, share = sphere_shares(sim)
                sign = np.where(side[crossed], 1.0, -1.0)
                self._window_mass += float(np.sum(sign * mass[crossed]))
                self.total_count += float(np.sum(sign * share[crossed]))
        self._side, self._x, self._active = side, x, active
        self._speed, self._time, self._ids = np.linalg.norm(v, axis=1), now, ids

    def record(self, sim):
        now = float(sim.time)
        start = now if self._window_start is None else self._window_start
        span = now - start
        rate = self._window_mass / span if span > 0.0 else 0.0
        self.total_mass += self._window_mass
        self._window_mass = 0.0
        self._window_start = now
        return {"mass_flow_kg_s": rate, "mass_flow_t_h": rate * TONNES_PER_HOUR_PER_KG_PER_S,
                "mass_total_kg": self.total_mass, "particles_total": float(self.total_count)}

    def permute_slots(self, order: np.ndarray) -> None:
        """Follow a sort of the slots (slot s now holds old slot ``order[s]``: warpdem.reorder)."""
        if self._side is not None:
            self._side, self._x, self._active, self._speed = (a[order] for a in (self._side, self._x, self._active,
                                                                                 self._speed))
            if self._ids is not None:
                self._ids = self._ids[order]

    def checkpoint_state(self):
        out = {"total_mass": self.total_mass, "total_count": self.total_count, "window_mass": self._window_mass,
               "window_start": self._window_start}
        if self._side is not None:
            out.update(side=self._side.astype(np.int8), x=self._x, active=self._active.astype(np.int8),
                       speed=self._speed, time=self._time)
            if self._ids is not None:
                out["ids"] = self._ids
        return out

    def restore_state(self, data):
        self.total_mass = float(data["total_mass"])
        self.total_count = float(data["total_count"])
        self._window_mass = float(data["window_mass"])
        self._window_start = None if data["window_start"] is None else float(data["window_start"])
        if "side" in data:
            self._side = np.asarray(data["side"]).astype(bool)
            self._x = np.asarray(data["x"], dtype=np.float64)
            self._active = np.asarray(data["active"]).astype(bool)
            self._speed = np.asarray(data["speed"], dtype=np.float64)
            self._time = float(data["time"])
            self._ids = np.asarray(data["ids"]) if "ids" in data else None


class VelocityGridSensor(Sensor):
    """Mass-weighted mean particle velocity [m/s] in a grid of boxes (a chute's velocity profile).

    Args:
        lower, upper: the gridded box [m].
        cells: boxes per axis (nx, ny, nz), each >= 1.

    Each frame records, per box, the mean velocity over the frame's samples (weighted by the mass
    in the box at each sample; NaN where no particle came), the mean speed, and the mean number of
    particles present.
    """

    def __init__(self, lower, upper, cells=(1, 1, 1), *, name: str | None = None):
        self.lower = check.vector3("VelocityGridSensor.lower", lower)
        self.upper = check.vector3("VelocityGridSensor.upper", upper)
        if np.any(self.upper <= self.lower):
            raise ValueError(f"VelocityGridSensor.upper must exceed lower on every axis, got {self.lower} and {self.upper}")
        cells = tuple(cells) if np.ndim(cells) else (cells,) * 3
        if len(cells) != 3:
            raise ValueError(f"VelocityGridSensor.cells must be 3 integers, got {cells!r}")
        self.cells = tuple(check.positive_int(f"VelocityGridSensor.cells[{k}]", c) for k, c in enumerate(cells))
        self.name = _name(name, "velocity_grid")
        self._reset()

    def _reset(self):
        shape = self.cells
        self._mass = np.zeros(shape)
        self._momentum = np.zeros((*shape, 3))
        self._speed = np.zeros(shape)
        self._count = np.zeros(shape)
        self._samples = 0

    def fields(self):
        return {"velocity": ((*self.cells, 3), "m/s"), "speed": (self.cells, "m/s"), "particle_count": (self.cells, "")}

    def describe(self):
        return {"lower": self.lower, "upper": self.upper, "cells": np.asarray(self.cells)}

    def update(self, sim):
        active = _active(sim)
        x = _positions(sim)[active]
        v = _velocities(sim)[active]
        m = sphere_shares(sim)[0][active]
        cells = np.asarray(self.cells)
        index = np.floor((x - self.lower) / (self.upper - self.lower) * cells).astype(np.int64)
        inside = np.all((index >= 0) & (index < cells), axis=1)
        flat = np.ravel_multi_index(index[inside].T, self.cells) if inside.any() else np.zeros(0, np.int64)
        size = int(np.prod(cells))
        self._mass += np.bincount(flat, m[inside], size).reshape(self.cells)
        for k in range(3):
            self._momentum[..., k] += np.bincount(flat, m[inside] * v[inside, k], size).reshape(self.cells)
        self._speed += np.bincount(flat, m[inside] * np.linalg.norm(v[inside], axis=1), size).reshape(self.cells)
        self._count += np.bincount(flat, None, size).reshape(self.cells)
        self._samples += 1

    def record(self, sim):
        if self._samples == 0:
            self.update(sim)
        with np.errstate(invalid="ignore", divide="ignore"):
            velocity = np.where(self._mass[..., None] > 0.0, self._momentum / self._mass[..., None], np.nan)
            speed = np.where(self._mass > 0.0, self._speed / self._mass, np.nan)
        count = self._count / self._samples
        self._reset()
        return {"velocity": velocity, "speed": speed, "particle_count": count}

    def permute_slots(self, order: np.ndarray) -> None:
        """Nothing to follow in a sort of the slots (the sums are per grid box, not per slot)."""

    def checkpoint_state(self):
        return {"mass": self._mass, "momentum": self._momentum, "speed": self._speed, "count": self._count,
                "samples": self._samples}

    def restore_state(self, data):
        self._mass = np.asarray(data["mass"], dtype=np.float64)
        self._momentum = np.asarray(data["momentum"], dtype=np.float64)
        self._speed = np.asarray(data["speed"], dtype=np.float64)
        self._count = np.asarray(data["count"], dtype=np.float64)
        self._samples = int(data["samples"])


GEOMETRY_KINDS = ("plane", "mesh")
WALL_LOAD_KINDS = ("plane", "mesh", "triangle")


class ContactForceSensor(Sensor):
    """Contact-force statistics at each frame [N], particle-particle apart from particle-geometry.

    For each group: number of contacts, mean, 95th percentile and maximum of the normal force
    magnitude |F_n| and of the total contact force |F_n + F_t|. Geometry is every contact kind but
    "particle" (planes now; mesh walls and belts as issue 3 reports them). NaN for an empty group.
    """

    GROUPS = ("particle_particle", "particle_geometry")
    STATS = ("mean", "p95", "max")

    def __init__(self, *, name: str | None = None):
        self.name = _name(name, "contact_forces")

    def fields(self):
        out = {}
        for group in self.GROUPS:
            out[f"{group}_count"] = ((), "")
            for quantity in ("normal", "total"):
                for stat in self.STATS:
                    out[f"{group}_{quantity}_{stat}"] = ((), "N")
        return out

    def record(self, sim):
        report = sim.contacts()
        kinds = np.asarray(report.kind)
        fn = np.linalg.norm(report.normal_force, axis=1) if len(kinds) else np.zeros(0)
        ft = np.linalg.norm(report.normal_force + report.tangential_force, axis=1) if len(kinds) else np.zeros(0)
        out = {}
        for group, mask in (("particle_particle", kinds == "particle"), ("particle_geometry", kinds != "particle")):
            out[f"{group}_count"] = float(np.count_nonzero(mask))
            for quantity, values in (("normal", fn[mask]), ("total", ft[mask])):
                stats = contact_statistics(values)
                for stat in self.STATS:
                    out[f"{group}_{quantity}_{stat}"] = stats[stat]
        return out


def contact_statistics(values: np.ndarray) -> dict[str, float]:
    """mean, 95th percentile (linear interpolation) and max of ``values``; NaN when empty."""
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        return {"mean": np.nan, "p95": np.nan, "max": np.nan}
    return {"mean": float(values.mean()), "p95": float(np.percentile(values, 95.0)), "max": float(values.max())}


class WallLoadSensor(Sensor):
    """Load on each element of the walls: each plane, each mesh wall, or each mesh triangle.

    Args:
        kind: ``"plane"`` (element = plane index), ``"mesh"`` (element = mesh wall index) or
            ``"triangle"`` (element = triangle of all mesh walls, numbered wall by wall: wall k's
            triangle j is ``face_offset[k] + j``; the triangle under each contact point is found
            with the wall's BVH).
        element_count: number of elements (planes, walls or triangles).

    At each sample the normal forces of the current contacts are summed per element; each frame
    records the mean normal force over the frame's samples [N], the peak [N], and the impact
    energy [J]: 1/2 m v_n^2 of each particle that starts touching the element, with its velocity at
    the sample before (a wear indicator). An impact that begins and ends between two samples is not seen, so sample
    at least as often as the shortest contact lasts for complete impact energies.
    """

    def __init__(self, kind: str = "plane", element_count: int | None = None, *, name: str | None = None):
        if kind not in WALL_LOAD_KINDS:
            raise ValueError(f"WallLoadSensor.kind must be one of {WALL_LOAD_KINDS}, got {kind!r}")
        if element_count is None:
            raise ValueError("WallLoadSensor.element_count must be given (planes or triangles)")
        self.kind = kind
        self.element_count = check.positive_int("WallLoadSensor.element_count", element_count)
        self.name = _name(name, f"{kind}_load")
        self._touching: set = set()
        self._v_prev: np.ndarray | None = None
        self._reset()

    @classmethod
    def planes(cls, sim, *, name: str | None = None) -> "WallLoadSensor":
        """A sensor on every plane of ``sim``."""
        return cls("plane", sim.model.plane_count, name=name)

    @classmethod
    def meshes(cls, sim, *, name: str | None = None) -> "WallLoadSensor":
        """A sensor on every mesh wall of ``sim`` (element = wall, as contacts report them now)."""
        walls = getattr(sim.model, "meshes", None)
        if walls is None:
            raise ValueError("WallLoadSensor.meshes: the scene has no mesh walls")
        return cls("mesh", walls.count, name=name)

    @classmethod
    def triangles(cls, sim, *, name: str | None = None) -> "WallLoadSensor":
        """A sensor on every triangle of every mesh wall of ``sim`` (a wear map of the chute)."""
        walls = getattr(sim.model, "meshes", None)
        if walls is None:
            raise ValueError("WallLoadSensor.triangles: the scene has no mesh walls")
        return cls("triangle", int(sum(mesh.indices.shape[0] // 3 for mesh in walls.meshes)), name=name)

    def _contacts(self, sim):
        """(particle, element, normal force vector) of the contacts this sensor watches."""
        report = sim.contacts()
        kinds = np.asarray(report.kind)
        mask = kinds == ("mesh" if self.kind == "triangle" else self.kind)
        first = np.asarray(report.first)[mask]
        element = np.asarray(report.second)[mask]
        force = np.asarray(report.normal_force)[mask].reshape(-1, 3)
        if self.kind == "triangle" and len(first):
            element = _contact_triangles(sim, first, element, force, np.asarray(report.overlap)[mask])
            keep = element >= 0
            first, element, force = first[keep], element[keep], force[keep]
        return first, element, force

    def _reset(self):
        self._force_sum = np.zeros(self.element_count)
        self._force_peak = np.zeros(self.element_count)
        self._impact = np.zeros(self.element_count)
        self._samples = 0

    def fields(self):
        n = (self.element_count,)
        return {"normal_force_mean": (n, "N"), "normal_force_peak": (n, "N"), "impact_energy": (n, "J")}

    def describe(self):
        return {"kind": self.kind, "element_count": self.element_count}

    def update(self, sim):
        first, element, force_vectors = self._contacts(sim)
        if element.size and (element.min() < 0 or element.max() >= self.element_count):
            raise ValueError(f"WallLoadSensor {self.name!r}: element index {int(element.max())} outside "
                             f"[0, {self.element_count})")
        force = np.linalg.norm(force_vectors, axis=1)
        per_element = np.bincount(element, force, self.element_count)
        self._force_sum += per_element
        self._force_peak = np.maximum(self._force_peak, per_element)
        now = set(zip(first.tolist(), element.tolist()))
        new = [k for k, key in enumerate(zip(first.tolist(), element.tolist())) if key not in self._touching]
        velocities = _velocities(sim)  # kept as the next sample's "before": never changed in place
        if new:
            new = np.asarray(new)
            # the speed of approach: the velocity at the last sample before the contact was seen
            before = self._v_prev if self._v_prev is not None and len(self._v_prev) == len(velocities) else velocities
            v = before[first[new]]
            m = sim.model.particle_mass.numpy().astype(np.float64)[first[new]]
            unit = force_vectors[new] / np.maximum(force[new], 1e-300)[:, None]
            v_n = np.sum(v * unit, axis=1)
            np.add.at(self._impact, element[new], 0.5 * m * v_n * v_n)
        self._touching = now
        self._v_prev = velocities
        self._samples += 1

    def record(self, sim):
        if self._samples == 0:
            self.update(sim)
        out = {"normal_force_mean": self._force_sum / self._samples, "normal_force_peak": self._force_peak.copy(),
               "impact_energy": self._impact.copy()}
        self._reset()
        return out

    def permute_slots(self, order: np.ndarray) -> None:
        """Follow a sort of the slots (slot s now holds old slot ``order[s]``: warpdem.reorder)."""
        new_slot = np.empty(len(order), dtype=np.int64)
        new_slot[order] = np.arange(len(order))
        self._touching = {(int(new_slot[p]), e) for p, e in self._touching}
        if self._v_prev is not None:
            self._v_prev = self._v_prev[order]

    def checkpoint_state(self):
        pairs = np.array(sorted(self._touching), dtype=np.int64).reshape(-1, 2)
        return {"force_sum": self._force_sum, "force_peak": self._force_peak, "impact": self._impact,
                "samples": self._samples, "touching": pairs,
                "v_prev": np.zeros((0, 3)) if self._v_prev is None else self._v_prev}

    def restore_state(self, data):
        self._force_sum = np.asarray(data["force_sum"], dtype=np.float64)
        self._force_peak = np.asarray(data["force_peak"], dtype=np.float64)
        self._impact = np.asarray(data["impact"], dtype=np.float64)
        self._samples = int(data["samples"])
        self._touching = {tuple(p) for p in np.asarray(data["touching"], dtype=np.int64).reshape(-1, 2).tolist()}
        v_prev = np.asarray(data["v_prev"], dtype=np.float64)
        self._v_prev = v_prev if len(v_prev) else None


def _contact_triangles(sim, first, wall, normal_force, overlap) -> np.ndarray:
    """Global triangle index under each mesh contact point (-1 if none within a radius)."""
    import warp as wp

    from .kernels.wall_load import nearest_wall_triangle

    walls = sim.model.meshes
    x = sim.state.positions.numpy().astype(np.float64)[first]
    r = sim.model.particle_radius.numpy().astype(np.float64)[first]
    n = -normal_force / np.maximum(np.linalg.norm(normal_force, axis=1), 1e-300)[:, None]
    point = x + n * (r - overlap)[:, None]
    # into each wall's own frame: world = origin + v t + R(omega t) local
    t = float(sim.time)
    origin = walls.host["origin"][wall]
    velocity = walls.linear_velocity.numpy().astype(np.float64)[wall]
    spin = walls.angular_velocity.numpy().astype(np.float64)[wall]
    rel = point - origin - velocity * t
    angle = np.linalg.norm(spin, axis=1) * t
    axis = spin / np.maximum(np.linalg.norm(spin, axis=1), 1e-300)[:, None]
    c, s = np.cos(-angle)[:, None], np.sin(-angle)[:, None]
    local = rel * c + np.cross(axis, rel) * s + axis * np.sum(axis * rel, axis=1)[:, None] * (1.0 - c)
    device = sim.model.device
    face = wp.zeros(len(first), dtype=wp.int32, device=device)
    wp.launch(nearest_wall_triangle, dim=len(first), device=device, inputs=[
        walls.ids, wp.array(wall.astype(np.int32), dtype=wp.int32, device=device),
        wp.array(local.astype(np.float32), dtype=wp.vec3, device=device), float(r.max()), face])
    face = face.numpy()
    offsets = np.concatenate([[0], np.cumsum([m.indices.shape[0] // 3 for m in walls.meshes])])
    return np.where(face >= 0, offsets[wall] + face, -1)


def sphere_shares(sim) -> tuple[np.ndarray, np.ndarray]:
    """(mass [kg], particle count) that each sphere slot stands for: a free sphere its own mass and
    1; each of a clump's n spheres 1/n of the clump's mass and of one particle, so that sums over
    spheres (crossings of a plane, mass in a box) count a clump once (one host copy per reading
    scope)."""
    return sim.read_once("sphere_shares", lambda: _sphere_shares(sim))


def _sphere_shares(sim) -> tuple[np.ndarray, np.ndarray]:
    mass = sim.model.particle_mass.numpy().astype(np.float64)
    share = np.ones_like(mass)
    bodies = sim.model.bodies
    if bodies is not None:
        body = bodies.sphere_body.numpy()
        member = body >= 0
        share[member] = 1.0 / bodies.sphere_count.numpy()[body[member]]
    return mass * share, share
