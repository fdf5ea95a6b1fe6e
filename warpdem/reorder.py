"""Particles sorted by cell: every per-slot array reordered so that neighbours sit in nearby slots.

A flow mixes its particles, and factories refill the slots that sinks empty, so after a while a
particle's neighbours sit in scattered slots and a contact evaluation reads their data from
scattered addresses. On this project's CPU a dense block in random slot order runs 2.4x slower
than in lattice order at 125,000 spheres and 3.2x at 343,000 (benchmarks/RESULTS.md,
``bench_settling.py --shuffle``). :func:`sort_particles` moves the data itself, not only an index:
the active particles in Morton order of their hash-grid cell, then the free slots (so the
per-particle launches, which cover the slots up to the last active one, shrink to the active
count).

What moves: every array a checkpoint holds per slot (the state, the contact history, the
``particle_*`` arrays of the model and their host copies, the persistent ids), the contact rows'
partners (renumbered, each row again ascending in partner, in the solver's layout), and the
per-slot state of the components that follow the slots (``permute_slots(order)``: the mass-flow
and wall-load sensors, the energy ledger and the start-up overlap relaxation). What is rebuilt: the neighbour rows, the mesh
candidate rows and plane masks (the next step rebuilds them), and the step graphs.

Where the contact rows hold each pair twice (the full layout: CUDA), the sort runs on the device:
Morton keys, a radix sort, a gather of each array (copied back in place) and the rows renumbered
in a kernel; only the order (4 bytes a slot) comes to the host, for the host copies and the
components. Where they hold each pair once (the CPU's half layout), the host converts them to the
full layout and back, with numpy, as checkpoints do. The order itself comes from the same kernels
on either device. The physics is that of the unsorted run, up to the order in which each
particle's contact forces are summed.

Not sorted: scenes with clumps (their bodies name their spheres' slots).
"""

from __future__ import annotations

import numpy as np


def device_cell_order(positions, active, cell_size: float):
    """The sort's order on the device of ``positions`` (int32 warp array (n,): slot s of the sorted
    arrays holds old slot ``order[s]``): the active particles ascending in the Morton key of their
    cell (floor(x / ``cell_size`` [m]), :func:`warpdem.kernels.reorder.morton_cell_keys`; ties keep
    their slot order, Warp's radix sort being stable), then the free slots in their slot order."""
    import warp as wp

    from .kernels.reorder import morton_cell_keys

    n = positions.shape[0]
    keys = wp.empty(2 * n, dtype=wp.uint64, device=positions.device)
    slots = wp.empty(2 * n, dtype=wp.int32, device=positions.device)
    wp.launch(morton_cell_keys, dim=n, device=positions.device, inputs=[positions, active, 1.0 / cell_size, keys,
                                                                        slots])
    wp.utils.radix_sort_pairs(keys, slots, n)
    return slots[:n]


def cell_order(positions: np.ndarray, active: np.ndarray, cell_size: float) -> np.ndarray:
    """:func:`device_cell_order` of host arrays (positions [m] (n, 3), active flags (n,)), as int64."""
    import warp as wp

    x = wp.array(np.asarray(positions, dtype=np.float32).reshape(-1, 3), dtype=wp.vec3, device="cpu")
    flags = wp.array(np.asarray(active).astype(np.int32), dtype=wp.int32, device="cpu")
    return device_cell_order(x, flags, cell_size).numpy().astype(np.int64)


def renumbered_contact_rows(rows: dict, order: np.ndarray, where: str) -> dict:
    """Particle contact rows (numpy ``other``, ``spring``, ``rolling``, ``count``; the full
    layout) with their rows moved (row s is old row ``order[s]``) and their particle partners
    renumbered to the new slots, each row again ascending in partner, the planes (listed as
    ``particle_count + p``) after the particles as before."""
    from .checkpoint import _filled, _packed_rows

    n = len(order)
    moved = {name: value[order] for name, value in rows.items()}
    new_slot = np.empty(n, dtype=np.int64)
    new_slot[order] = np.arange(n)
    other, count = moved["other"], moved["count"]
    row, column = _filled(count, other.shape[1])
    partner = other[row, column].astype(np.int64)
    partner = np.where(partner < n, new_slot[np.minimum(partner, n - 1)], partner)
    entries = np.lexsort((partner, row))
    values = {"other": partner[entries].astype(other.dtype)}
    for name in ("spring", "rolling"):
        if moved[name].shape[1] > 0:
            values[name] = moved[name][row, column][entries]
    return _packed_rows(moved, row[entries], values, n, where)


def slot_followers(sim) -> list:
    """The components whose state is kept per slot and must follow a sort (see :func:`sort_particles`)."""
    from .checkpoint import _components

    found = list(_components(sim, None).values())
    for extra in getattr(sim, "_slot_followers", []):
        if not any(extra is f for f in found):
            found.append(extra)
    return found


def _holds_slot_arrays(component, n: int) -> bool:
    """Whether ``component``'s checkpoint state holds an array of one entry per slot."""
    state = component.checkpoint_state()
    return any(isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == n for v in state.values())


def sort_particles(sim) -> bool:
    """Reorder every per-slot array of ``sim`` by cell (see the module docstring). Returns False,
    changing nothing, where the slots are in cell order already. Raises ValueError for scenes with clumps, and for a component that keeps
    per-slot state without a ``permute_slots(order)`` method (it would be scrambled)."""
    import warp as wp

    from .checkpoint import _arrays_of, _assign, _host_arrays, _model_arrays, contact_rows_layout, convert_contact_rows

    model = sim.model
    n = model.particle_count
    if model.bodies is not None:
        raise ValueError("sort_particles: scenes with clumps are not sorted (their bodies name their spheres' "
                         "slots); set sort_interval=0")
    followers = slot_followers(sim)
    for component in followers:
        if hasattr(component, "permute_slots"):
            continue
        if _holds_slot_arrays(component, n):
            raise ValueError(f"sort_particles: component {type(component).__name__} keeps state per particle "
                             f"slot and has no permute_slots(order) method, so a sort would scramble it; "
                             f"give it one, or set sort_interval=0")
    per_slot = [(name, a) for name, a in _arrays_of(sim.state) if a.ndim >= 1 and a.shape[0] == n and name != "time"]
    per_slot += [(name, a) for name, a in _model_arrays(model) if name.startswith("particle_")]
    history = dict(_arrays_of(sim.contacts_history))
    layout = contact_rows_layout(sim)
    if layout == "full":  # on the device: keys, a radix sort and gathers; only the order crosses
        order = _sort_on_device(sim, per_slot, history)
        if order is None:
            return False
    else:  # each pair held once (the CPU): the rows are converted on the host
        order = device_cell_order(sim.state.positions, model.particle_active,
                                  sim.solver.search.cell_size).numpy().astype(np.int64)
        if np.array_equal(order, np.arange(n)):
            return False
        where = "sort_particles"
        for name, array in per_slot:
            _assign(array, np.ascontiguousarray(array.numpy()[order]), f"{where} {name}")
        particle_rows = {name: history[name].numpy() for name in ("other", "spring", "rolling", "count")}
        rows = convert_contact_rows(particle_rows, n, layout, "full", where)
        rows = convert_contact_rows(renumbered_contact_rows(rows, order, where), n, "full", layout, where)
        for name, array in history.items():
            values = rows[name] if name in rows else array.numpy()[order]
            _assign(array, np.ascontiguousarray(values), f"{where} contacts.{name}")
    for _, array in _host_arrays(model):
        array[...] = array[order]
    for component in followers:
        if hasattr(component, "permute_slots"):
            component.permute_slots(order)
    search = sim.solver.search
    search.cover_active()
    sim._graphs.clear()
    search.invalidate()
    sim.solver.update_neighbors(sim.state)  # rows for reports before the next step (it rebuilds them too)
    wp.synchronize_device(model.device)
    return True


def _sort_on_device(sim, per_slot: list, history: dict) -> np.ndarray | None:
    """Sort the slots on the device (contact rows in the full layout): the order of
    :func:`cell_order` from a radix sort of the cells' Morton keys, every per-slot array gathered
    and copied back in place, the contact rows' partners renumbered and each row sorted again.
    Returns the order (host int64), or None where it is the identity (nothing changed)."""
    import warp as wp

    from .kernels.reorder import gather_slot_rows, gather_slots, invert_order, renumber_contact_rows

    model = sim.model
    device = model.device
    n = model.particle_count
    order_device = device_cell_order(sim.state.positions, model.particle_active, sim.solver.search.cell_size)
    order = order_device.numpy().astype(np.int64)
    if np.array_equal(order, np.arange(n)):
        return None
    for _, array in list(per_slot) + [(k, a) for k, a in history.items() if a.ndim >= 1 and a.shape[0] == n]:
        if array.size == 0:
            continue
        moved = wp.empty_like(array)
        kernel = gather_slots if array.ndim == 1 else gather_slot_rows
        wp.launch(kernel, dim=array.shape if array.ndim == 2 else n, device=device, inputs=[array, order_device, moved])
        wp.copy(array, moved)
    new_slot = wp.empty(n, dtype=wp.int32, device=device)
    wp.launch(invert_order, dim=n, device=device, inputs=[order_device, new_slot])
    wp.launch(renumber_contact_rows, dim=n, device=device, inputs=[
        new_slot, history["count"], history["other"], history["spring"], history["rolling"]])
    return order
