"""Conveyor belts as mesh walls with a surface velocity (the belt moves, the mesh does not).

A conveyor is built in its own frame: ``direction`` d along the belt (heading tilted up by the
incline), ``lateral`` across it and ``up`` normal to the carrying surface. The carrying
surface runs from the tail (``origin``, on the centre line) to the top of the head pulley at
``length`` along d, troughed by three idler rolls (centre roll one third of the width, wings at
``trough_angle``) and flattening over ``transition_length`` before the pulley; it then wraps
``wrap_angle`` around the head pulley. The surface velocity is ``speed * d`` on the run and
omega x r around the pulley (omega = speed / R), so material leaves the pulley as it would a
real belt. Skirt boards (vertical plates along the loading zone) are separate walls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import _validate as check
from .factory import Region
from .geometry import BeltMotion, MeshWallSpec, Surface


@dataclass
class Skirts:
    """Skirt boards along the loading zone: ``length`` [m] from ``start`` [m] (along the belt
    from the tail), ``height`` [m] above the belt, ``spacing`` [m] between the boards (default
    2/3 of the belt width), and a tail plate closing the back end."""

    length: float
    height: float
    spacing: float | None = None
    start: float = 0.0
    tail_plate: bool = True


@dataclass
class Conveyor:
    """What :meth:`warpdem.Scene.add_conveyor` made: named surfaces and the belt's frame."""

    name: str
    belt: Surface
    skirts: list[Surface]
    speed: float
    """Belt speed [m/s]."""
    length: float
    width: float
    origin: np.ndarray
    """Tail end of the carrying surface, on the centre line [m]."""
    direction: np.ndarray
    lateral: np.ndarray
    up: np.ndarray
    head_pulley_center: np.ndarray
    head_pulley_radius: float
    trough_angle: float
    """[deg]."""
    flat_width: float
    """Width of the centre roll (the whole width for a flat belt) [m]."""
    surfaces: dict = field(default_factory=dict)
    """Every surface by name."""

    @property
    def discharge_point(self) -> np.ndarray:
        """Top of the head pulley, where material leaves the belt [m]."""
        return self.origin + self.length * self.direction

    def point(self, along: float, across: float = 0.0, height: float = 0.0) -> np.ndarray:
        """A point [m] ``along`` the belt from the tail, ``across`` from the centre line and
        ``height`` above the centre roll's surface."""
        return self.origin + along * self.direction + across * self.lateral + height * self.up

    def feed_region(self, start: float, length: float, *, width: float | None = None, height: float = 0.05,
                    clearance: float = 0.0) -> Region:
        """A box standing on the belt: from ``start`` [m] along the belt for ``length`` [m],
        ``width`` [m] across (default: the flat centre roll, or 0.6 of a flat belt), ``height`` [m]
        above the belt surface plus ``clearance`` [m]. Factories place particles wholly inside it."""
        start = check.non_negative("feed_region.start", start, "m")
        length = check.positive("feed_region.length", length, "m")
        if start + length > self.length:
            raise ValueError(f"feed_region.start + length must be <= the belt length {self.length:g} m, "
                             f"got {start + length:g} m")
        if width is None:
            width = self.flat_width if self.trough_angle > 0.0 else 0.6 * self.width
        width = check.positive("feed_region.width", width, "m")
        if width > self.width:
            raise ValueError(f"feed_region.width must be <= the belt width {self.width:g} m, got {width:g} m")
        height = check.positive("feed_region.height", height, "m")
        clearance = check.non_negative("feed_region.clearance", clearance, "m")
        center = self.point(start + 0.5 * length, 0.0, clearance + 0.5 * height)
        return Region(center=center, axes=np.array([self.direction, self.lateral, self.up]),
                      half_extents=np.array([0.5 * length, 0.5 * width, 0.5 * height]))


def _grid_triangles(rows: int, cols: int, offset: int = 0) -> np.ndarray:
    """Two triangles per cell of a rows x cols vertex grid (row-major), diagonals alternating."""
    faces = []
    for i in range(rows - 1):
        for j in range(cols - 1):
            a = offset + i * cols + j
            b, c, d = a + 1, a + cols, a + cols + 1
            faces += [(a, c, b), (b, c, d)] if (i + j) % 2 == 0 else [(a, c, d), (a, d, b)]
    return np.array(faces, dtype=np.int32)


def build_conveyor(scene, *, length, width, speed, head_pulley_radius, incline=0.0, trough_angle=0.0,
                   skirts=None, material, origin=(0.0, 0.0, 0.0), heading=(1.0, 0.0, 0.0), name="conveyor",
                   transition_length=None, wrap_angle=180.0, resolution=None) -> Conveyor:
    """See :meth:`warpdem.Scene.add_conveyor`."""
    length = check.positive("add_conveyor.length", length, "m")
    width = check.positive("add_conveyor.width", width, "m")
    speed = check.finite_number("add_conveyor.speed", speed)
    radius = check.positive("add_conveyor.head_pulley_radius", head_pulley_radius, "m")
    incline = check.in_range("add_conveyor.incline", incline, -45.0, 45.0, low_open=False, high_open=False)
    trough = check.in_range("add_conveyor.trough_angle", trough_angle, 0.0, 60.0, low_open=False, high_open=False)
    wrap = check.in_range("add_conveyor.wrap_angle", wrap_angle, 0.0, 180.0, low_open=True, high_open=False)
    origin = check.vector3("add_conveyor.origin", origin)
    heading = check.vector3("add_conveyor.heading", heading)
    up_world = -scene.gravity / np.linalg.norm(scene.gravity) if np.linalg.norm(scene.gravity) > 0 else np.array(
        [0.0, 0.0, 1.0])
    heading = heading - up_world * (heading @ up_world)
    if np.linalg.norm(heading) < 1e-9:
        raise ValueError("add_conveyor.heading must have a horizontal component (it is the belt's direction)")
    heading /= np.linalg.norm(heading)
    inc = math.radians(incline)
    d = math.cos(inc) * heading + math.sin(inc) * up_world
    lateral = np.cross(up_world, heading)
    lateral /= np.linalg.norm(lateral)
    up = np.cross(d, lateral)
    transition = width if transition_length is None else check.positive(
        "add_conveyor.transition_length", transition_length, "m")
    transition = min(transition, length) if trough > 0.0 else 0.0
    step = width / 8.0 if resolution is None else check.positive("add_conveyor.resolution", resolution, "m")

    # carrying surface: profile parameter q across the belt, s along it
    centre = width / 6.0 if trough > 0.0 else width / 2.0
    n_centre = max(2, int(math.ceil(2 * centre / step)))
    q_centre = np.linspace(-centre, centre, n_centre + 1)
    if trough > 0.0:
        n_wing = max(2, int(math.ceil((width / 2 - centre) / step)))
        wing = np.linspace(centre, width / 2, n_wing + 1)[1:]
        q = np.concatenate([-wing[::-1], q_centre, wing])
    else:
        q = q_centre
    n_s = max(2, int(math.ceil(length / step)))
    s = np.linspace(0.0, length, n_s + 1)
    if transition > 0.0:  # refine the transition so the wings flatten smoothly
        s = np.union1d(s, np.linspace(length - transition, length, max(4, int(math.ceil(transition / step))) + 1))

    def profile(s_value, q_values):
        theta = math.radians(trough) * (np.clip((length - s_value) / transition, 0.0, 1.0) if transition > 0 else 0.0)
        t = np.maximum(np.abs(q_values) - centre, 0.0)
        across = np.sign(q_values) * (np.minimum(np.abs(q_values), centre) + t * math.cos(theta))
        return across, t * math.sin(theta)

    vertices = []
    for s_value in s:
        across, height = profile(s_value, q)
        vertices.append(origin + s_value * d + across[:, None] * lateral + height[:, None] * up)
    vertices = np.concatenate(vertices)
    faces = [_grid_triangles(len(s), len(q))]
    pulley_center = origin + length * d - radius * up
    n_wrap = max(6, int(math.ceil(math.radians(wrap) * radius / step)))
    phi = np.linspace(0.0, math.radians(wrap), n_wrap + 1)[1:]
    ring = [pulley_center + radius * (math.cos(p) * up + math.sin(p) * d) + q[:, None] * lateral for p in phi]
    base = len(vertices) - len(q)  # the last row of the run is the first row of the wrap
    vertices = np.concatenate([vertices] + ring)
    faces.append(_grid_triangles(len(phi) + 1, len(q), offset=base))
    belt_motion = BeltMotion(speed=speed, direction=d, pulley_center=pulley_center,
                             pulley_axis=np.cross(up, d), pulley_radius=radius)
    belt = scene._add_mesh_spec(MeshWallSpec(name=f"{name}.belt", vertices=vertices, faces=np.concatenate(faces),
                                             material=scene._material_index(material, "add_conveyor.material"),
                                             belt=belt_motion))
    conveyor = Conveyor(name=name, belt=belt, skirts=[], speed=speed, length=length, width=width, origin=origin,
                        direction=d, lateral=lateral, up=up, head_pulley_center=pulley_center,
                        head_pulley_radius=radius, trough_angle=trough, flat_width=2 * centre)
    conveyor.surfaces[belt.name] = belt

    if skirts is not None:
        if not isinstance(skirts, Skirts):
            raise ValueError(f"add_conveyor.skirts must be a warpdem.Skirts or None, got {type(skirts).__name__}")
        sk_len = check.positive("Skirts.length", skirts.length, "m")
        sk_h = check.positive("Skirts.height", skirts.height, "m")
        sk_start = check.non_negative("Skirts.start", skirts.start, "m")
        if sk_start + sk_len > length:
            raise ValueError(f"Skirts.start + Skirts.length must be <= the belt length {length:g} m")
        spacing = 2.0 * width / 3.0 if skirts.spacing is None else check.positive("Skirts.spacing", skirts.spacing, "m")
        if spacing >= width:
            raise ValueError(f"Skirts.spacing must be < the belt width {width:g} m, got {spacing:g} m")
        s_sk = np.linspace(sk_start, sk_start + sk_len, max(2, int(math.ceil(sk_len / step))) + 1)
        n_up = max(1, int(math.ceil(sk_h / step)))
        for side, label in ((-1.0, "left"), (1.0, "right")):
            rows = []
            for s_value in s_sk:
                across, height = profile(s_value, np.array([side * spacing / 2]))
                bottom = origin + s_value * d + across[0] * lateral + height[0] * up
                rows.append(bottom + np.linspace(0.0, sk_h, n_up + 1)[:, None] * up)
            verts = np.concatenate(rows)
            surf = scene._add_mesh_spec(MeshWallSpec(
                name=f"{name}.skirt_{label}", vertices=verts, faces=_grid_triangles(len(s_sk), n_up + 1),
                material=scene._material_index(material, "add_conveyor.material")))
            conveyor.skirts.append(surf)
            conveyor.surfaces[surf.name] = surf
        if skirts.tail_plate:
            qq = np.linspace(-spacing / 2, spacing / 2, max(2, int(math.ceil(spacing / step))) + 1)
            across, height = profile(sk_start, qq)
            rows = [origin + sk_start * d + across[:, None] * lateral + (height[:, None] + z) * up
                    for z in np.linspace(0.0, sk_h, n_up + 1)]
            surf = scene._add_mesh_spec(MeshWallSpec(
                name=f"{name}.tail_plate", vertices=np.concatenate(rows), faces=_grid_triangles(n_up + 1, len(qq)),
                material=scene._material_index(material, "add_conveyor.material")))
            conveyor.skirts.append(surf)
            conveyor.surfaces[surf.name] = surf
    return conveyor
