"""Scene building: particles, materials and walls, then ``finalize`` into a Model and State."""

from __future__ import annotations

import numpy as np
import warp as wp

from . import _validate as check
from .contact_models import ContactModel, resolve_contact_model
from .kernels.insertion import PARK_OFFSET
from .geometry import MeshWalls, MeshWallSpec, Surface, check_triangles, load_mesh, rigid_motion, rotation_matrix
from .kernels.types import PairProperties, pair_properties_of
from .materials import Interaction, Material, check_restitution, default_interaction, solid_sphere_mass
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
        self._clumps: list[dict] = []
        self._meshes: list[MeshWallSpec] = []
        self._factories: list = []
        self._sinks: list = []
        self._domain: tuple[np.ndarray, np.ndarray] | None = None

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
        centers_a = check.float_array("add_spheres.centers", centers)
        if centers_a.ndim != 2 or centers_a.shape[1] != 3:
            raise ValueError(f"add_spheres.centers must have shape (n, 3), got {centers_a.shape}")
        n = centers_a.shape[0]
        centers_a = check.within_reach("add_spheres.centers", check.vectors3("add_spheres.centers", centers_a, n))
        radii_a = check.radii("add_spheres.radii", radii, n)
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

    # -- mesh walls, belts, factories, sinks (see geometry.py, conveyor.py, factory.py) -------
    def add_mesh(self, source, material: Material, *, scale: float = 1.0, rotation=(0.0, 0.0, 0.0, 1.0),
                 offset=(0.0, 0.0, 0.0), name: str | None = None, origin=(0.0, 0.0, 0.0),
                 linear_velocity=(0.0, 0.0, 0.0), angular_velocity=(0.0, 0.0, 0.0)) -> Surface:
        """Add a triangle-mesh wall (a chute, hood, liner) of one material.

        Args:
            source: a mesh file path (STL, OBJ, PLY: whatever trimesh reads), a ``trimesh.Trimesh``,
                or a (vertices, faces) pair.
            scale: file units to metres (0.001 for millimetres), applied first.
            rotation: unit quaternion (x, y, z, w) turning the scaled mesh about the file's origin.
            offset: translation [m] added last.
            name: how outputs refer to the wall (default ``mesh<k>``).
            origin: point [m] the wall rotates about (world frame at t = 0).
            linear_velocity: prescribed translation velocity [m/s].
            angular_velocity: prescribed rotation rate about ``origin`` [rad/s].

        Meshes need not be closed; triangles are two-sided. Returns the wall's :class:`Surface`.
        """
        if isinstance(source, tuple) and len(source) == 2:
            vertices, faces = check_triangles("add_mesh", *source)
            vertices = vertices * check.positive("add_mesh.scale", scale)
        elif hasattr(source, "vertices") and hasattr(source, "faces"):
            vertices, faces = check_triangles("add_mesh", source.vertices, source.faces)
            vertices = vertices * check.positive("add_mesh.scale", scale)
        else:
            vertices, faces = load_mesh(source, scale=scale)
        vertices, faces = check_triangles("add_mesh", vertices, faces)
        vertices = vertices @ rotation_matrix("add_mesh.rotation", rotation).T + check.vector3("add_mesh.offset", offset)
        o, v, w = rigid_motion("add_mesh", origin, linear_velocity, angular_velocity)
        return self._add_mesh_spec(MeshWallSpec(
            name=name or f"mesh{len(self._meshes)}", vertices=vertices, faces=faces,
            material=self._material_index(material, "add_mesh.material"), origin=o, linear_velocity=v,
            angular_velocity=w))

    def _add_mesh_spec(self, spec: MeshWallSpec) -> Surface:
        if not isinstance(spec.name, str) or not spec.name:
            raise ValueError(f"mesh name must be a non-empty string, got {spec.name!r}")
        if any(m.name == spec.name for m in self._meshes):
            raise ValueError(f"a surface named {spec.name!r} already exists: give each wall its own name")
        self._meshes.append(spec)
        return Surface(name=spec.name, index=len(self._meshes) - 1, triangle_count=len(spec.faces),
                       lower=spec.vertices.min(axis=0), upper=spec.vertices.max(axis=0))

    def add_conveyor(self, *, length: float, width: float, speed: float, head_pulley_radius: float,
                     material: Material, incline: float = 0.0, trough_angle: float = 0.0, skirts=None,
                     origin=(0.0, 0.0, 0.0), heading=(1.0, 0.0, 0.0), name: str = "conveyor",
                     transition_length: float | None = None, wrap_angle: float = 180.0,
                     resolution: float | None = None):
        """Add a conveyor belt: a fixed carrying surface whose surface moves at ``speed``.

        Args:
            length: tail to the top of the head pulley, along the belt [m].
            width: belt width [m].
            speed: belt speed [m/s] (negative runs it backwards).
            head_pulley_radius: R [m]; around the pulley the surface velocity is omega x r, omega = speed / R.
            material: the belt's material.
            incline: belt slope [deg] in [-45, 45] (positive rises towards the head).
            trough_angle: wing-roll angle of a three-roll troughed belt [deg] in [0, 60]; 0 is flat.
            skirts: a :class:`warpdem.Skirts` for skirt boards along the loading zone, or None.
            origin: tail end of the carrying surface on the centre line [m].
            heading: horizontal direction the belt runs in.
            name: prefix of the surfaces' names.
            transition_length: where the trough flattens before the pulley [m] (default: the width).
            wrap_angle: belt wrap around the head pulley [deg] in (0, 180].
            resolution: triangle size [m] (default width / 8).

        Returns a :class:`warpdem.Conveyor` with the belt's frame and named surfaces.
        """
        from .conveyor import build_conveyor

        return build_conveyor(self, length=length, width=width, speed=speed, head_pulley_radius=head_pulley_radius,
                              incline=incline, trough_angle=trough_angle, skirts=skirts, material=material,
                              origin=origin, heading=heading, name=name, transition_length=transition_length,
                              wrap_angle=wrap_angle, resolution=resolution)

    def add_factory(self, region, material: Material, sizes, *, particles_per_second: float | None = None,
                    kg_per_second: float | None = None, tonnes_per_hour: float | None = None,
                    velocity=(0.0, 0.0, 0.0), angular_velocity=(0.0, 0.0, 0.0), start: float = 0.0,
                    stop: float | None = None, interval: float = 0.01, max_attempts: int = 50, seed: int = 0,
                    capacity: int | None = None, name: str | None = None, template=None):
        """Insert particles into ``region`` at a rate (give exactly one of the three rates).

        Args:
            region: a :class:`warpdem.Region` (``Region.box(lower, upper)`` or a conveyor's
                ``feed_region(...)``); particles lie wholly inside it.
            material: the particles' material.
            sizes: radius distribution: ``Fixed``, ``Uniform``, ``Normal`` (with caps), ``Discrete``
                (by number or by mass). With a ``template``: the radius of the clump's largest
                sphere (the template is scaled by it uniformly), or None for the template as given.
            particles_per_second / kg_per_second / tonnes_per_hour: the feed rate.
            velocity: initial velocity [m/s] (for example the belt speed along the belt).
            angular_velocity: initial spin [rad/s].
            start, stop: when the factory runs [s] (stop None: until the end).
            interval: time between insertions [s]; each inserts what fell due since the last.
            max_attempts: random spots tried per particle before it waits for the next insertion.
            seed: seed of the factory's random generator (placement and sizes).
            capacity: particle slots reserved for it (default from rate and duration; slots of
                removed particles are reused); with a template, clumps (each with its spheres).
            template: a :class:`warpdem.ClumpTemplate` (e.g. ``warpdem.shapes.rock3(r)``): the
                factory emits rigid clumps, each turned by a uniformly random orientation (from
                ``seed``), placed where its bounding sphere overlaps nothing; rates count clumps
                (particles/s) or clump masses (kg/s, t/h).

        Insertion runs on the host between chunks of steps (see :mod:`warpdem.factory`). When the
        asked rate cannot be placed, a warning says so and ``Factory.shortfall`` counts it.
        """
        from .factory import make_factory

        mat = self._material_index(material, "add_factory.material")
        factory = make_factory(name or f"factory{len(self._factories)}", region, mat, material.density, sizes,
                               particles_per_second=particles_per_second, kg_per_second=kg_per_second,
                               tonnes_per_hour=tonnes_per_hour, velocity=velocity, angular_velocity=angular_velocity,
                               start=start, stop=stop, interval=interval, max_attempts=max_attempts, seed=seed,
                               capacity=capacity, template=template)
        self._factories.append(factory)
        return factory

    def set_domain(self, lower, upper):
        """Particles whose centre leaves the box lower..upper [m] are removed (mass counted)."""
        lo = check.vector3("set_domain.lower", lower)
        hi = check.vector3("set_domain.upper", upper)
        if np.any(hi <= lo):
            raise ValueError(f"set_domain.upper must exceed lower on every axis, got {lo.tolist()} and {hi.tolist()}")
        self._domain = (lo, hi)

    def add_sink(self, lower, upper, *, name: str | None = None) -> str:
        """Particles whose centre enters the box lower..upper [m] are removed; returns the sink's name."""
        from .factory import SinkSpec

        lo = check.vector3("add_sink.lower", lower)
        hi = check.vector3("add_sink.upper", upper)
        if np.any(hi <= lo):
            raise ValueError(f"add_sink.upper must exceed lower on every axis, got {lo.tolist()} and {hi.tolist()}")
        name = name or f"sink{len(self._sinks)}"
        if name == "domain" or any(s.name == name for s in self._sinks):
            raise ValueError(f"add_sink.name {name!r} is taken")
        self._sinks.append(SinkSpec(name, lo, hi))
        return name

    def _launch_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres [m] and speeds [m/s] particles start from (placed ones, and factory regions),
        for the time-step check's impact-speed estimate."""
        centers = list(self._centers)
        speeds = [np.linalg.norm(v, axis=1) for v in self._velocities]
        for f in self._factories:
            centers.append((f.region.center + f.region.half_extents @ np.abs(f.region.axes))[None, :])
            speeds.append(np.array([np.linalg.norm(f.velocity)]))
        return np.concatenate(centers), np.concatenate(speeds)

    # -- clumps (multi-sphere particles, see clumps.py) ---------------------------------------
    def add_clump(self, template, position, material: Material, *, orientation=(0.0, 0.0, 0.0, 1.0),
                  velocity=(0.0, 0.0, 0.0), angular_velocity=(0.0, 0.0, 0.0)) -> int:
        """Add one rigid multi-sphere particle; returns its clump index.

        Args:
            template: a :class:`warpdem.ClumpTemplate` (for example ``warpdem.shapes.rock3(r)``).
            position: where its centre of mass goes [m].
            orientation: unit quaternion (x, y, z, w) rotating the template's frame into the world.
            velocity: of the centre of mass [m/s]; angular_velocity: world frame [rad/s].
        """
        return int(self.add_clumps(template, [check.vector3("add_clump.position", position)], material,
                                   orientations=[orientation], velocities=[velocity],
                                   angular_velocities=[angular_velocity])[0])

    def add_clumps(self, template, positions, material: Material, *, orientations=None, velocities=None,
                   angular_velocities=None) -> np.ndarray:
        """Add clumps of one template: positions (n, 3) [m], orientations (n, 4) (x, y, z, w; default
        identity), velocities (n, 3) [m/s], angular velocities (n, 3) [rad/s]. Returns clump indices."""
        from .clumps import ClumpTemplate, quaternion_from_matrix, quaternion_multiply, rotation_matrix

        if not isinstance(template, ClumpTemplate):
            raise ValueError(f"add_clumps.template must be a warpdem.ClumpTemplate, got {type(template).__name__}")
        pos = np.asarray(positions, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 3:
            raise ValueError(f"add_clumps.positions must have shape (n, 3), got {pos.shape}")
        n = len(pos)
        pos = check.vectors3("add_clumps.positions", pos, n)
        zeros = np.zeros((n, 3))
        vel = zeros if velocities is None else check.vectors3("add_clumps.velocities", velocities, n)
        ang = zeros if angular_velocities is None else check.vectors3("add_clumps.angular_velocities",
                                                                      angular_velocities, n)
        if orientations is None:
            quats = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
        else:
            quats = np.asarray(orientations, dtype=np.float64).reshape(-1, 4) if np.size(orientations) else None
            if quats is None or quats.shape != (n, 4) or not np.all(np.isfinite(quats)):
                raise ValueError(f"add_clumps.orientations must be {n} finite quaternions (x, y, z, w)")
            norms = np.linalg.norm(quats, axis=1)
            if np.any(norms < 1e-6):
                raise ValueError("add_clumps.orientations must be non-zero quaternions")
            quats = quats / norms[:, None]
        mat = self._material_index(material, "add_clumps.material")
        mass, moments, axes, body_offsets = template.body_frame(material.density)
        q_axes = quaternion_from_matrix(axes)  # principal (body) frame -> template frame
        first_clump = len(self._clumps)
        for k in range(n):
            q_body = quaternion_multiply(quats[k], q_axes)
            arms = body_offsets @ rotation_matrix(q_body).T
            first = self.particle_count
            self.add_spheres(pos[k] + arms, template.radii, material,
                             velocities=vel[k] + np.cross(ang[k], arms), angular_velocities=np.tile(ang[k], (len(arms), 1)))
            self._clumps.append({"template": template, "first": first, "count": len(arms), "mass": mass,
                                 "inertia": moments, "offsets": body_offsets, "position": pos[k],
                                 "orientation": q_body, "velocity": vel[k], "angular_velocity": ang[k],
                                 "material": mat})
        return np.arange(first_clump, first_clump + n)

    @property
    def clump_count(self) -> int:
        return len(self._clumps)

    def _clump_members(self, mass: np.ndarray, inv_mass: np.ndarray, inv_inertia: np.ndarray, records=None):
        """Give each clump sphere its clump's mass (for m* in the contact laws), inverse mass 0 (the
        sphere integrator leaves it alone) and the clump's largest inverse principal inertia times
        its sphere count (the rolling-torque cap is shared among the clump's spheres)."""
        for c in (self._clumps if records is None else records):
            rows = slice(c["first"], c["first"] + c["count"])
            mass[rows] = c["mass"]
            inv_mass[rows] = 0.0
            inv_inertia[rows] = c["count"] / float(np.min(c["inertia"]))  # the clump's cap, shared by its spheres

    def _factory_clump_slots(self, first_sphere: int, first_body: int):
        """Reserved clumps of the clump factories (inactive; ``position`` set when parked), their
        sphere radii and materials; tells each factory its body indices and first spheres."""
        records, radius, material = [], [], []
        sphere = first_sphere
        for f in self._factories:
            r_lo, r_hi = f.sizes.bounds()
            if f._clump is None:
                sphere += f.capacity
                continue
            c = f._clump
            k = len(c["radii"])
            # the first slot at the largest size, the others at the smallest, so time-step and grid
            # estimates see the sizes to come (as for sphere factories)
            scales = np.full(f.capacity, r_lo / c["reference_radius"])
            scales[0] = r_hi / c["reference_radius"]
            f._body_slots = first_body + len(records) + np.arange(f.capacity)
            f._body_first = sphere + k * np.arange(f.capacity)
            for s in scales:
                # float32-exact mass and moments, as the factory writes them (host copies = device values)
                records.append({"template": f.template, "first": sphere, "count": k,
                                "mass": float(np.float32(c["mass"] * s**3)),
                                "inertia": (c["moments"] * s**5).astype(np.float32).astype(np.float64),
                                "offsets": c["offsets"] * s, "position": None,
                                "orientation": np.array([0.0, 0.0, 0.0, 1.0]), "velocity": np.zeros(3),
                                "angular_velocity": np.zeros(3), "material": f.material, "active": 0})
                radius.append(c["radii"] * s)
                material.append(np.full(k, f.material, dtype=np.int32))
                sphere += k
        return records, radius, material

    def _finalize_clumps(self, device, sphere_count: int, records=None):
        """(ClumpBodies, ClumpState) on ``device``, or (None, None) without clumps."""
        cs = self._clumps if records is None else records
        if not cs:
            return None, None
        from .clumps import ClumpBodies, ClumpState, rotation_matrix

        n = len(cs)
        templates = []
        for c in cs:
            if all(c["template"] is not t for t in templates):
                templates.append(c["template"])
        sphere_body = np.full(sphere_count, -1, dtype=np.int32)
        sphere_offset = np.zeros((sphere_count, 3))
        for b, c in enumerate(cs):
            sphere_body[c["first"]:c["first"] + c["count"]] = b
            sphere_offset[c["first"]:c["first"] + c["count"]] = c["offsets"]

        def arr(values, dtype):
            return wp.array(np.asarray(values, dtype=np.float32 if dtype is not wp.int32 else np.int32),
                            dtype=dtype, device=device)

        mass = np.array([c["mass"] for c in cs])
        bodies = ClumpBodies(
            count=n, mass=arr(mass, float), inv_mass=arr(1.0 / mass, float),
            inertia=arr([c["inertia"] for c in cs], wp.vec3),
            active=arr([c.get("active", 1) for c in cs], wp.int32),
            first_sphere=arr([c["first"] for c in cs], wp.int32), sphere_count=arr([c["count"] for c in cs], wp.int32),
            sphere_body=arr(sphere_body, wp.int32), sphere_offset=arr(sphere_offset, wp.vec3),
            template=np.array([next(k for k, t in enumerate(templates) if t is c["template"]) for c in cs]),
            templates=templates,
            host={"mass": mass, "inertia": np.array([c["inertia"] for c in cs]), "sphere_body": sphere_body},
        )
        state = ClumpState(
            positions=arr([c["position"] for c in cs], wp.vec3),
            position_residuals=arr([c["position"] - c["position"].astype(np.float32) for c in cs], wp.vec3),
            velocities=arr([c["velocity"] for c in cs], wp.vec3),
            angular_momenta=arr([c["inertia"] * (rotation_matrix(c["orientation"]).T @ c["angular_velocity"])
                                 for c in cs], wp.vec3),
            angular_velocities=arr([c["angular_velocity"] for c in cs], wp.vec3),
            orientations=arr([c["orientation"] for c in cs], wp.quat),
            forces=wp.zeros(n, dtype=wp.vec3, device=device), torques=wp.zeros(n, dtype=wp.vec3, device=device),
        )
        return bodies, state

    # -- finalize ----------------------------------------------------------------------------
    def finalize(self, contact_model: ContactModel | str = "hertz_mindlin", *, device=None) -> tuple[Model, State]:
        """Build the static :class:`Model` and the initial :class:`State` on ``device``."""
        if self.particle_count == 0 and not self._factories:
            raise ValueError("Scene has no particles: add some with add_sphere or add_spheres, or a factory")
        model_law = resolve_contact_model(contact_model)
        try:
            device = wp.get_device(device)
        except (ValueError, RuntimeError, TypeError) as err:
            raise ValueError(f"device must be 'cpu', 'cuda', 'cuda:N' or None, got {device!r} ({err})") from None
        placed = self.particle_count
        # factory slots: inactive and parked until filled; their radii span the factory's size
        # range (the first slot the largest) so time-step and grid estimates see the sizes to come
        # (clump factories: reserved clumps, each with its sphere slots, see _factory_clump_slots)
        slot_radius, slot_material = [np.zeros(0)], [np.zeros(0, dtype=np.int32)]
        clump_slots, clump_radius, clump_material = self._factory_clump_slots(placed, len(self._clumps))
        clump_radius, clump_material = iter(clump_radius), iter(clump_material)
        for f in self._factories:
            r_lo, r_hi = f.sizes.bounds()
            if f._clump is not None:
                for _ in range(f.capacity):
                    slot_radius.append(next(clump_radius))
                    slot_material.append(next(clump_material))
                continue
            r = np.full(f.capacity, r_lo)
            r[0] = r_hi
            slot_radius.append(r)
            slot_material.append(np.full(f.capacity, f.material, dtype=np.int32))
        radius = np.concatenate(self._radii + slot_radius)
        material = np.concatenate(self._particle_materials + slot_material)
        density = np.array([m.density for m in self._materials])[material]
        mass, inertia = solid_sphere_mass(radius, density)
        inv_mass, inv_inertia = 1.0 / mass, 1.0 / inertia
        clump_records = self._clumps + clump_slots
        self._clump_members(mass, inv_mass, inv_inertia, clump_records)

        count = len(self._materials)
        table = [[None] * count for _ in range(count)]
        structs = []
        for a in range(count):
            row = []
            for b in range(count):
                ma, mb = self._materials[a], self._materials[b]
                values = model_law.pair_properties(ma, mb, self.interaction(ma, mb))
                table[a][b] = values
                row.append(pair_properties_of(values))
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
        park_spacing = 4.0 * float(radius.max())
        model = Model(
            device=device,
            contact_model=model_law,
            features=Features(rolling_friction=rolling, planes=len(planes) > 0, meshes=len(self._meshes) > 0,
                              removal=self._domain is not None or len(self._sinks) > 0),
            gravity=tuple(float(g) for g in self.gravity),
            materials=list(self._materials),
            particle_count=n,
            particle_radius=f32(radius),
            particle_mass=f32(mass),
            particle_inv_mass=f32(inv_mass),
            particle_inv_inertia=f32(inv_inertia),
            particle_material=wp.array(material, dtype=wp.int32, device=device),
            particle_active=wp.array((np.arange(n) < placed).astype(np.int32), dtype=wp.int32, device=device),
            pair_properties=pair_properties,
            pair_properties_host=table,
            plane_count=len(planes),
            plane_point=wp.array(plane_point, dtype=wp.vec3, device=device),
            plane_normal=wp.array(plane_normal, dtype=wp.vec3, device=device),
            plane_material=wp.array(plane_material, dtype=wp.int32, device=device),
            host={"radius": radius, "mass": mass, "inertia": inertia, "material": material,
                  "plane_point": plane_point.astype(np.float64), "plane_normal": plane_normal.astype(np.float64),
                  "plane_material": plane_material},
            meshes=MeshWalls.build(self._meshes, device) if self._meshes else None,
            removal=self._build_removal(device, park_spacing),
        )
        identity = np.tile(np.array([0.0, 0.0, 0.0, 1.0], dtype=np.float32), (n, 1))

        def v3(a):
            return wp.array(np.asarray(a, dtype=np.float32), dtype=wp.vec3, device=device)

        slots = np.arange(placed, n)
        parked = PARK_OFFSET + park_spacing * np.stack([slots % 64, (slots // 64) % 64, slots // 4096], axis=1)
        zeros = np.zeros((n - placed, 3))
        state = State(
            positions=v3(np.concatenate(self._centers + [parked])),
            velocities=v3(np.concatenate(self._velocities + [zeros])),
            angular_velocities=v3(np.concatenate(self._angular_velocities + [zeros])),
            orientations=wp.array(identity, dtype=wp.quat, device=device),
            forces=wp.zeros(n, dtype=wp.vec3, device=device),
            torques=wp.zeros(n, dtype=wp.vec3, device=device),
            dissipated=wp.zeros(n, dtype=wp.vec3d, device=device),
            time=wp.zeros(1, dtype=wp.float64, device=device),
            wall_work=wp.zeros(n, dtype=wp.float64, device=device) if self._meshes else None,
        )
        for c in clump_slots:  # reserved clumps wait at their first sphere's parking place
            c["position"] = parked[c["first"] - placed]
        model.bodies, state.bodies = self._finalize_clumps(device, n, clump_records)
        # float32 round-off of the given centres and plane points, so contacts see the exact geometry
        exact_planes = np.array([p for p, _, _ in planes], dtype=np.float64).reshape(-1, 3)
        model.plane_point_residuals = wp.array((exact_planes - exact_planes.astype(np.float32)).astype(np.float32),
                                               dtype=wp.vec3, device=device)
        exact = np.concatenate(self._centers) if self._centers else np.zeros((0, 3))
        residual = np.zeros((model.particle_count, 3))
        residual[:len(exact)] = exact - exact.astype(np.float32).astype(np.float64)
        state.position_residuals = wp.array(residual.astype(np.float32), dtype=wp.vec3, device=device)
        return model, state

    def _build_removal(self, device, park_spacing: float):
        if self._domain is None and not self._sinks:
            return None
        from .factory import Removal

        lo, hi = self._domain if self._domain is not None else (np.full(3, -1.0e30), np.full(3, 1.0e30))
        if self._domain is not None and np.any(hi >= PARK_OFFSET):
            raise ValueError(f"set_domain.upper must stay below {PARK_OFFSET:g} m (where free slots are parked)")
        sinks = self._sinks
        return Removal(
            domain_lower=wp.vec3(*lo.astype(np.float32)), domain_upper=wp.vec3(*hi.astype(np.float32)),
            sink_lower=wp.array(np.array([s.lower for s in sinks], dtype=np.float32).reshape(-1, 3), dtype=wp.vec3,
                                device=device),
            sink_upper=wp.array(np.array([s.upper for s in sinks], dtype=np.float32).reshape(-1, 3), dtype=wp.vec3,
                                device=device),
            names=["domain"] + [s.name for s in sinks],
            removed_count=wp.zeros(len(sinks) + 1, dtype=wp.int32, device=device),
            removed_mass=wp.zeros(len(sinks) + 1, dtype=wp.float64, device=device),
            removed_energy=wp.zeros(len(sinks) + 1, dtype=wp.float64, device=device),
            park_spacing=park_spacing)
