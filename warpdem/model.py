"""Data of a simulation: the static Model, the changing State and the contact history.

These classes hold arrays only; kernels live in ``warpdem.kernels`` and the step in
``warpdem.solver``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import warp as wp

from .contact_models import ContactModel
from .materials import Material


@dataclass(frozen=True)
class Features:
    """The effects a scene calls for; the solver compiles only these into its kernels."""

    rolling_friction: bool
    """Some material pair has mu_r > 0."""
    planes: bool
    """The scene has infinite walls."""
    meshes: bool = False
    """The scene has triangle-mesh walls (chutes, belts)."""
    removal: bool = False
    """Particles leaving the domain box or entering a sink are removed."""


@dataclass
class Model:
    """Static description of a scene on one device (built by ``Scene.finalize``)."""

    device: wp.context.Device
    contact_model: ContactModel
    features: Features
    gravity: tuple[float, float, float]
    """g [m/s^2]."""
    materials: list[Material]
    particle_count: int
    particle_radius: wp.array
    """r [m], float32 (particle_count,)."""
    particle_mass: wp.array
    """m [kg]."""
    particle_inv_mass: wp.array
    """1/m [1/kg]."""
    particle_inv_inertia: wp.array
    """1/I [1/(kg m^2)] of a solid sphere, I = 2/5 m r^2."""
    particle_material: wp.array
    """Index into ``materials``, int32."""
    particle_active: wp.array
    """1 for particles in the simulation, 0 for removed ones, int32."""
    pair_properties: wp.array
    """PairProperties (material_count, material_count)."""
    pair_properties_host: list[list[dict]]
    plane_count: int
    plane_point: wp.array
    """A point on each plane [m]."""
    plane_normal: wp.array
    """Unit normal of each plane, pointing to the side where particles live."""
    plane_material: wp.array
    plane_point_residuals: wp.array | None = None
    """Round-off of ``plane_point`` [m] (the point is plane_point + plane_point_residuals), so
    walls 1 km from the origin sit where they were given, as particles do."""
    host: dict = field(default_factory=dict)
    """numpy copies of the constants (radius, mass, inertia, material, plane data)."""
    meshes: "MeshWalls | None" = None
    """Triangle-mesh walls (:class:`warpdem.geometry.MeshWalls`), or None."""
    removal: "Removal | None" = None
    """Domain box and sinks (:class:`warpdem.factory.Removal`), or None."""
    bodies: "ClumpBodies | None" = None
    """Rigid multi-sphere clumps (:class:`warpdem.clumps.ClumpBodies`), or None."""

    @property
    def min_radius(self) -> float:
        return float(self.host["radius"].min())

    @property
    def max_radius(self) -> float:
        return float(self.host["radius"].max())

    @property
    def particle_id(self) -> np.ndarray | None:
        """Persistent id of the particle in each slot (host int64 (particle_count,), -1 for a
        free slot; ``Simulation`` numbers them), or None before a Simulation has: the outputs'
        "id", and what sensors and the ledger use to tell a refilled slot from a moved particle.
        A particle keeps its id when a factory refills other slots or a sort moves it."""
        return self.host.get("particle_id")


@dataclass
class State:
    """What changes every step."""

    positions: wp.array
    """x [m], vec3 (particle_count,)."""
    velocities: wp.array
    """v [m/s]."""
    angular_velocities: wp.array
    """omega [rad/s], world frame."""
    orientations: wp.array
    """q, unit quaternion (x, y, z, w), body to world."""
    forces: wp.array
    """Contact force on each particle [N] (gravity excluded)."""
    torques: wp.array
    """Contact torque about each particle's centre [N m]."""
    dissipated: wp.array
    """Energy each particle's contacts have dissipated [J], vec3d: (normal damping, sliding and
    tangential damping, rolling friction)."""
    position_residuals: wp.array | None = None
    """Round-off of ``positions`` [m], vec3: the position is ``positions + position_residuals``
    (a compensated float32 pair, ~48 bits). The drift keeps it, contacts add it to the
    separations; code that writes ``positions`` directly should zero it there."""
    time: wp.array | None = None
    """Simulation time [s] on the device, float64 (1,): moving walls read it (no host sync)."""
    wall_work: wp.array | None = None
    """Work done on each particle by belts and moving walls [J], float64 (particle_count,),
    cumulative (kept when a slot is reused); None without mesh walls."""
    bodies: "ClumpState | None" = None
    """State of the clumps (:class:`warpdem.clumps.ClumpState`), or None without clumps."""


@dataclass
class ContactHistory:
    """Per-particle contact rows (tangential and rolling springs) against particles and planes,
    and against mesh walls, each held once and rebuilt in place each step.

    The rolling rows (``rolling``, ``mesh_rolling``) hold the EPSD rolling spring's torque [N m]
    on the particle; they have no columns (shape (particle_count, 0)) unless the scene uses the
    EPSD rolling law (``ContactModel(rolling_model="epsd")`` and some mu_r > 0)."""

    other: wp.array
    """int32 (particle_count, capacity): partner of each contact: particles ascending, then the
    planes touched, ascending, plane p listed as particle_count + p. On the CPU (``Solver.half_pairs``)
    a row lists only the particles above its own index: each pair is held once, in its lower
    index's row (see :mod:`warpdem.kernels.contacts`)."""
    spring: wp.array
    """vec3 (particle_count, capacity): tangential displacement [m]."""
    count: wp.array
    """int32 (particle_count,): contacts (particles and planes) in each row."""
    rolling: wp.array | None = None
    """vec3 (particle_count, capacity or 0): rolling-spring torque of each contact [N m]."""
    mesh_wall: wp.array | None = None
    """int32 (particle_count, MESH_SLOTS): wall of each mesh contact (None without meshes)."""
    mesh_normal: wp.array | None = None
    """vec3 (particle_count, MESH_SLOTS): unit normal of each mesh contact, centre towards wall (matches history)."""
    mesh_spring: wp.array | None = None
    """vec3 (particle_count, MESH_SLOTS): tangential displacement of each mesh contact [m]."""
    mesh_overlap: wp.array | None = None
    """float (particle_count, MESH_SLOTS): overlap of each mesh contact [m]."""
    mesh_count: wp.array | None = None
    """int32 (particle_count,): mesh contacts in each row."""
    mesh_rolling: wp.array | None = None
    """vec3 (particle_count, MESH_SLOTS or 0): rolling-spring torque of each mesh contact [N m]."""

    @classmethod
    def allocate(cls, particle_count: int, capacity: int, device, *, mesh_slots: int = 0,
                 rolling_history: bool = False) -> "ContactHistory":
        def rows(dtype, columns=capacity):
            return wp.zeros((particle_count, columns), dtype=dtype, device=device)

        def rolling_rows(columns):
            return rows(wp.vec3, columns if rolling_history else 0)

        def mesh_rows(dtype, shape=None):
            shape = (particle_count, mesh_slots) if shape is None else shape
            return wp.zeros(shape, dtype=dtype, device=device) if mesh_slots else None

        return cls(
            other=rows(wp.int32),
            spring=rows(wp.vec3),
            count=wp.zeros(particle_count, dtype=wp.int32, device=device),
            rolling=rolling_rows(capacity),
            mesh_rolling=rolling_rows(mesh_slots) if mesh_slots else None,
            mesh_wall=mesh_rows(wp.int32),
            mesh_normal=mesh_rows(wp.vec3),
            mesh_spring=mesh_rows(wp.vec3),
            mesh_overlap=mesh_rows(float),
            mesh_count=mesh_rows(wp.int32, (particle_count,)),
        )

    @property
    def capacity(self) -> int:
        return self.other.shape[1]

    def widen(self, capacity: int):
        """Hold the particle rows in ``capacity`` columns (>= the current ones), in place: each
        entry keeps its column, the new columns are empty and the counts unchanged, so no contact
        loses its springs. One array at a time, the old one freed before the next is made (device
        memory holds one array twice at most); the mesh rows (fixed size) stay as they are."""
        old = self.capacity
        if capacity < old:
            raise ValueError(f"contact rows can only widen: {capacity} columns < the {old} they hold")
        for name in ("other", "spring", "rolling"):
            rows = getattr(self, name)
            if rows is None:
                continue
            wider = wp.zeros((rows.shape[0], capacity if rows.shape[1] else 0), dtype=rows.dtype, device=rows.device)
            if rows.size:
                wp.copy(wider[:, :old], rows)  # a strided view: the first ``old`` columns
            setattr(self, name, wider)
            del rows  # the old rows go before the next are allocated


def as_numpy(array: wp.array) -> np.ndarray:
    return array.numpy()
