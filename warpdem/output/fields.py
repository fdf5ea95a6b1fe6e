"""Per-particle fields of one output frame, read from the Model and the State.

Every writer (HDF5, USD) asks :func:`particle_frame` for its arrays, so a new kind of particle
(clumps, factory-inserted particles) only has to show up here. Only active particles are listed.

Hooks, read when the Model has them (duck-typed, so issue-3/4 code can add them):

``model.particle_id``        int array (particle_count,): a persistent id per slot (factories that
                             re-use slots give a new id to each new particle); default: slot index.
``model.particle_template``  int array (particle_count,): template of each particle; default 0 (a sphere).
``model.bodies``             clumps (issue 4): each clump is listed as one row, see particle_frame.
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
    """The fields of :data:`PARTICLE_FIELDS` for the active particles, as numpy arrays.

    With clumps (``model.bodies``), a clump is one row (its centre of mass, orientation and
    velocities; template = clump template + 1; radius = bounding radius; id = particle_count +
    clump index) and its spheres are not listed; free spheres are rows as usual.
    """
    n = model.particle_count
    live = model.particle_active.numpy() != 0
    bodies = getattr(model, "bodies", None)
    if bodies is not None:
        live &= _sphere_body(bodies) < 0
    active = np.flatnonzero(live)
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
    if bodies is not None and getattr(state, "bodies", None) is not None:
        rows = _body_rows(model, bodies, state.bodies)
        out = {name: np.concatenate([out[name], rows[name].astype(out[name].dtype)]) for name in out}
    return out


def _sphere_body(bodies) -> np.ndarray:
    host = getattr(bodies, "host", {}) or {}
    if "sphere_body" in host:
        return np.asarray(host["sphere_body"])
    return bodies.sphere_body.numpy()


def body_spheres(model, body: int) -> tuple[np.ndarray, np.ndarray]:
    """(offsets (k, 3) in the body frame [m], radii (k,) [m]) of the spheres of clump ``body``."""
    bodies = model.bodies
    first = int(bodies.first_sphere.numpy()[body])
    count = int(bodies.sphere_count.numpy()[body])
    offsets = bodies.sphere_offset.numpy()[first:first + count].astype(np.float64)
    radii = model.particle_radius.numpy()[first:first + count].astype(np.float64)
    return offsets, radii


def _body_rows(model, bodies, body_state) -> dict[str, np.ndarray]:
    active = np.flatnonzero(bodies.active.numpy() != 0)
    first = bodies.first_sphere.numpy()
    count = bodies.sphere_count.numpy()
    offsets = bodies.sphere_offset.numpy().astype(np.float64)
    radius = model.particle_radius.numpy().astype(np.float64)
    bounding = np.array([np.max(np.linalg.norm(offsets[f:f + c], axis=1) + radius[f:f + c]) if c else 0.0
                         for f, c in zip(first, count)])
    material = model.particle_material.numpy()
    return {
        "id": model.particle_count + active.astype(np.int64),
        "template": np.asarray(bodies.template)[active].astype(np.int32) + 1,
        "material": material[first[active]] if len(active) else np.zeros(0, np.int32),
        "position": body_state.positions.numpy()[active].reshape(-1, 3),
        "velocity": body_state.velocities.numpy()[active].reshape(-1, 3),
        "angular_velocity": body_state.angular_velocities.numpy()[active].reshape(-1, 3),
        "orientation": body_state.orientations.numpy()[active].reshape(-1, 4),
        "radius": bounding[active],
    }


CONTACT_KINDS = {"particle": 0, "plane": 1, "mesh": 2}
"""Codes of the contact ``kind`` dataset; ``second`` is a particle, plane or mesh-wall index."""

CONTACT_FIELDS = {
    "kind": (np.int8, 1, "", "0 particle-particle, 1 particle-plane, 2 particle-mesh wall"),
    "first": (np.int64, 1, "", "particle index (forces act on it)"),
    "second": (np.int64, 1, "", "particle, plane or mesh-wall index"),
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
