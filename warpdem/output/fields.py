"""Per-particle fields of one output frame, read from the Model and the State.

Every writer (HDF5, USD) asks :func:`particle_frame` for its arrays, so a new kind of particle
(clumps, factory-inserted particles) only has to show up here. Only active particles are listed.

Hooks, read when the Model has them (duck-typed, so issue-3/4 code can add them):

``model.particle_id``        int array (particle_count,): a persistent id per slot (factories that
                             re-use slots give a new id to each new particle); default: slot index.
``model.particle_template``  int array (particle_count,): template of each particle (clump shape);
                             default 0 (a sphere).
"""

from __future__ import annotations

import numpy as np

PARTICLE_FIELDS = {
    # name: (dtype, components, unit, description)
    "id": (np.int64, 1, "", "particle id (slot index unless the model assigns ids)"),
    "template": (np.int32, 1, "", "template (shape) index; 0 is a sphere"),
    "material": (np.int32, 1, "", "material index into /scene/materials"),
    "position": (np.float32, 3, "m", "centre (of mass) x"),
    "velocity": (np.float32, 3, "m/s", "v"),
    "angular_velocity": (np.float32, 3, "rad/s", "omega, world frame"),
    "orientation": (np.float32, 4, "", "unit quaternion (x, y, z, w), body to world"),
    "radius": (np.float32, 1, "m", "sphere radius (bounding radius for clumps)"),
}


def _optional_int(model, name: str, n: int, default: np.ndarray) -> np.ndarray:
    array = getattr(model, name, None)
    if array is None:
        return default
    values = array.numpy() if hasattr(array, "numpy") else np.asarray(array)
    if values.shape != (n,):
        raise ValueError(f"Model.{name} must have shape ({n},), got {values.shape}")
    return values


def particle_frame(model, state) -> dict[str, np.ndarray]:
    """The fields of :data:`PARTICLE_FIELDS` for the active particles, as numpy arrays."""
    n = model.particle_count
    active = np.flatnonzero(model.particle_active.numpy() != 0)
    slots = np.arange(n, dtype=np.int64)
    ids = _optional_int(model, "particle_id", n, slots)
    template = _optional_int(model, "particle_template", n, np.zeros(n, dtype=np.int32))
    frame = {
        "id": ids,
        "template": template,
        "material": model.particle_material.numpy(),
        "position": state.positions.numpy(),
        "velocity": state.velocities.numpy(),
        "angular_velocity": state.angular_velocities.numpy(),
        "orientation": state.orientations.numpy(),
        "radius": model.particle_radius.numpy(),
    }
    out = {}
    for name, (dtype, components, _, _) in PARTICLE_FIELDS.items():
        values = np.asarray(frame[name])[active].astype(dtype, copy=False)
        out[name] = values.reshape(len(active), components) if components > 1 else values.reshape(len(active))
    return out


CONTACT_KINDS = {"particle": 0, "plane": 1, "mesh": 2}
"""Codes of the contact ``kind`` dataset; ``second`` is a particle, plane or triangle index."""

CONTACT_FIELDS = {
    "kind": (np.int8, 1, "", "0 particle-particle, 1 particle-plane, 2 particle-mesh triangle"),
    "first": (np.int64, 1, "", "particle index (forces act on it)"),
    "second": (np.int64, 1, "", "particle, plane or triangle index"),
    "overlap": (np.float32, 1, "m", "delta"),
    "normal_force": (np.float32, 3, "N", "on first"),
    "tangential_force": (np.float32, 3, "N", "on first"),
}


def contact_frame(report) -> dict[str, np.ndarray]:
    """A :class:`warpdem.ContactReport` as the arrays of :data:`CONTACT_FIELDS`."""
    kinds = np.asarray(report.kind)
    unknown = set(np.unique(kinds).tolist()) - set(CONTACT_KINDS)
    if unknown:
        raise ValueError(f"contact kind {sorted(unknown)} has no code in CONTACT_KINDS")
    codes = np.array([CONTACT_KINDS[k] for k in kinds.tolist()], dtype=np.int8)
    m = len(codes)
    return {
        "kind": codes,
        "first": np.asarray(report.first, dtype=np.int64).reshape(m),
        "second": np.asarray(report.second, dtype=np.int64).reshape(m),
        "overlap": np.asarray(report.overlap, dtype=np.float32).reshape(m),
        "normal_force": np.asarray(report.normal_force, dtype=np.float32).reshape(m, 3),
        "tangential_force": np.asarray(report.tangential_force, dtype=np.float32).reshape(m, 3),
    }
