"""Scene building: particles, materials and walls, then ``finalize`` into a Model and State."""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from . import _validate as check
from .contact_models import ContactModel, resolve_contact_model
from .kernels.types import PairProperties
from .materials import Interaction, Material, check_restitution, default_interaction
from .model import Features, Model, State


class Scene:
    """Collects what a simulation contains. Units are SI: metres, kilograms, seconds.

    Args:
        gravity: acceleration of gravity [m/s^2]; z is up by convention.
    """

    def __init__(self, *, gravity=(0.0, 0.0, -9.81)):
        self.gravity = check.vector3("Scene.gravity", gravity)
        self._centers: list[np.ndarray] = []
        self._radii: list[np.ndarray] = []
        self._velocities: list[np.ndarray] = []
        self._angular_velocities: list[np.ndarray] = []
        self._particle_materials: list[np.ndarray] = []
        self._materials: list[Material] = []
        self._planes: list[tuple[np.ndarray, np.ndarray, int]] = []
        self._interactions: dict[tuple[int, int], Interaction] = {}

    # -- materials ---------------------------------------------------------------------------
    def _material_index(self, material: Material, field_name: str) -> int:
        if not isinstance(material, Material):
            raise ValueError(f"{field_name} must be a warpdem.Material, got {type(material).__name__}")
        for k, m in enumerate(self._materials):
            if m is material:
                return k
        self._materials.append(material)
        return len(self._materials) - 1

    def set_interaction(self, a: Material, b: Material, *, restitution: float | None = None,
                        static_friction: float | None = None, rolling_friction: float | None = None):
        """Override the restitution [-], static and rolling friction [-] of the pair (a, b)."""
        ia = self._material_index(a, "set_interaction(a)")
        ib = self._material_index(b, "set_interaction(b)")
        key = (min(ia, ib), max(ia, ib))
        base = self._interactions.get(key, default_interaction(a, b))
        interaction = Interaction(
            restitution=base.restitution if restitution is None else check_restitution(
                "set_interaction.restitution", restitution),
            static_friction=base.static_friction if static_friction is None else check.non_negative(
                "set_interaction.static_friction", static_friction),
            rolling_friction=base.rolling_friction if rolling_friction is None else check.non_negative(
                "set_interaction.rolling_friction", rolling_friction),
        )
        self._interactions[key] = interaction

    def interaction(self, a: Material, b: Material) -> Interaction:
        ia = self._material_index(a, "interaction(a)")
        ib = self._material_index(b, "interaction(b)")
        return self._interactions.get((min(ia, ib), max(ia, ib)), default_interaction(a, b))

    # -- particles ---------------------------------------------------------------------------
    def add_sphere(self, center, radius: float, material: Material, *, velocity=(0.0, 0.0, 0.0),
                   angular_velocity=(0.0, 0.0, 0.0)) -> int:
        """Add one sphere: centre [m], radius [m], velocity [m/s], angular velocity [rad/s]. Returns its index."""
        radius = check.positive("add_sphere.radius", radius, "m")
        first = self.add_spheres([check.vector3("add_sphere.center", center)], [radius], material,
                                 velocities=[check.vector3("add_sphere.velocity", velocity)],
                                 angular_velocities=[check.vector3("add_sphere.angular_velocity", angular_velocity)])
        return int(first[0])

    def add_spheres(self, centers, radii, material: Material, *, velocities=None, angular_velocities=None) -> np.ndarray:
        """Add spheres: centres (n, 3) [m], radii (n,) or one value [m]. Returns their indices."""
        centers_a = np.asarray(centers, dtype=np.float64)
        if centers_a.ndim != 2 or centers_a.shape[1] != 3:
            raise ValueError(f"add_spheres.centers must have shape (n, 3), got {centers_a.shape}")
        n = centers_a.shape[0]
        centers_a = check.vectors3("add_spheres.centers", centers_a, n)
        radii_a = np.broadcast_to(np.asarray(radii, dtype=np.float64), (n,)).copy()
        bad = ~(np.isfinite(radii_a) & (radii_a > 0.0))
        if bad.any():
            k = int(np.argmax(bad))
            raise ValueError(f"add_spheres.radii[{k}] must be > 0 [m], got {float(radii_a[k])!r}")
        zeros = np.zeros((n, 3))
        vel = zeros if velocities is None else check.vectors3("add_spheres.velocities", velocities, n)
        ang = zeros if angular_velocities is None else check.vectors3(
            "add_spheres.angular_velocities", angular_velocities, n)
        mat = self._material_index(material, "add_spheres.material")
        start = self.particle_count
        self._centers.append(centers_a)
        self._radii.append(radii_a)
        self._velocities.append(vel)
        self._angular_velocities.append(ang)
        self._particle_materials.append(np.full(n, mat, dtype=np.int32))
        return np.arange(start, start + n)

    @property
    def particle_count(self) -> int:
        return int(sum(len(r) for r in self._radii))

    # -- walls -------------------------------------------------------------------------------
    def add_plane(self, point, normal, material: Material) -> int:
        """Add an infinite wall through ``point`` [m]; particles live on the side ``normal`` points to."""
        p = check.vector3("add_plane.point", point)
        n = check.vector3("add_plane.normal", normal)
        length = float(np.linalg.norm(n))
        if length == 0.0:
            raise ValueError("add_plane.normal must be a non-zero vector")
        self._planes.append((p, n / length, self._material_index(material, "add_plane.material")))
        return len(self._planes) - 1

    def add_box(self, lower, upper, material: Material) -> list[int]:
        """Six planes enclosing the box lower..upper [m] (particles inside). Returns plane indices."""
        lo = check.vector3("add_box.lower", lower)
        hi = check.vector3("add_box.upper", upper)
        if np.any(hi <= lo):
            raise ValueError(f"add_box.upper must exceed add_box.lower on every axis, got {lo} and {hi}")
        planes = []
        for axis in range(3):
            n = np.zeros(3)
            n[axis] = 1.0
            planes.append(self.add_plane(lo, n, material))
            planes.append(self.add_plane(hi, -n, material))
        return planes

    # -- finalize ----------------------------------------------------------------------------
    def finalize(self, contact_model: ContactModel | str = "hertz_mindlin", *, device=None) -> tuple[Model, State]:
        """Build the static :class:`Model` and the initial :class:`State` on ``device``."""
        if self.particle_count == 0:
            raise ValueError("Scene has no particles: add some with add_sphere or add_spheres")
        model_law = resolve_contact_model(contact_model)
        device = wp.get_device(device)
        radius = np.concatenate(self._radii)
        material = np.concatenate(self._particle_materials)
        density = np.array([m.density for m in self._materials])[material]
        mass = 4.0 / 3.0 * math.pi * radius**3 * density
        inertia = 0.4 * mass * radius**2

        count = len(self._materials)
        table = [[None] * count for _ in range(count)]
        structs = []
        for a in range(count):
            row = []
            for b in range(count):
                ma, mb = self._materials[a], self._materials[b]
                values = model_law.pair_properties(ma, mb, self.interaction(ma, mb))
                table[a][b] = values
                s = PairProperties()
                for key, value in values.items():
                    setattr(s, key, float(value))
                row.append(s)
            structs.append(row)
        pair_properties = wp.array([s for row in structs for s in row], dtype=PairProperties,
                                   device=device).reshape((count, count))
        rolling = any(table[a][b]["rolling_friction"] > 0.0 for a in range(count) for b in range(count))

        planes = self._planes
        plane_point = np.array([p for p, _, _ in planes], dtype=np.float32).reshape(-1, 3)
        plane_normal = np.array([n for _, n, _ in planes], dtype=np.float32).reshape(-1, 3)
        plane_material = np.array([m for _, _, m in planes], dtype=np.int32)

        def f32(a):
            return wp.array(np.asarray(a, dtype=np.float32), dtype=float, device=device)

        n = len(radius)
        model = Model(
            device=device,
            contact_model=model_law,
            features=Features(rolling_friction=rolling, planes=len(planes) > 0),
            gravity=tuple(float(g) for g in self.gravity),
            materials=list(self._materials),
            particle_count=n,
            particle_radius=f32(radius),
            particle_mass=f32(mass),
            particle_inv_mass=f32(1.0 / mass),
            particle_inv_inertia=f32(1.0 / inertia),
            particle_material=wp.array(material, dtype=wp.int32, device=device),
            particle_active=wp.ones(n, dtype=wp.int32, device=device),
            pair_properties=pair_properties,
            pair_properties_host=table,
            plane_count=len(planes),
            plane_point=wp.array(plane_point, dtype=wp.vec3, device=device),
            plane_normal=wp.array(plane_normal, dtype=wp.vec3, device=device),
            plane_material=wp.array(plane_material, dtype=wp.int32, device=device),
            host={"radius": radius, "mass": mass, "inertia": inertia, "material": material,
                  "plane_point": plane_point.astype(np.float64), "plane_normal": plane_normal.astype(np.float64),
                  "plane_material": plane_material},
        )
        identity = np.tile(np.array([0.0, 0.0, 0.0, 1.0], dtype=np.float32), (n, 1))

        def v3(a):
            return wp.array(np.asarray(a, dtype=np.float32), dtype=wp.vec3, device=device)

        state = State(
            positions=v3(np.concatenate(self._centers)),
            velocities=v3(np.concatenate(self._velocities)),
            angular_velocities=v3(np.concatenate(self._angular_velocities)),
            orientations=wp.array(identity, dtype=wp.quat, device=device),
            forces=wp.zeros(n, dtype=wp.vec3, device=device),
            torques=wp.zeros(n, dtype=wp.vec3, device=device),
            dissipated=wp.zeros(n, dtype=wp.vec3d, device=device),
        )
        return model, state
