"""HDF5 run files: one file per run, frames appended to chunked, extendable datasets.

Layout (documented for users in docs/results.md)::

    /                       attrs: format="warpdem-run", format_version, status, versions, device,
                            dt, rayleigh_percent, grid_cell_rmin, neighbor_skin_rmin, parameters_json, wall_time_s ...
    /frames/time            (F,) float64 [s]       simulated time of each frame
    /frames/step            (F,) int64             step count
    /frames/wall_time       (F,) float64 [s]       wall-clock seconds since the run started
    /frames/particle_offset (F,) int64             first row of the frame in /particles/*
    /frames/particle_count  (F,) int64             rows of the frame (active particles)
    /frames/contact_offset, /frames/contact_count  the same for /contacts/* (when written)
    /particles/<field>      (N_rows, ...)          fields of warpdem.output.fields.PARTICLE_FIELDS
    /contacts/<field>       (M_rows, ...)          fields of CONTACT_FIELDS (optional)
    /energy/<term>          (F,) float64           the energy ledger (warpdem.ledger.LedgerEntry)
    /sensors/<name>/<field> (F, ...)               each sensor's time series
    /scene/...              materials, planes, pair table, mesh walls (static, at t = 0)
    /scene/templates/T<k>   with clumps: offsets (S, 3) [m] in the body frame and radii (S,) [m]
                            of prototype k's spheres (T0 the unit sphere; T(k+1) clump template
                            k); attr bounding_radius [m]. A row of template k > 0 is prototype k
                            scaled by its radius / bounding_radius, turned by its orientation.

Particle rows of all frames are concatenated (the particle count may change between frames as
factories insert and sinks remove particles); frame k is rows offset[k] : offset[k] + count[k].

Crash safety: the file is written in HDF5's single-writer/multiple-reader (SWMR) mode. Particle
and contact rows are appended as each frame comes; the small per-frame rows (energy, sensors and
the frame index) are held on the host and appended, the index last, at the first frame that comes
``flush_interval`` seconds of wall time after the last flush (1 s by default; 0: every frame), and
then the file is flushed. A reader therefore sees only whole frames, at most about a second behind
the run, also of a run killed with SIGKILL (which loses the frames of that last second). A run in
progress (or killed) is named ``<name>.partial.h5`` with ``status = "running"``; a finished run is
renamed to ``<name>.h5`` with ``status = "complete"``; a run that raised keeps the partial name
with ``status = "failed: ..."``.
"""

from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import dataclass, field

import h5py
import numpy as np

from .fields import CONTACT_FIELDS, PARTICLE_FIELDS

FORMAT = "warpdem-run"
FORMAT_VERSION = 1
PARTIAL_SUFFIX = ".partial.h5"


@dataclass
class Frame:
    """What one output frame holds (built by :class:`warpdem.output.Recorder`)."""

    time: float
    step: int
    wall_time: float
    particles: dict
    contacts: dict | None = None
    energy: object | None = None
    """A :class:`warpdem.ledger.LedgerEntry`, or None."""
    sensors: dict = field(default_factory=dict)
    """sensor name -> {field: array}."""


def partial_path(path: str) -> str:
    """Where a run that will be named ``path`` is written while it runs."""
    base = path[:-3] if path.endswith(".h5") else path
    return base + PARTIAL_SUFFIX


def run_metadata(sim, *, parameters: dict | None = None, scene_file: str | None = None) -> dict:
    """Attributes describing a run: versions, device, time step, grid, scene parameters."""
    import warp as wp

    import warpdem

    m = sim.model
    return {
        "warpdem_version": warpdem.__version__,
        "warp_version": wp.config.version,
        "h5py_version": h5py.version.version,
        "hdf5_version": h5py.version.hdf5_version,
        "python_version": platform.python_version(),
        "host": platform.node(),
        "device": str(m.device.alias),
        "device_name": str(getattr(m.device, "name", m.device.alias)),
        "contact_model": m.contact_model.name,
        "dt": float(sim.dt),
        "rayleigh_time": float(sim.rayleigh_time),
        "rayleigh_percent": float(sim.rayleigh_percent),
        "grid_cell_rmin": float(sim.grid_cell),
        "neighbor_skin_rmin": float(sim.solver.search.skin / m.min_radius),
        "gravity": np.asarray(m.gravity, dtype=np.float64),
        "particle_capacity": int(m.particle_count),
        "plane_count": int(m.plane_count),
        "contact_capacity": int(sim.contacts_history.capacity),
        "scene_file": "" if scene_file is None else os.path.abspath(scene_file),
        "parameters_json": json.dumps(parameters or {}, sort_keys=True, default=str),
    }


def _material_table(model) -> str:
    rows = []
    for k, mat in enumerate(model.materials):
        rows.append({"index": k, "name": mat.name, "density": mat.density, "youngs_modulus": mat.youngs_modulus,
                     "shear_modulus": mat.shear_modulus, "poisson_ratio": mat.poisson_ratio,
                     "restitution": mat.restitution, "static_friction": mat.static_friction,
                     "rolling_friction": mat.rolling_friction})
    return json.dumps(rows)


class HDF5Writer:
    """Writes frames of one run to ``path`` (see the module docstring for the layout).

    Args:
        path: the finished file's name (``.h5``); while running it is ``<name>.partial.h5``.
        sim: the :class:`warpdem.Simulation`.
        sensors: sensors whose time series to store (each has ``name`` and ``fields()``).
        ledger: store the energy ledger (frames must then carry ``energy``).
        contacts: store every contact of every frame.
        metadata: attributes of the run (see :func:`run_metadata`); extra keys are kept.
        compression: ``"gzip"``, ``"lzf"`` or None for the particle and contact datasets.
        xdmf: write ``<name>.xdmf`` beside the finished file for ParaView.
        flush_interval: wall-clock seconds [s] between flushes of the file (>= 0; 0: after every
            frame). Each flush appended about 50 small rows and flushed the file: 9 ms a frame of
            README's main job on a laptop-class CPU.
    """

    def __init__(self, path, sim, *, sensors=(), ledger: bool = True, contacts: bool = False,
                 metadata: dict | None = None, compression: str | None = "gzip", xdmf: bool = True,
                 flush_interval: float = 1.0):
        from .. import _validate as check

        path = os.fspath(path)
        if not path.endswith(".h5"):
            raise ValueError(f"HDF5Writer.path must end in .h5, got {path!r}")
        if compression not in (None, "gzip", "lzf"):
            raise ValueError(f"HDF5Writer.compression must be 'gzip', 'lzf' or None, got {compression!r}")
        self.path = path
        self.partial = partial_path(path)
        self.sim = sim
        self.sensors = list(sensors)
        self.ledger = bool(ledger)
        self.contacts = bool(contacts)
        self.metadata = dict(metadata) if metadata is not None else run_metadata(sim)
        self.compression = compression
        self.xdmf = xdmf
        self.flush_interval = check.non_negative("HDF5Writer.flush_interval", flush_interval, "s")
        self.file: h5py.File | None = None
        self.frame_count = 0
        self._started = time.time()
        self._pending: dict[int, tuple] = {}  # id of a dataset -> (dataset, rows held since the last flush)
        self._last_flush = self._started

    # -- setup -------------------------------------------------------------------------------
    def open(self):
        """Create ``<name>.partial.h5`` with every dataset, and switch to SWMR mode."""
        folder = os.path.dirname(os.path.abspath(self.path))
        if not os.path.isdir(folder):
            raise ValueError(f"output folder {folder} does not exist")
        f = h5py.File(self.partial, "w", libver="latest")
        self.file = f
        f.attrs["format"] = FORMAT
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["status"] = "running"
        f.attrs["started_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self._started))
        for key, value in self.metadata.items():
            f.attrs[key] = value
        # finished-run attributes exist from the start (SWMR cannot add attributes later)
        for key in ("wall_time_s", "simulated_time_s"):
            f.attrs[key] = np.nan
        self._write_scene(f.create_group("scene"))
        n = max(1, self.sim.model.particle_count)
        chunk_rows = int(min(65536, n))
        frames = f.create_group("frames")
        for name, dtype in (("time", np.float64), ("step", np.int64), ("wall_time", np.float64),
                            ("particle_offset", np.int64), ("particle_count", np.int64)):
            self._extendable(frames, name, dtype, (), 256, compress=False)
        frames["time"].attrs["unit"] = "s"
        frames["wall_time"].attrs["unit"] = "s"
        particles = f.create_group("particles")
        for name, (dtype, components, unit, doc) in PARTICLE_FIELDS.items():
            ds = self._extendable(particles, name, dtype, (components,) if components > 1 else (), chunk_rows)
            ds.attrs["unit"] = unit
            ds.attrs["description"] = doc
        if self.contacts:
            self._extendable(frames, "contact_offset", np.int64, (), 256, compress=False)
            self._extendable(frames, "contact_count", np.int64, (), 256, compress=False)
            group = f.create_group("contacts")
            for name, (dtype, components, unit, doc) in CONTACT_FIELDS.items():
                ds = self._extendable(group, name, dtype, (components,) if components > 1 else (), 4 * chunk_rows)
                ds.attrs["unit"] = unit
                ds.attrs["description"] = doc
        if self.ledger:
            from ..ledger import LEDGER_FIELDS, LEDGER_UNITS

            energy = f.create_group("energy")
            for name in LEDGER_FIELDS:
                self._extendable(energy, name, np.float64, (), 256, compress=False).attrs["unit"] = LEDGER_UNITS[name]
        sensors = f.create_group("sensors")
        names = [s.name for s in self.sensors]
        if len(set(names)) != len(names):
            raise ValueError(f"sensor names must be unique, got {names}")
        for sensor in self.sensors:
            group = sensors.create_group(sensor.name)
            group.attrs["type"] = type(sensor).__name__
            for key, value in sensor.describe().items():
                group.attrs[key] = value
            for name, (shape, unit) in sensor.fields().items():
                ds = self._extendable(group, name, np.float64, tuple(shape), 64, compress=False)
                ds.attrs["unit"] = unit
        f.flush()
        f.swmr_mode = True
        # the datasets each frame appends to, looked up once (a group lookup per dataset and frame
        # was a fifth of the writer's time)
        self._particle_ds = [(name, particles[name]) for name in PARTICLE_FIELDS]
        self._contact_ds = [(name, f["contacts"][name]) for name in CONTACT_FIELDS] if self.contacts else []
        self._energy_ds = list(f["energy"].items()) if self.ledger else []
        self._sensor_ds = {s.name: list(f["sensors"][s.name].items()) for s in self.sensors}
        self._frame_ds = dict(frames.items())
        return self

    def _extendable(self, group, name, dtype, shape, chunk_rows, *, compress=True):
        kwargs = {}
        if compress and self.compression:
            kwargs["compression"] = self.compression
            kwargs["shuffle"] = True
            if self.compression == "gzip":
                kwargs["compression_opts"] = 1
        return group.create_dataset(name, shape=(0, *shape), maxshape=(None, *shape), dtype=dtype,
                                    chunks=(int(chunk_rows), *shape), **kwargs)

    def _write_scene(self, scene):
        m = self.sim.model
        scene.attrs["materials_json"] = _material_table(m)
        scene.attrs["pair_properties_json"] = json.dumps(m.pair_properties_host, default=float)
        planes = scene.create_group("planes")
        planes["point"] = np.asarray(m.host["plane_point"], dtype=np.float64).reshape(-1, 3)
        planes["normal"] = np.asarray(m.host["plane_normal"], dtype=np.float64).reshape(-1, 3)
        planes["material"] = np.asarray(m.host["plane_material"], dtype=np.int32).reshape(-1)
        if getattr(m, "bodies", None) is not None:  # clump shapes, so a reader can draw rocks
            from .usd import _templates

            group = scene.create_group("templates")
            for k, spheres in enumerate(_templates(m)):
                g = group.create_group(f"T{k}")
                g["offsets"] = np.array([o for o, _ in spheres], dtype=np.float64).reshape(-1, 3)
                g["radii"] = np.array([r for _, r in spheres], dtype=np.float64)
                g.attrs["bounding_radius"] = float(max(np.linalg.norm(o) + r for o, r in spheres))
        geometry = mesh_geometry(m)
        if geometry:
            group = scene.create_group("meshes")
            motion = mesh_motion(m)
            for name, (vertices, faces) in geometry.items():
                g = group.create_group(name)
                g["vertices"] = vertices
                g["faces"] = faces
                origin, velocity, spin = motion[name]
                g.attrs["origin"] = origin
                g.attrs["linear_velocity"] = velocity
                g.attrs["angular_velocity"] = spin

    # -- frames ------------------------------------------------------------------------------
    @staticmethod
    def _append(ds, values):
        """Append the rows ``values`` to the extendable dataset ``ds``; returns the first new row.
        Through h5py's low-level calls: its slicing machinery cost more than the write itself
        for the small appends every frame makes."""
        values = np.ascontiguousarray(np.atleast_1d(values))
        space = ds.id.get_space()
        shape = space.shape
        start = shape[0]
        rows = values.shape[0]
        if rows == 0:  # e.g. no contact this frame (an empty list has no row shape to check)
            return start
        if values.shape[1:] != shape[1:]:
            raise ValueError(f"dataset {ds.name} takes rows of shape {shape[1:]}, got {values.shape[1:]}")
        ds.id.set_extent((start + rows, *shape[1:]))
        space = ds.id.get_space()
        space.select_hyperslab((start, *(0 for _ in shape[1:])), (rows, *shape[1:]))
        ds.id.write(h5py.h5s.create_simple(values.shape), space, values)
        return start

    def write_frame(self, frame: Frame):
        f = self.file
        if f is None:
            raise RuntimeError("HDF5Writer.open() was not called")
        if self.contacts and frame.contacts is None:
            raise ValueError("this writer stores contacts: Frame.contacts must be given")
        if self.ledger and frame.energy is None:
            raise ValueError("this writer stores the energy ledger: Frame.energy must be given")
        for sensor in self.sensors:
            for name, ds in self._sensor_ds[sensor.name]:
                shape = np.shape(frame.sensors[sensor.name][name])
                if shape != ds.shape[1:]:
                    raise ValueError(f"sensor {sensor.name!r} field {name!r} has shape {shape}, "
                                     f"declared {ds.shape[1:]}")
        count = len(frame.particles["position"])
        offset = self._particle_ds[0][1].shape[0]
        for name, ds in self._particle_ds:
            self._append(ds, frame.particles[name])
        if self.contacts:
            contact_offset = self._contact_ds[0][1].shape[0]
            for name, ds in self._contact_ds:
                self._append(ds, frame.contacts[name])
            contact_count = len(frame.contacts["kind"])
        if self.ledger:
            values = frame.energy.as_dict()
            for name, ds in self._energy_ds:
                self._hold(ds, np.array([values[name]], dtype=np.float64))
        for sensor in self.sensors:
            values = frame.sensors[sensor.name]
            for name, ds in self._sensor_ds[sensor.name]:
                self._hold(ds, np.asarray(values[name], dtype=np.float64)[None])
        # the index last: a reader sees a frame only once all its data is in
        fr = self._frame_ds
        if self.contacts:
            self._hold(fr["contact_offset"], np.array([contact_offset], dtype=np.int64))
            self._hold(fr["contact_count"], np.array([contact_count], dtype=np.int64))
        self._hold(fr["particle_offset"], np.array([offset], dtype=np.int64))
        self._hold(fr["particle_count"], np.array([count], dtype=np.int64))
        self._hold(fr["step"], np.array([frame.step], dtype=np.int64))
        self._hold(fr["wall_time"], np.array([frame.wall_time], dtype=np.float64))
        self._hold(fr["time"], np.array([frame.time], dtype=np.float64))
        self.frame_count += 1
        if time.time() - self._last_flush >= self.flush_interval:
            self.flush()

    def _hold(self, ds, row):
        """Keep one frame's row of a small dataset until the next :meth:`flush` (the datasets
        keep the order of the first frame's calls: the index last)."""
        entry = self._pending.get(id(ds))  # the datasets are the ones looked up at open()
        if entry is None:
            self._pending[id(ds)] = (ds, [row])
        else:
            entry[1].append(row)

    def flush(self):
        """Append the rows held since the last flush (the frame index last) and flush the file:
        a reader then sees every frame written so far."""
        if self.file is None:
            return
        for ds, rows in self._pending.values():
            self._append(ds, np.concatenate(rows))
        self._pending.clear()
        self.file.flush()
        self._last_flush = time.time()

    # -- finish ------------------------------------------------------------------------------
    def close(self, status: str = "complete"):
        """Close the file. ``status="complete"`` renames it to its final name and writes the XDMF."""
        if self.file is None:
            return
        self.flush()
        self.file.close()
        self.file = None
        with h5py.File(self.partial, "r+", libver="latest") as f:
            f.attrs["status"] = status
            f.attrs["wall_time_s"] = time.time() - self._started
            f.attrs["simulated_time_s"] = float(self.sim.time)
            f.attrs["finished_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        if status == "complete":
            os.replace(self.partial, self.path)
            if self.xdmf:
                from .xdmf import write_xdmf

                write_xdmf(self.path)


def mesh_geometry(model) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Triangle meshes of the model's walls at t = 0 as {name: (vertices (V, 3) [m], faces (T, 3))}.

    Reads ``model.meshes`` (:class:`warpdem.geometry.MeshWalls`: one ``wp.Mesh`` per wall, vertices
    in the wall's own frame, world = frame + its exact origin ``host['origin']`` at t = 0); {} without mesh walls.
    """
    walls = getattr(model, "meshes", None)
    if walls is None or not getattr(walls, "meshes", None):
        return {}
    origins = walls.host["origin"]
    out = {}
    for k, mesh in enumerate(walls.meshes):
        name = str(walls.names[k]) if k < len(walls.names) else f"mesh{k}"
        vertices = mesh.points.numpy().astype(np.float64).reshape(-1, 3) + origins[k]
        out[name] = (vertices, mesh.indices.numpy().astype(np.int64).reshape(-1, 3))
    return out


def mesh_motion(model) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """{name: (origin [m], linear velocity [m/s], angular velocity [rad/s])} of every mesh wall:
    at time t its vertices are origin + v t + R(omega t) (vertex - origin)."""
    walls = getattr(model, "meshes", None)
    if walls is None or not getattr(walls, "meshes", None):
        return {}
    o = walls.host["origin"]
    v = walls.linear_velocity.numpy().astype(np.float64).reshape(-1, 3)
    w = walls.angular_velocity.numpy().astype(np.float64).reshape(-1, 3)
    return {str(walls.names[k]): (o[k], v[k], w[k]) for k in range(len(walls.meshes))}


# -- reading -----------------------------------------------------------------------------------
class RunFile:
    """Read a run file, finished or not (opened in SWMR read mode, so a killed run opens too).

    ``frame_count`` counts whole frames; :meth:`frame` returns one frame's particle fields.
    """

    def __init__(self, path):
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise ValueError(f"run file {path} does not exist")
        try:
            self.file = h5py.File(path, "r", libver="latest", swmr=True)
        except OSError as error:
            raise ValueError(f"{path} is not a readable HDF5 file ({error})") from None
        if self.file.attrs.get("format") != FORMAT:
            self.file.close()
            raise ValueError(f"{path} is not a warpdem run file (format attribute missing)")
        self.path = path

    def close(self):
        self.file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @property
    def attrs(self) -> dict:
        return dict(self.file.attrs)

    @property
    def status(self) -> str:
        return str(self.file.attrs["status"])

    @property
    def parameters(self) -> dict:
        return json.loads(self.file.attrs.get("parameters_json", "{}"))

    @property
    def frame_count(self) -> int:
        fr = self.file["frames"]
        k = min(fr["time"].shape[0], fr["particle_offset"].shape[0], fr["particle_count"].shape[0])
        rows = self.file["particles"]["position"].shape[0]
        while k > 0 and fr["particle_offset"][k - 1] + fr["particle_count"][k - 1] > rows:
            k -= 1
        return int(k)

    @property
    def times(self) -> np.ndarray:
        return self.file["frames"]["time"][: self.frame_count]

    def frame(self, k: int) -> dict[str, np.ndarray]:
        if not 0 <= k < self.frame_count:
            raise ValueError(f"frame index must be in [0, {self.frame_count}), got {k}")
        fr = self.file["frames"]
        start = int(fr["particle_offset"][k])
        stop = start + int(fr["particle_count"][k])
        return {name: ds[start:stop] for name, ds in self.file["particles"].items()}

    def contacts(self, k: int) -> dict[str, np.ndarray]:
        if "contacts" not in self.file:
            raise ValueError(f"{self.path} holds no contacts (run with contacts=True)")
        if not 0 <= k < self.frame_count:
            raise ValueError(f"frame index must be in [0, {self.frame_count}), got {k}")
        fr = self.file["frames"]
        start = int(fr["contact_offset"][k])
        stop = start + int(fr["contact_count"][k])
        return {name: ds[start:stop] for name, ds in self.file["contacts"].items()}

    def energy(self) -> dict[str, np.ndarray]:
        if "energy" not in self.file:
            return {}
        k = self.frame_count
        return {name: ds[:k] for name, ds in self.file["energy"].items()}

    def sensors(self) -> dict[str, dict[str, np.ndarray]]:
        k = self.frame_count
        return {name: {field: ds[:k] for field, ds in group.items()}
                for name, group in self.file.get("sensors", {}).items()}
