"""Mesh walls: triangle surfaces from CAD files (STL, OBJ, PLY through trimesh) or arrays.

A wall is a set of triangles with one material. Walls need not be closed (a chute's liner, a
belt's carrying surface); triangles are two-sided. A wall is either fixed, moves rigidly with a
prescribed translation and rotation, or is a belt (fixed triangles with a surface velocity).
Contacts are evaluated by :mod:`warpdem.kernels.mesh`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from . import _validate as check


@dataclass
class BeltMotion:
    """Surface velocity of a belt: ``speed`` [m/s] along ``direction`` on the run, and
    omega x r around the head pulley (axis through ``pulley_center`` along ``pulley_axis``,
    radius ``pulley_radius`` [m]) for points past the pulley centre along ``direction``."""

    speed: float
    direction: np.ndarray
    pulley_center: np.ndarray
    pulley_axis: np.ndarray
    pulley_radius: float


@dataclass
class Surface:
    """A wall the scene holds, by name: what builders return so sensors and outputs can refer to it."""

    name: str
    index: int
    """Index of the wall in the model's mesh walls (``ContactReport.second`` for mesh contacts)."""
    triangle_count: int
    lower: np.ndarray
    """Bounding box of the wall at t = 0 [m]."""
    upper: np.ndarray


@dataclass
class MeshWallSpec:
    """One wall as the scene collects it (host data, float64)."""

    name: str
    vertices: np.ndarray
    """(v, 3) [m], world frame at t = 0."""
    faces: np.ndarray
    """(f, 3) int32."""
    material: int
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """Point the wall rotates about [m] (at t = 0)."""
    linear_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """Translation velocity [m/s]."""
    angular_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """Rotation rate about ``origin`` [rad/s], world frame."""
    belt: BeltMotion | None = None


def check_triangles(field_name: str, vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Validated (vertices float64 (v, 3), faces int32 (f, 3)); ValueError naming the field."""
    try:
        v = np.asarray(vertices, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{field_name}.vertices must be an (n, 3) array of real numbers") from None
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 3:
        raise ValueError(f"{field_name}.vertices must have shape (n >= 3, 3), got {v.shape}: the mesh is empty")
    bad = ~np.all(np.isfinite(v), axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(f"{field_name}.vertices[{k}] is not finite: {v[k].tolist()}")
    try:
        f_raw = np.asarray(faces)
        if f_raw.size and not np.issubdtype(f_raw.dtype, np.integer):
            if not np.all(np.equal(np.mod(f_raw, 1), 0)):
                raise ValueError
        f = f_raw.astype(np.int64)
    except (TypeError, ValueError):
        raise ValueError(f"{field_name}.faces must be an (m, 3) array of vertex indices") from None
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 1:
        raise ValueError(f"{field_name}.faces must have shape (m >= 1, 3), got {f.shape}: the mesh is empty")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"{field_name}.faces must index vertices 0..{len(v) - 1}, got range {f.min()}..{f.max()}")
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    if not np.any(area > 0.0):
        raise ValueError(f"{field_name}.faces: every triangle has zero area")
    return v, f.astype(np.int32)


def load_mesh(path, *, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of a mesh file (STL, OBJ, PLY, anything trimesh reads) as (vertices [m], faces).

    Args:
        path: the file.
        scale: factor from file units to metres (> 0): 0.001 for a CAD file in millimetres.
    """
    scale = check.positive("add_mesh.scale", scale)
    if not isinstance(path, (str, os.PathLike)):
        raise ValueError(f"add_mesh.path must be a file path, got {type(path).__name__}")
    if not os.path.isfile(path):
        raise ValueError(f"add_mesh.path: mesh file {os.fspath(path)!r} does not exist")
    import trimesh

    try:
        loaded = trimesh.load(os.fspath(path), force="mesh", process=False)
    except Exception as error:  # trimesh raises many kinds for unreadable files
        raise ValueError(f"add_mesh.path: cannot read mesh file {os.fspath(path)!r}: {error}") from None
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))))
    if len(faces) == 0 or len(vertices) == 0:
        raise ValueError(f"add_mesh.path: mesh file {os.fspath(path)!r} holds no triangles (empty mesh)")
    return vertices * scale, faces


def rigid_motion(field_name: str, origin, linear_velocity, angular_velocity):
    return (check.vector3(f"{field_name}.origin", origin),
            check.vector3(f"{field_name}.linear_velocity", linear_velocity),
            check.vector3(f"{field_name}.angular_velocity", angular_velocity))


@dataclass
class MeshWalls:
    """Mesh walls on the device (part of :class:`warpdem.model.Model`).

    Every wall has its own ``wp.Mesh`` (vertices in the wall's frame: world minus the frame's
    origin, for the BVH walks); ``corners`` repeats all walls' triangles, three corners a global
    face (wall k's faces are ``face_offset[k]`` on), so that the contact kernel reads a triangle's
    corners in one step (no vertex numbers to load first), and ``face_wall`` says whose each face is.

    The frame's origin is the point a rotating wall turns about, and the centre of the bounding
    box of a wall that does not rotate (for which any origin gives the same motion). It is held
    as ``origin + origin_residuals`` (float32 and its round-off), and vertices are stored relative
    to it, so a wall 1 km from the world origin keeps the precision of a wall at it: its
    vertices are not rounded to the float32 spacing at 1 km (6e-5 m), and the contact kernel
    measures a particle's position relative to the frame with the same compensated sum as the
    particle's own position. ``host["origin"]`` is the exact origin (float64).
    """

    count: int
    meshes: list
    """The ``wp.Mesh`` objects (kept alive here)."""
    ids: wp.array
    corners: wp.array
    """vec3 (3 * faces,): corners a, b, c of global face g at 3 g, 3 g + 1, 3 g + 2, in its wall's frame [m]."""
    face_wall: wp.array
    """int32 (faces,): the wall of each global face."""
    face_offset: wp.array
    lower: wp.array
    """Bounding box of each wall in its own frame [m]."""
    upper: wp.array
    material: wp.array
    origin: wp.array
    """Origin of each wall's frame at t = 0 [m] (float32 part)."""
    origin_residuals: wp.array
    """Round-off of ``origin`` [m]: the frame's origin is origin + origin_residuals."""
    linear_velocity: wp.array
    angular_velocity: wp.array
    belt_speed: wp.array
    belt_direction: wp.array
    belt_pulley_center: wp.array
    belt_pulley_axis: wp.array
    belt_pulley_radius: wp.array
    moving: bool
    """Some wall moves rigidly."""
    belts: bool
    """Some wall has a belt surface velocity."""
    names: list[str]
    host: dict

    @classmethod
    def build(cls, specs: list[MeshWallSpec], device) -> "MeshWalls":
        meshes, all_corners, face_wall, offsets, lowers, uppers = [], [], [], [], [], []
        origins = np.array([frame_origin(s) for s in specs], dtype=np.float64).reshape(-1, 3)
        origin_hi = origins.astype(np.float32)
        origin_lo = (origins - origin_hi.astype(np.float64)).astype(np.float32)
        origins = origin_hi.astype(np.float64) + origin_lo.astype(np.float64)  # exactly what the device holds
        face_base = 0
        for spec, frame in zip(specs, origins):
            local = (spec.vertices - frame).astype(np.float32)
            points = wp.array(local, dtype=wp.vec3, device=device)
            idx = spec.faces.reshape(-1).astype(np.int32)
            # SAH on every device: the best tree for AABB queries (CUDA's default, LBVH, builds
            # faster but walks slower), and the same tree, so the same order of the triangles a
            # query returns, on the CPU and on CUDA (the walls are built once, never refitted)
            meshes.append(wp.Mesh(points=points, indices=wp.array(idx, dtype=wp.int32, device=device),
                                  bvh_constructor="sah"))
            all_corners.append(local[spec.faces.reshape(-1)])
            face_wall.append(np.full(len(spec.faces), len(offsets), dtype=np.int32))
            offsets.append(face_base)
            lowers.append(local.min(axis=0))
            uppers.append(local.max(axis=0))
            face_base += len(spec.faces)

        def v3(rows):
            return wp.array(np.asarray(rows, dtype=np.float32).reshape(-1, 3), dtype=wp.vec3, device=device)

        def f32(values):
            return wp.array(np.asarray(values, dtype=np.float32), dtype=float, device=device)

        zero = np.zeros(3)
        belts = [s.belt for s in specs]
        moving = any(np.any(s.linear_velocity != 0.0) or np.any(s.angular_velocity != 0.0) for s in specs)
        return cls(
            count=len(specs),
            meshes=meshes,
            ids=wp.array(np.array([m.id for m in meshes], dtype=np.uint64), dtype=wp.uint64, device=device),
            corners=v3(np.concatenate(all_corners)),
            face_wall=wp.array(np.concatenate(face_wall), dtype=wp.int32, device=device),
            face_offset=wp.array(np.array(offsets, dtype=np.int32), dtype=wp.int32, device=device),
            lower=v3(lowers),
            upper=v3(uppers),
            material=wp.array(np.array([s.material for s in specs], dtype=np.int32), dtype=wp.int32, device=device),
            origin=v3(origin_hi),
            origin_residuals=v3(origin_lo),
            linear_velocity=v3([s.linear_velocity for s in specs]),
            angular_velocity=v3([s.angular_velocity for s in specs]),
            belt_speed=f32([b.speed if b else 0.0 for b in belts]),
            belt_direction=v3([b.direction if b else zero for b in belts]),
            belt_pulley_center=v3([b.pulley_center if b else zero for b in belts]),
            belt_pulley_axis=v3([b.pulley_axis if b else zero for b in belts]),
            belt_pulley_radius=f32([b.pulley_radius if b else 0.0 for b in belts]),
            moving=bool(moving),
            belts=any(b is not None and b.speed != 0.0 for b in belts),
            names=[s.name for s in specs],
            host={"material": np.array([s.material for s in specs], dtype=np.int32), "origin": origins,
                  "lower": np.array([s.vertices.min(axis=0) for s in specs]),
                  "upper": np.array([s.vertices.max(axis=0) for s in specs])},
        )


def frame_origin(spec: MeshWallSpec) -> np.ndarray:
    """Origin of a wall's frame [m]: the pivot of a rotating wall, else its bounding box's centre."""
    if np.any(spec.angular_velocity != 0.0):
        return np.asarray(spec.origin, dtype=np.float64)
    return 0.5 * (spec.vertices.min(axis=0) + spec.vertices.max(axis=0))


def rotation_matrix(field_name: str, quaternion) -> np.ndarray:
    """3 x 3 matrix of a unit quaternion (x, y, z, w); ValueError naming the field otherwise."""
    try:
        q = np.asarray(quaternion, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{field_name} must be a quaternion (x, y, z, w)") from None
    if q.shape != (4,) or not np.all(np.isfinite(q)) or abs(np.linalg.norm(q) - 1.0) > 1e-6:
        raise ValueError(f"{field_name} must be a unit quaternion (x, y, z, w), got {quaternion!r}")
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
