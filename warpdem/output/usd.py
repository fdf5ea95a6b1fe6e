"""USD frames (usd-core, imported lazily): particles as a PointInstancer with time samples.

Stage: metres (``metersPerUnit = 1``), up axis Z, ``timeCodesPerSecond = framesPerSecond = fps``;
time code of a frame = simulated time * fps. Prims:

``/World/Particles``                  UsdGeom.PointInstancer: positions, orientations (quaternions
                                      from the State, so clumps show their attitude), scales (the
                                      radius), protoIndices (template ids), ids — one time sample
                                      per frame.
``/World/Particles/Prototypes/T<k>``  T0 a unit sphere (scaled by each sphere's radius); T(k+1) the
                                      spheres of clump template k in its body frame [m] (scale 1, or
                                      s for a clump a factory scaled by s).
``/World/Planes/Plane_<k>``           each plane as a square quad of ``plane_size`` [m].
``/World/Meshes/<name>``              mesh walls; a moving wall has time-sampled translate and
                                      orient ops (origin + v t, rotation omega t about origin); a
                                      belt carries ``warpdem:beltSpeed`` [m/s] and
                                      ``warpdem:beltDirection`` (its surface moves, the mesh does not).

Or, with ``instancer=False``, ``/World/Particles`` is a UsdGeom.Points prim (points and widths),
which every viewer draws fast but without orientations. The layer is saved at :meth:`close`
(and every ``save_every`` frames if set).
"""

from __future__ import annotations

import os

import numpy as np

from .hdf5 import mesh_geometry, mesh_motion


def _pxr():
    try:
        from pxr import Gf, Sdf, Usd, UsdGeom, Vt
    except ImportError:  # pragma: no cover - depends on the machine
        raise ImportError("USD output needs usd-core: pip install usd-core") from None
    return Gf, Sdf, Usd, UsdGeom, Vt


class USDWriter:
    """Write frames to a USD file (``.usd``, ``.usda`` or ``.usdc``).

    Args:
        path: output file.
        sim: the :class:`warpdem.Simulation`.
        fps: frames per second of the stage's time codes (> 0).
        instancer: PointInstancer (True, default) or Points (False).
        plane_size: edge length of the quads that show planes [m]; default 4x the extent of the
            initial particle cloud (at least 1 m).
        save_every: also save the layer every this many frames (0: only at close).
    """

    def __init__(self, path, sim, *, fps: float = 30.0, instancer: bool = True, plane_size: float | None = None,
                 save_every: int = 0):
        from .. import _validate as check

        path = os.fspath(path)
        if os.path.splitext(path)[1] not in (".usd", ".usda", ".usdc"):
            raise ValueError(f"USDWriter.path must end in .usd, .usda or .usdc, got {path!r}")
        self.path = path
        self.sim = sim
        self.fps = check.positive("USDWriter.fps", fps, "1/s")
        self.instancer = bool(instancer)
        self.plane_size = None if plane_size is None else check.positive("USDWriter.plane_size", plane_size, "m")
        if isinstance(save_every, bool) or not isinstance(save_every, int) or save_every < 0:
            raise ValueError(f"USDWriter.save_every must be an integer >= 0, got {save_every!r}")
        self.save_every = save_every
        self.stage = None
        self.frame_count = 0
        self._moving = []

    def open(self):
        Gf, Sdf, Usd, UsdGeom, Vt = _pxr()
        folder = os.path.dirname(os.path.abspath(self.path))
        if not os.path.isdir(folder):
            raise ValueError(f"output folder {folder} does not exist")
        stage = Usd.Stage.CreateNew(self.path)
        if stage is None:
            raise ValueError(f"cannot create USD stage {self.path}")
        self.stage = stage
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
        stage.SetTimeCodesPerSecond(self.fps)
        stage.SetFramesPerSecond(self.fps)
        world = UsdGeom.Xform.Define(stage, "/World")
        stage.SetDefaultPrim(world.GetPrim())
        stage.GetRootLayer().customLayerData = {"warpdem:dt": float(self.sim.dt)}
        if self.instancer:
            inst = UsdGeom.PointInstancer.Define(stage, "/World/Particles")
            UsdGeom.Scope.Define(stage, "/World/Particles/Prototypes")
            targets = []
            prototypes = _templates(self.sim.model)
            # a row's scale is its (bounding) radius over its prototype's: the radius for spheres
            # (T0 has radius 1), 1 for clumps at the prototype's size, s for clumps a factory scaled by s
            self._prototype_radius = np.array([max(max(float(np.linalg.norm(o)) + r for o, r in spheres), 1e-30)
                                               for spheres in prototypes])
            for k, spheres in enumerate(prototypes):
                proto = UsdGeom.Xform.Define(stage, f"/World/Particles/Prototypes/T{k}")
                for j, (offset, radius) in enumerate(spheres):
                    sphere = UsdGeom.Sphere.Define(stage, f"/World/Particles/Prototypes/T{k}/S{j}")
                    sphere.CreateRadiusAttr(float(radius))
                    if np.any(offset):
                        sphere.AddTranslateOp().Set(Gf.Vec3d(*map(float, offset)))
                targets.append(proto.GetPath())
            inst.CreatePrototypesRel().SetTargets(targets)
            self.prim = inst
        else:
            self.prim = UsdGeom.Points.Define(stage, "/World/Particles")
        self._write_planes(stage)
        self._write_meshes(stage)
        return self

    def _write_planes(self, stage):
        Gf, Sdf, Usd, UsdGeom, Vt = _pxr()
        m = self.sim.model
        if m.plane_count == 0:
            return
        x = self.sim.positions()
        centre = x.mean(axis=0)
        size = self.plane_size or max(1.0, 4.0 * float(np.ptp(x, axis=0).max()))
        UsdGeom.Scope.Define(stage, "/World/Planes")
        for k in range(m.plane_count):
            p = m.host["plane_point"][k]
            n = m.host["plane_normal"][k]
            c = centre - np.dot(centre - p, n) * n
            a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
            a /= np.linalg.norm(a)
            b = np.cross(n, a)
            h = 0.5 * size
            corners = [c - h * a - h * b, c + h * a - h * b, c + h * a + h * b, c - h * a + h * b]
            mesh = UsdGeom.Mesh.Define(stage, f"/World/Planes/Plane_{k}")
            mesh.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, q)) for q in corners]))
            mesh.CreateFaceVertexCountsAttr(Vt.IntArray([4]))
            mesh.CreateFaceVertexIndicesAttr(Vt.IntArray([0, 1, 2, 3]))
            mesh.CreateDoubleSidedAttr(True)

    def _write_meshes(self, stage):
        Gf, Sdf, Usd, UsdGeom, Vt = _pxr()
        geometry = mesh_geometry(self.sim.model)
        if not geometry:
            return
        UsdGeom.Scope.Define(stage, "/World/Meshes")
        motion = mesh_motion(self.sim.model)
        walls = self.sim.model.meshes
        speeds = walls.belt_speed.numpy() if hasattr(walls, "belt_speed") else np.zeros(len(geometry))
        directions = walls.belt_direction.numpy() if hasattr(walls, "belt_direction") else np.zeros((len(geometry), 3))
        belts = {walls.names[k]: (speeds[k], directions[k]) for k in range(len(walls.names)) if speeds[k] != 0.0}
        self._moving = []
        for name, (vertices, faces) in geometry.items():
            safe = "".join(ch if ch.isalnum() or ch == "_" else "_" for ch in name) or "mesh"
            if safe[0].isdigit():
                safe = "M" + safe
            origin, velocity, spin = motion[name]
            mesh = UsdGeom.Mesh.Define(stage, f"/World/Meshes/{safe}")
            if np.any(velocity != 0.0) or np.any(spin != 0.0):
                # vertices in the wall's frame; a time-sampled translate and orient move it
                vertices = np.asarray(vertices) - origin
                xform = UsdGeom.Xformable(mesh)
                self._moving.append((xform.AddTranslateOp(), xform.AddOrientOp(), origin, velocity, spin))
            mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(vertices, dtype=np.float32)))
            if name in belts:  # a belt's surface moves, its mesh does not: say so on the prim
                speed, direction = belts[name]
                prim = mesh.GetPrim()
                prim.CreateAttribute("warpdem:beltSpeed", Sdf.ValueTypeNames.Float).Set(float(speed))
                prim.CreateAttribute("warpdem:beltDirection", Sdf.ValueTypeNames.Float3).Set(
                    Gf.Vec3f(*map(float, direction)))
            mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, dtype=np.int32)))
            mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(faces, dtype=np.int32).reshape(-1)))
            mesh.CreateDoubleSidedAttr(True)

    def time_code(self, time: float) -> float:
        return float(time) * self.fps

    def write_frame(self, frame):
        Gf, Sdf, Usd, UsdGeom, Vt = _pxr()
        if self.stage is None:
            raise RuntimeError("USDWriter.open() was not called")
        code = self.time_code(frame.time)
        p = frame.particles
        positions = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(p["position"], dtype=np.float32))
        if self.instancer:
            inst = self.prim
            inst.GetPositionsAttr().Set(positions, code)
            # (x, y, z, w), as GfQuath holds its parts (imaginary, then real), in half precision
            q = np.ascontiguousarray(p["orientation"], dtype=np.float32).astype(np.float16)
            inst.GetOrientationsAttr().Set(Vt.QuathArray.FromNumpy(q.reshape(-1, 4)), code)
            # spheres (template 0) scale the unit sphere by their radius; clump prototypes are in metres,
            # scaled by the clump's bounding radius over the prototype's (1 unless a factory scaled it)
            template = np.asarray(p["template"], dtype=np.int64)
            r = np.asarray(p["radius"], dtype=np.float64) / self._prototype_radius[template]
            r = np.where(template == 0, np.asarray(p["radius"], dtype=np.float32), r.astype(np.float32))
            inst.GetScalesAttr().Set(Vt.Vec3fArray.FromNumpy(np.repeat(r[:, None], 3, axis=1).astype(np.float32)),
                                     code)
            inst.GetProtoIndicesAttr().Set(Vt.IntArray.FromNumpy(np.asarray(p["template"], dtype=np.int32)), code)
            inst.GetIdsAttr().Set(Vt.Int64Array.FromNumpy(np.asarray(p["id"], dtype=np.int64)), code)
            inst.GetVelocitiesAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(p["velocity"], np.float32)), code)
        else:
            pts = self.prim
            pts.GetPointsAttr().Set(positions, code)
            pts.GetWidthsAttr().Set(Vt.FloatArray.FromNumpy(2.0 * np.asarray(p["radius"], dtype=np.float32)), code)
            pts.GetIdsAttr().Set(Vt.Int64Array.FromNumpy(np.asarray(p["id"], dtype=np.int64)), code)
            pts.GetVelocitiesAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(p["velocity"], np.float32)), code)
        for translate, orient, origin, velocity, spin in self._moving:
            t = float(frame.time)
            translate.Set(Gf.Vec3d(*map(float, origin + velocity * t)), code)
            angle = float(np.linalg.norm(spin)) * t
            axis = spin / np.linalg.norm(spin) if np.any(spin != 0.0) else np.array([0.0, 0.0, 1.0])
            orient.Set(Gf.Quatf(float(np.cos(0.5 * angle)), *map(float, np.sin(0.5 * angle) * axis)), code)
        if self.frame_count == 0:
            self.stage.SetStartTimeCode(code)
        self.stage.SetEndTimeCode(code)
        self.frame_count += 1
        if self.save_every and self.frame_count % self.save_every == 0:
            self.stage.GetRootLayer().Save()

    def close(self, status: str = "complete"):
        if self.stage is None:
            return
        layer = self.stage.GetRootLayer()
        data = dict(layer.customLayerData)
        data["warpdem:status"] = status
        layer.customLayerData = data
        layer.Save()
        self.stage = None


def _templates(model) -> list:
    """Sphere lists [(offset (3,), radius)] per prototype: T0 is the unit sphere (scaled by each
    particle's radius); T(k + 1) holds clump template k's spheres in its body frame [m], taken
    from the first clump of that template (``model.bodies``)."""
    out = [[(np.zeros(3), 1.0)]]
    bodies = getattr(model, "bodies", None)
    if bodies is None:
        return out
    from .fields import body_spheres

    templates = np.asarray(bodies.template)
    for k in range(len(bodies.templates)):
        owners = np.flatnonzero(templates == k)
        if len(owners) == 0:
            out.append([(np.zeros(3), 0.0)])
            continue
        offsets, radii = body_spheres(model, int(owners[0]))
        out.append(list(zip(offsets, radii)))
    return out
