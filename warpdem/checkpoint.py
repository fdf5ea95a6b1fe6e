"""Checkpoints: every array of the State, the contact history and the mutable per-particle Model
arrays, the simulation clock, and the state of registered components, in one HDF5 file.

    warpdem.checkpoint.save_checkpoint(sim, "run.ckpt.h5", extra={"ledger": ledger})
    sim2 = build_the_same_scene()
    warpdem.checkpoint.load_checkpoint(sim2, "run.ckpt.h5", extra={"ledger": ledger2})

A restarted run continues as the uninterrupted run would: bit-identical on the CPU (the tests
check positions and contact history), within rounding on CUDA (atomics order differently).

What is saved, found by walking the dataclasses (so fields added later are saved too):

* every ``wp.array`` field of :class:`warpdem.model.State`;
* every ``wp.array`` field of :class:`warpdem.model.ContactHistory` (the contact rows);
* the ``wp.array`` fields of :class:`warpdem.model.Model` named ``particle_*`` whose first
  dimension is the particle count (radius, mass, material, active, ...: factories change them),
  every array of the Model's dataclass parts (clump bodies, removal counters, mesh walls), and the
  per-particle numpy arrays in ``Model.host``; nested dataclasses of State (clump state) too;
* ``Simulation.time`` and ``step_count``;
* the columns of the contact rows (attribute ``contact_capacity``): a simulation whose rows are
  narrower widens them to the file's where ``max_contacts_per_particle`` was left unset (a run
  whose rows grew restarts from simulations built with the defaults), else refuses the file
  (ValueError naming the setting); wider rows take the file's entries in their first columns;
* the layout of the particle contact rows (attribute ``contact_rows``): "full" where each pair is
  held in the rows of both its particles (CUDA), "half" where only in its lower index's row (the
  CPU: see :mod:`warpdem.kernels.contacts`); a restart converts a checkpoint of the other layout
  (files without the attribute are "full"), so either device restarts the other's. Half rows
  that do not fit the full layout's columns are refused (ValueError naming the columns needed);
* components: ``Simulation.factories`` (when it implements the protocol), the release of
  particles created overlapping (``Simulation.relaxation``: which are still held, at what cap),
  ``Simulation.components`` plus ``extra`` — anything with
  ``checkpoint_state() -> dict`` and ``restore_state(dict)`` (the :class:`Checkpointable`
  protocol). Values may be numpy arrays (stored as datasets) or JSON-serialisable values
  (numbers, strings, None, lists, dicts; Python ints of any size, e.g. a numpy random
  generator's ``bit_generator.state``).

The file is written to a temporary name and renamed, so a crash never leaves a half checkpoint
under the real name.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Protocol, runtime_checkable

import h5py
import numpy as np
import warp as wp

FORMAT = "warpdem-checkpoint"
FORMAT_VERSION = 3
"""2: the contact rows are held once (other, spring, ..., mesh_wall, ...), no "current";
3: plane contacts live in the particle contact rows (no plane_other, plane_spring, plane_count)."""


@runtime_checkable
class Checkpointable(Protocol):
    """A component whose state a checkpoint saves and a restart restores."""

    def checkpoint_state(self) -> dict: ...

    def restore_state(self, data: dict) -> None: ...


def _arrays_of(obj, prefix=""):
    """(name, wp.array) of a dataclass's array fields; list fields give name_0, name_1, ...;
    nested dataclasses (e.g. ``State.bodies`` of clumps) give parent.name."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        name = prefix + f.name
        if isinstance(value, wp.array):
            yield name, value
        elif isinstance(value, (list, tuple)) and value and all(isinstance(v, wp.array) for v in value):
            for k, v in enumerate(value):
                yield f"{name}_{k}", v
        elif dataclasses.is_dataclass(value) and not isinstance(value, type):
            yield from _arrays_of(value, name + ".")


def _model_arrays(model):
    """Per-particle ``particle_*`` arrays, and every array of the Model's parts (clump bodies,
    removal counters, mesh walls): factories, sinks and moving parts change some of them."""
    n = model.particle_count
    for f in dataclasses.fields(model):
        value = getattr(model, f.name)
        if isinstance(value, wp.array) and value.ndim >= 1 and value.shape[0] == n and f.name.startswith("particle_"):
            yield f.name, value
        elif dataclasses.is_dataclass(value) and not isinstance(value, type):
            # uint64 arrays hold handles of this process's objects (wp.Mesh ids): never restored
            yield from ((k, a) for k, a in _arrays_of(value, f.name + ".") if a.dtype != wp.uint64)


def _current_mesh_arrays(stored: dict) -> dict:
    """A model group's arrays by name, with the mesh triangles of checkpoints written before
    ``MeshWalls.corners`` (vertices ``meshes.points`` and vertex numbers ``meshes.indices``)
    given as the corners and face walls this warpdem holds."""
    if "meshes.points" not in stored or "meshes.indices" not in stored:
        return stored
    stored = dict(stored)
    points = stored.pop("meshes.points")[()]
    indices = stored.pop("meshes.indices")[()]
    offsets = stored["meshes.face_offset"][()]
    stored["meshes.corners"] = points[indices]
    faces = np.arange(len(indices) // 3)
    stored["meshes.face_wall"] = (np.searchsorted(offsets, faces, side="right") - 1).astype(np.int32)
    return stored


def _host_arrays(model):
    n = model.particle_count
    for key, value in model.host.items():
        if isinstance(value, np.ndarray) and value.ndim >= 1 and value.shape[0] == n:
            yield key, value


class FactoriesState:
    """Checkpoint adapter for ``Simulation.factories`` (issue 3's FactoryRunner) until it
    implements the protocol itself: each factory's running totals, pending draw and random state."""

    FIELDS = ("inserted", "inserted_mass", "shortfall", "events", "_pending", "_warned")

    def __init__(self, runner):
        self.runner = runner

    def checkpoint_state(self) -> dict:
        out = {}
        for k, f in enumerate(self.runner.factories):
            out[f"factory_{k}"] = {name: getattr(f, name) for name in self.FIELDS}
            out[f"factory_{k}"]["name"] = f.name
            out[f"factory_{k}"]["rng"] = f._rng.bit_generator.state
        return out

    def restore_state(self, data: dict) -> None:
        for k, f in enumerate(self.runner.factories):
            saved = data.get(f"factory_{k}")
            if saved is None or saved["name"] != f.name:
                raise ValueError(f"checkpoint has no state for factory {k} ({f.name!r})")
            for name in self.FIELDS:
                setattr(f, name, saved[name])
            f._rng.bit_generator.state = saved["rng"]


def _components(sim, extra) -> dict:
    out = {}
    builtin = {}
    runner = getattr(sim, "factories", None)
    if isinstance(runner, Checkpointable):
        builtin["factories"] = runner
    elif runner is not None and hasattr(runner, "factories"):
        builtin["factories"] = FactoriesState(runner)
    relaxation = getattr(sim, "relaxation", None)  # particles created overlapping, still held
    if isinstance(relaxation, Checkpointable):
        builtin["initial_overlap_relaxation"] = relaxation
    for source in (builtin, getattr(sim, "components", {}), extra or {}):
        for name, component in source.items():
            if isinstance(component, Checkpointable):
                if name in out and out[name] is not component and name != "factories":
                    raise ValueError(f"two different components are named {name!r}")
                out[name] = component
    return out


def _write_values(group, data: dict, where: str):
    if not isinstance(data, dict):
        raise ValueError(f"{where}.checkpoint_state() must return a dict, got {type(data).__name__}")
    plain = {}
    for key, value in data.items():
        if not isinstance(key, str) or "/" in key:
            raise ValueError(f"{where}: checkpoint key {key!r} must be a string without '/'")
        if isinstance(value, np.ndarray):
            group[key] = value
        else:
            plain[key] = value
    try:
        group.attrs["values_json"] = json.dumps(plain)
    except TypeError as error:
        raise ValueError(f"{where}: checkpoint values must be numpy arrays or JSON-serialisable ({error})") from None


def _read_values(group) -> dict:
    data = json.loads(group.attrs.get("values_json", "{}"))
    for key, ds in group.items():
        data[key] = ds[()]
    return data


def save_checkpoint(sim, path, *, extra: dict | None = None, metadata: dict | None = None) -> str:
    """Write a checkpoint of ``sim`` (and of the ``extra`` components) to ``path``. Returns the path."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ValueError(f"checkpoint folder {folder} does not exist")
    tmp = path + ".tmp"
    model = sim.model
    with h5py.File(tmp, "w") as f:
        import warpdem

        f.attrs["format"] = FORMAT
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["warpdem_version"] = warpdem.__version__
        f.attrs["time"] = float(sim.time)
        f.attrs["step_count"] = int(sim.step_count)
        f.attrs["last_sort_step"] = int(getattr(sim, "_last_sort", 0))  # sort_interval counts from it
        f.attrs["dt"] = float(sim.dt)
        f.attrs["particle_count"] = int(model.particle_count)
        f.attrs["plane_count"] = int(model.plane_count)
        f.attrs["contact_capacity"] = int(sim.contacts_history.capacity)
        f.attrs["contact_rows"] = contact_rows_layout(sim)
        f.attrs["contact_model"] = model.contact_model.name
        f.attrs["device"] = str(model.device.alias)
        for key, value in (metadata or {}).items():
            f.attrs[key] = value
        state = f.create_group("state")
        for name, array in _arrays_of(sim.state):
            state[name] = array.numpy()
        history = f.create_group("contacts")
        for name, array in _arrays_of(sim.contacts_history):
            history[name] = array.numpy()
        group = f.create_group("model")
        for name, array in _model_arrays(model):
            group[name] = array.numpy()
        host = f.create_group("model_host")
        for name, array in _host_arrays(model):
            host[name] = array
        components = f.create_group("components")
        for name, component in _components(sim, extra).items():
            _write_values(components.create_group(name), component.checkpoint_state(), f"component {name!r}")
    os.replace(tmp, path)
    return path


def contact_rows_layout(sim) -> str:
    """"half" where ``sim`` holds each particle pair once, in its lower index's row, else "full"."""
    return "half" if getattr(sim.solver, "half_pairs", False) else "full"


def _filled(count: np.ndarray, capacity: int):
    """(row, column) of the filled entries of contact rows holding ``count`` entries each."""
    return np.nonzero(np.arange(capacity)[None, :] < count[:, None])


def _packed_rows(rows: dict, row: np.ndarray, values: dict, particle_count: int, where: str) -> dict:
    """Contact rows holding, in each row, the entries (``values[name][e]`` of row ``row[e]``) in
    the order given (rows must come out ascending in partner)."""
    other = rows["other"]
    capacity = other.shape[1]
    count = np.bincount(row, minlength=particle_count).astype(other.dtype)
    if count.size and count.max() > capacity:
        raise ValueError(f"{where}: a particle's contacts need {int(count.max())} columns in this layout, the "
                         f"simulation's rows have {capacity}; restart it on the device that wrote it")
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    column = np.arange(row.size) - start[row]
    out = dict(rows, count=count)
    for name, v in values.items():
        array = np.zeros_like(rows[name])
        if array.shape[1] > 0:
            array[row, column] = v
        out[name] = array
    return out


def convert_contact_rows(rows: dict, particle_count: int, source: str, target: str, where: str) -> dict:
    """The particle contact rows ``rows`` (numpy ``other``, ``spring``, ``rolling``, ``count``)
    converted from layout ``source`` to ``target`` ("full" or "half", see the module's docstring).

    full -> half keeps each pair's entry in its lower index's row (and every plane entry);
    half -> full adds to the higher index's row the mirrored entry (springs reversed: each side's
    copy is the spring seen from its own particle), kept ascending in partner before the planes.
    """
    if source == target:
        return rows
    other, count = rows["other"], rows["count"]
    capacity = other.shape[1]
    n = particle_count
    row, column = _filled(count, capacity)
    partner = other[row, column]
    history = [name for name in ("spring", "rolling") if rows[name].shape[1] > 0]
    if (source, target) == ("full", "half"):
        keep = (partner >= n) | (partner > row)  # plane p is listed as n + p
        values = {"other": partner[keep], **{name: rows[name][row[keep], column[keep]] for name in history}}
        return _packed_rows(rows, row[keep], values, n, where)
    if (source, target) != ("half", "full"):
        raise ValueError(f"{where}: unknown contact row layouts {source!r} -> {target!r}")
    pair = partner < n
    all_rows = np.concatenate([row, partner[pair]])
    all_partners = np.concatenate([partner, row[pair]])
    order = np.lexsort((all_partners, all_rows))
    values = {"other": all_partners[order].astype(other.dtype)}
    for name in history:
        own = rows[name][row, column]
        values[name] = np.concatenate([own, -own[pair]])[order]
    return _packed_rows(rows, all_rows[order], values, n, where)


def _widened_rows(rows: np.ndarray, columns: int) -> np.ndarray:
    """Contact rows (numpy, (particles, c, ...)) in ``columns`` >= c columns, the new ones empty
    (rows of no columns, the rolling rows without EPSD, stay as they are)."""
    if rows.ndim < 2 or rows.shape[1] in (0, columns):
        return rows
    out = np.zeros((rows.shape[0], columns) + rows.shape[2:], dtype=rows.dtype)
    out[:, :rows.shape[1]] = rows
    return out


def _check_attr(f, key, expected, path):
    got = f.attrs[key]
    if isinstance(expected, float):
        same = float(got) == expected
    else:
        same = got == expected
    if not same:
        raise ValueError(f"checkpoint {path}: {key} is {got!r} but this simulation has {expected!r}; "
                         f"restart with the scene and settings the checkpoint was written with")


def _assign(array: wp.array, values: np.ndarray, where: str):
    expected = array.numpy()
    if values.shape != expected.shape or values.dtype != expected.dtype:
        raise ValueError(f"checkpoint {where} has shape {values.shape} and dtype {values.dtype}, this simulation "
                         f"needs {expected.shape} {expected.dtype}")
    array.assign(wp.array(values, dtype=array.dtype, device=array.device))


def load_checkpoint(sim, path, *, extra: dict | None = None) -> dict:
    """Restore ``sim`` (built from the same scene and settings) from a checkpoint. Returns its attributes.

    Components registered on ``sim`` or given in ``extra`` are restored from their saved state;
    a checkpoint that lacks one of them raises ValueError.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"checkpoint {path} does not exist")
    try:
        f = h5py.File(path, "r")
    except OSError as error:
        raise ValueError(f"checkpoint {path} is not a readable HDF5 file ({error})") from None
    with f:
        if f.attrs.get("format") != FORMAT:
            raise ValueError(f"{path} is not a warpdem checkpoint (format attribute missing)")
        version = int(f.attrs.get("format_version", 0))
        if version != FORMAT_VERSION:
            raise ValueError(f"checkpoint {path} has format_version {version}, this warpdem reads {FORMAT_VERSION} "
                             f"(the contact rows changed layout); restart it with the warpdem that wrote it, or "
                             f"run the scene again from its start")
        model = sim.model
        _check_attr(f, "particle_count", int(model.particle_count), path)
        _check_attr(f, "plane_count", int(model.plane_count), path)
        _check_attr(f, "dt", float(sim.dt), path)
        _check_attr(f, "contact_model", model.contact_model.name, path)
        components = _components(sim, extra)
        missing = sorted(set(components) - set(f["components"]))
        if missing:
            raise ValueError(f"checkpoint {path} has no saved state for component(s) {missing}")
        sim.fit_contact_rows(int(f.attrs["contact_capacity"]), f"checkpoint {path}")  # widens unset rows
        for group_name, arrays in (("state", _arrays_of(sim.state)), ("contacts", _arrays_of(sim.contacts_history)),
                                   ("model", _model_arrays(model))):
            arrays = dict(arrays)
            stored = {name: f[group_name][name] for name in f[group_name]}
            if group_name == "model":
                stored = _current_mesh_arrays(stored)
                if "removal.removed_energy" in arrays and "removal.removed_energy" not in stored:
                    # written before the sinks booked the energy they remove: the ledger's own slot
                    # books (restored with it) hold what was removed until then
                    stored["removal.removed_energy"] = np.zeros(arrays["removal.removed_energy"].shape)
            if set(arrays) != set(stored):
                raise ValueError(f"checkpoint {path}: {group_name} arrays {sorted(stored)} do not match this "
                                 f"simulation's {sorted(arrays)}")
            values = {name: stored[name][()] for name in arrays}
            if group_name == "contacts":
                for name in ("other", "spring", "rolling"):  # rows wider than the file's: its entries first
                    values[name] = _widened_rows(values[name], sim.contacts_history.capacity)
                source = str(f.attrs.get("contact_rows", "full"))
                particle_rows = {name: values[name] for name in ("other", "spring", "rolling", "count")}
                values.update(convert_contact_rows(particle_rows, int(model.particle_count), source,
                                                   contact_rows_layout(sim), f"checkpoint {path}"))
            for name, array in arrays.items():
                _assign(array, values[name], f"{group_name}/{name}")
        for name, array in _host_arrays(model):
            if name in f["model_host"]:
                array[...] = f["model_host"][name][()]
        sim.step_count = int(f.attrs["step_count"])
        sim._last_sort = int(f.attrs.get("last_sort_step", 0))
        sim.time = float(f.attrs["time"])
        sim.solver.search.cover_active()  # the restored particles' slots
        sim._graphs.clear()
        sim.solver.reset_alarms()
        # neighbour rows of the restored positions, for reports before the next step (the step
        # rebuilds them itself; with a skin the rebuild schedule changes no result)
        sim.solver.update_neighbors(sim.state)
        for name, component in components.items():
            component.restore_state(_read_values(f["components"][name]))
        return dict(f.attrs)
