"""Multi-sphere particles (clumps): templates, their mass properties, and a library of shapes.

Mass properties of a union of spheres. Overlapping spheres must not count their shared volume
twice, so the union is integrated directly: the template's bounding box is cut into a regular
grid of vertical columns; in each column every sphere covers one exact z-interval, the
intervals are merged (the union), and the integrals of 1, z and z^2 along each merged interval
are exact. Only the 2-D sum over columns (midpoint rule, ``resolution`` columns along the longer
side) is approximate. At the default resolution (400) the volume and inertia of two overlapping
spheres match the closed forms to better than 1e-4 (tests check 1e-3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import _validate as check


@dataclass(frozen=True)
class MassProperties:
    """Mass properties of a template for one density, in the template's own (input) frame."""

    mass: float
    """m [kg]."""
    center_of_mass: np.ndarray
    """[m], (3,)."""
    inertia: np.ndarray
    """Inertia tensor about the centre of mass [kg m^2], (3, 3)."""


def union_of_spheres_moments(offsets: np.ndarray, radii: np.ndarray, resolution: int = 400):
    """Volume [m^3], first moment [m^4] (3,) and second moments [m^5] (3, 3) of a union of spheres.

    Second moments are integral x_i x_j dV about the frame origin.
    """
    lo = (offsets - radii[:, None]).min(axis=0)
    hi = (offsets + radii[:, None]).max(axis=0)
    step = max(hi[0] - lo[0], hi[1] - lo[1]) / resolution
    xs = lo[0] + step * (np.arange(int(math.ceil((hi[0] - lo[0]) / step))) + 0.5)
    ys = lo[1] + step * (np.arange(int(math.ceil((hi[1] - lo[1]) / step))) + 0.5)
    x, y = np.meshgrid(xs, ys, indexing="ij")
    x, y = x.ravel(), y.ravel()
    # each sphere's z-interval in each column (empty where the column misses the sphere)
    h2 = radii[None, :] ** 2 - (x[:, None] - offsets[None, :, 0]) ** 2 - (y[:, None] - offsets[None, :, 1]) ** 2
    hit = h2 > 0.0
    h = np.sqrt(np.where(hit, h2, 0.0))
    start = np.where(hit, offsets[None, :, 2] - h, np.inf)
    end = np.where(hit, offsets[None, :, 2] + h, -np.inf)
    order = np.argsort(start, axis=1)
    start = np.take_along_axis(start, order, axis=1)
    end = np.take_along_axis(end, order, axis=1)
    moments = np.zeros((len(x), 3))  # integral of 1, z, z^2 along the column

    def close(a, b, mask):
        a, b = np.where(mask, a, 0.0), np.where(mask, b, 0.0)
        moments[:, 0] += b - a
        moments[:, 1] += (b**2 - a**2) / 2.0
        moments[:, 2] += (b**3 - a**3) / 3.0

    cur_a, cur_b = start[:, 0].copy(), end[:, 0].copy()
    for k in range(1, len(radii)):
        a, b = start[:, k], end[:, k]
        valid = np.isfinite(a)
        separate = valid & (a > cur_b)
        close(cur_a, cur_b, separate & np.isfinite(cur_a))
        cur_a = np.where(separate, a, cur_a)
        cur_b = np.where(separate, b, np.where(valid, np.maximum(cur_b, b), cur_b))
    close(cur_a, cur_b, np.isfinite(cur_a))
    area = step * step
    length, zm, zz = moments.T * area
    volume = length.sum()
    first = np.array([(x * length).sum(), (y * length).sum(), zm.sum()])
    second = np.empty((3, 3))
    second[0, 0] = (x * x * length).sum()
    second[1, 1] = (y * y * length).sum()
    second[2, 2] = zz.sum()
    second[0, 1] = second[1, 0] = (x * y * length).sum()
    second[0, 2] = second[2, 0] = (x * zm).sum()
    second[1, 2] = second[2, 1] = (y * zm).sum()
    return volume, first, second


class ClumpTemplate:
    """A rigid particle made of spheres, given in its own frame.

    Args:
        spheres: sequence of (offset (3,) [m], radius [m]).
        mass: optional mass [kg] overriding the integrated one (with ``inertia``).
        inertia: optional inertia tensor about the centre of mass [kg m^2], (3, 3) or principal (3,).
        name: label carried to outputs.
        resolution: columns along the longer side for the union integration.

    The body frame used in simulation has its origin at the centre of mass and its axes on
    the principal axes (``rotation`` maps body-frame vectors to this template's input frame).
    """

    def __init__(self, spheres, *, mass: float | None = None, inertia=None, name: str = "clump",
                 resolution: int = 400):
        try:
            items = [(np.asarray(o, dtype=np.float64), float(r)) for o, r in spheres]
        except (TypeError, ValueError):
            raise ValueError("ClumpTemplate.spheres must be a sequence of (offset (x, y, z), radius)") from None
        if not items:
            raise ValueError("ClumpTemplate.spheres must hold at least one sphere")
        self.offsets = np.stack([check.vector3(f"ClumpTemplate.spheres[{k}].offset", o) for k, (o, _) in enumerate(items)])
        self.radii = np.array([check.positive(f"ClumpTemplate.spheres[{k}].radius", r, "m")
                               for k, (_, r) in enumerate(items)])
        self.name = str(name)
        if (mass is None) != (inertia is None):
            raise ValueError("ClumpTemplate needs both mass [kg] and inertia [kg m^2], or neither")
        self.given_mass = None if mass is None else check.positive("ClumpTemplate.mass", mass, "kg")
        self.given_inertia = None
        if inertia is not None:
            tensor = np.asarray(inertia, dtype=np.float64)
            if tensor.shape == (3,):
                tensor = np.diag(tensor)
            if tensor.shape != (3, 3) or not np.all(np.isfinite(tensor)) or not np.allclose(tensor, tensor.T):
                raise ValueError("ClumpTemplate.inertia must be a symmetric (3, 3) tensor or 3 principal moments [kg m^2]")
            if np.any(np.linalg.eigvalsh(tensor) <= 0.0):
                raise ValueError("ClumpTemplate.inertia must be positive definite")
            self.given_inertia = tensor
        self.volume, first, second = union_of_spheres_moments(self.offsets, self.radii, check.positive_int(
            "ClumpTemplate.resolution", resolution))
        self.center_of_mass_offset = first / self.volume
        c = self.center_of_mass_offset
        second_c = second / self.volume - np.outer(c, c)  # per unit volume, about the centre
        self._inertia_per_density = self.volume * (np.trace(second_c) * np.eye(3) - second_c)
        if len(self.radii) == 1:  # a single sphere: the closed forms, so it matches a plain sphere exactly
            r = self.radii[0]
            self.volume = 4.0 / 3.0 * math.pi * r**3
            self.center_of_mass_offset = self.offsets[0].copy()
            self._inertia_per_density = 0.4 * self.volume * r * r * np.eye(3)

    @property
    def sphere_count(self) -> int:
        return len(self.radii)

    @property
    def min_radius(self) -> float:
        return float(self.radii.min())

    def mass_properties(self, density: float) -> MassProperties:
        """Mass, centre of mass and inertia for ``density`` [kg/m^3] (or the given overrides)."""
        if self.given_mass is not None:
            return MassProperties(self.given_mass, self.center_of_mass_offset.copy(), self.given_inertia.copy())
        return MassProperties(density * self.volume, self.center_of_mass_offset.copy(),
                              density * self._inertia_per_density)

    def body_frame(self, density: float):
        """(mass, principal moments (3,), rotation (3, 3) body->template, offsets in the body frame)."""
        props = self.mass_properties(density)
        moments, axes = np.linalg.eigh(props.inertia)
        if np.linalg.det(axes) < 0.0:
            axes[:, 2] = -axes[:, 2]
        body_offsets = (self.offsets - props.center_of_mass) @ axes
        return props.mass, moments, axes, body_offsets


# -- library of bulk-material shapes -------------------------------------------------------------

def sphere(radius: float) -> ClumpTemplate:
    """A single sphere as a template (behaves exactly as a plain sphere)."""
    return ClumpTemplate([((0.0, 0.0, 0.0), radius)], name="sphere")


def pair(radius: float, *, spacing: float = 1.0) -> ClumpTemplate:
    """Two equal spheres of ``radius`` [m], centres ``spacing`` radii apart along x (overlap if < 2)."""
    d = 0.5 * check.positive("pair.spacing", spacing) * radius
    return ClumpTemplate([((-d, 0.0, 0.0), radius), ((d, 0.0, 0.0), radius)], name="pair")


def rock3(radius: float, *, spacing: float = 1.2) -> ClumpTemplate:
    """The seed's rock: three equal spheres of ``radius`` [m] on an equilateral triangle whose
    side is ``spacing`` radii (overlapping for spacing < 2), in the xy-plane."""
    side = check.positive("rock3.spacing", spacing) * radius
    ring = side / math.sqrt(3.0)
    angles = np.radians([90.0, 210.0, 330.0])
    return ClumpTemplate([((ring * math.cos(a), ring * math.sin(a), 0.0), radius) for a in angles], name="rock3")


def tetra4(radius: float, *, spacing: float = 1.2) -> ClumpTemplate:
    """Four equal spheres of ``radius`` [m] on a regular tetrahedron with edge ``spacing`` radii."""
    edge = check.positive("tetra4.spacing", spacing) * radius
    corners = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=np.float64)
    corners *= edge / (2.0 * math.sqrt(2.0))
    return ClumpTemplate([(c, radius) for c in corners], name="tetra4")


SHAPES = {"sphere": sphere, "pair": pair, "rock3": rock3, "tetra4": tetra4}
"""Named shapes, each a function of the sphere radius [m] (and an optional spacing in radii)."""


# -- data of the clumps of a finalized scene -----------------------------------------------------

@dataclass
class ClumpBodies:
    """Static data of the rigid clumps of a Model (their spheres are ordinary particles whose
    inverse mass is 0, so the sphere integrator leaves them to the clump integrator)."""

    count: int
    mass: "wp.array"
    """M [kg] per clump."""
    inv_mass: "wp.array"
    inertia: "wp.array"
    """Principal moments [kg m^2] (vec3), body frame on the principal axes."""
    active: "wp.array"
    first_sphere: "wp.array"
    """Index of each clump's first sphere (its spheres are contiguous), int32."""
    sphere_count: "wp.array"
    sphere_body: "wp.array"
    """Clump of each sphere, int32 (-1 for free spheres, own index otherwise unused)."""
    sphere_offset: "wp.array"
    """Position of each sphere in its clump's body frame [m] (vec3; zero for free spheres)."""
    template: np.ndarray
    """Index into ``templates`` per clump."""
    templates: list
    host: dict


@dataclass
class ClumpState:
    """What changes each step for the clumps (centre of mass, orientation, velocities, loads)."""

    positions: "wp.array"
    """Centres of mass [m] (float32; add ``position_residuals`` for the compensated value)."""
    position_residuals: "wp.array"
    """Float32 round-off of ``positions`` [m] (compensated drift, as for spheres)."""
    velocities: "wp.array"
    angular_momenta: "wp.array"
    """Angular momentum in the body (principal-axes) frame [kg m^2/s]: the integrated variable."""
    angular_velocities: "wp.array"
    """World frame [rad/s], derived from the angular momentum each step."""
    orientations: "wp.array"
    """Body (principal axes) to world."""
    forces: "wp.array"
    torques: "wp.array"
    """About the centre of mass [N m]."""


def quaternion_from_matrix(m: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix."""
    w = math.sqrt(max(0.0, 1.0 + m[0, 0] + m[1, 1] + m[2, 2])) / 2.0
    x = math.sqrt(max(0.0, 1.0 + m[0, 0] - m[1, 1] - m[2, 2])) / 2.0
    y = math.sqrt(max(0.0, 1.0 - m[0, 0] + m[1, 1] - m[2, 2])) / 2.0
    z = math.sqrt(max(0.0, 1.0 - m[0, 0] - m[1, 1] + m[2, 2])) / 2.0
    x = math.copysign(x, m[2, 1] - m[1, 2])
    y = math.copysign(y, m[0, 2] - m[2, 0])
    z = math.copysign(z, m[1, 0] - m[0, 1])
    q = np.array([x, y, z, w])
    return q / np.linalg.norm(q)


def quaternion_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a * b for quaternions (x, y, z, w)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz])


def rotation_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (x, y, z, w)."""
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def random_orientations(count: int, rng: np.random.Generator) -> np.ndarray:
    """Uniformly distributed unit quaternions (Shoemake 1992)."""
    u1, u2, u3 = rng.random((3, count))
    a, b = np.sqrt(1.0 - u1), np.sqrt(u1)
    return np.stack([a * np.sin(2 * np.pi * u2), a * np.cos(2 * np.pi * u2),
                     b * np.sin(2 * np.pi * u3), b * np.cos(2 * np.pi * u3)], axis=1)
