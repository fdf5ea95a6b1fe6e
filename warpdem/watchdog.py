"""The watchdog's host side: the last good state, the diagnosis of a failure, and the gentle
release of particles that a scene creates overlapping.

``Simulation.step`` runs in chunks of at most ``watchdog_interval`` steps. Before each chunk
:class:`LastGoodState` copies the state, the contact rows included. On CUDA the copy stays in
device memory while it fits comfortably in what is free (:data:`SNAPSHOT_FREE_FRACTION`). A
million spheres' 364 MB then move at device bandwidth (well under a millisecond) instead of over
PCIe (roughly 7-15 ms at 25-50 GB/s, estimated: a tenth of a 100-step call of the dense block).
Larger states go to pinned host memory, which costs no device memory, so the largest systems
still fit. After it the device alarms
(``kernels/alarms.py``) are read once. When an alarm is up, :func:`diagnose` names the
particle, its position, the time and the likely cause; the simulation is put back to the last
good state (and written as a checkpoint where ``failure_checkpoint`` is set) before
:class:`SimulationUnstableError` is raised, so nothing before the chunk is lost. A contact or
neighbour row that overflowed and may grow also puts the last good state back: the rows widen
and the chunk runs again (see :mod:`warpdem.rows`), so the copy holds everything a step changes.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import warp as wp

from .kernels.relax import cap_relaxing_speed

SNAPSHOT_FREE_FRACTION = 0.25
"""On CUDA the last good state is kept in device memory while it takes at most this fraction of the
device's free memory (checked when its copies are allocated); otherwise in pinned host memory."""

INITIAL_OVERLAP_TOLERANCE = 1.0e-3
"""Initial overlaps deeper than this fraction of the smaller radius are warned about and relaxed."""


def _state_arrays(obj, prefix=""):
    """(name, wp.array) of a dataclass and the dataclasses it holds (clump state, ...); a list of
    arrays gives name_0, name_1, ..."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if isinstance(value, wp.array):
            yield prefix + f.name, value
        elif isinstance(value, (list, tuple)) and value and all(isinstance(v, wp.array) for v in value):
            for k, v in enumerate(value):
                yield f"{prefix}{f.name}_{k}", v
        elif dataclasses.is_dataclass(value) and not isinstance(value, type):
            yield from _state_arrays(value, prefix + f.name + ".")


def snapshot_device(device, nbytes: int, free_fraction: float | None = None) -> tuple[str, bool]:
    """(device, pinned) for a copy of ``nbytes`` of ``device``'s state: the device itself where it is
    the CPU, or a CUDA device with ``nbytes`` at most ``free_fraction`` (default
    :data:`SNAPSHOT_FREE_FRACTION`) of its free memory; else pinned host memory."""
    if free_fraction is None:
        free_fraction = SNAPSHOT_FREE_FRACTION
    if not device.is_cuda:
        return str(device), False
    if nbytes <= free_fraction * device.free_memory:
        return str(device), False
    return "cpu", True


class LastGoodState:
    """Copies of everything a step changes, taken at the start of each watchdog chunk (in device
    memory where it fits, see :func:`snapshot_device`, else in pinned host memory)."""

    def __init__(self):
        self._copies: dict[str, wp.array] = {}
        self.time: float | None = None
        self.step_count: int | None = None
        self._device = None
        self._copy_graph = None
        """A graph of the copies (one launch, where 28 ``wp.copy`` calls of a mesh scene took
        0.49 ms of Python on the CPU), for the arrays of ``_copy_graph_key``."""
        self._copy_graph_key = None

    def _arrays(self, sim):
        yield from _state_arrays(sim.state, "state.")
        yield from _state_arrays(sim.contacts_history, "contacts.")
        m = sim.model
        for f in dataclasses.fields(m):  # per-particle model arrays that factories change
            value = getattr(m, f.name)
            if f.name.startswith("particle_") and isinstance(value, wp.array):
                yield "model." + f.name, value
        if m.bodies is not None:  # clump slots that factories fill and sinks empty (active, mass, inertia)
            for f in dataclasses.fields(m.bodies):
                value = getattr(m.bodies, f.name)
                if isinstance(value, wp.array):
                    yield "model.bodies." + f.name, value
        if m.removal is not None:  # the counts and masses removed (a rerun of the chunk counts them again)
            yield "model.removal.removed_count", m.removal.removed_count
            yield "model.removal.removed_mass", m.removal.removed_mass
            yield "model.removal.removed_energy", m.removal.removed_energy

    def capture(self, sim):
        """Copy the state (asynchronously on CUDA: into pinned host memory, in stream order)."""
        device = sim.model.device
        self._device = device
        arrays = list(self._arrays(sim))
        if {name for name, _ in arrays} != set(self._copies) or any(
                self._copies[name].shape != array.shape or self._copies[name].dtype != array.dtype
                for name, array in arrays):
            # (re)allocate all copies in one place, chosen for their total size
            self._copies = {}
            target, pinned = snapshot_device(device, sum(array.capacity for _, array in arrays))
            for name, array in arrays:
                self._copies[name] = wp.empty(array.shape, dtype=array.dtype, device=target, pinned=pinned)
        # the graph copies the addresses and sizes it was captured with: capture again where one changed
        key = tuple((name, array.ptr, self._copies[name].ptr, array.shape, array.dtype) for name, array in arrays)
        if key != self._copy_graph_key:
            with wp.ScopedCapture(device=device, force_module_load=False) as capture:
                for name, array in arrays:
                    wp.copy(self._copies[name], array)
            self._copy_graph, self._copy_graph_key = capture.graph, key
        wp.capture_launch(self._copy_graph)
        self.time, self.step_count = sim.time, sim.step_count

    @property
    def on_device(self) -> bool | None:
        """Whether the copies are in a CUDA device's memory (None before the first capture)."""
        if not self._copies:
            return None
        return next(iter(self._copies.values())).device.is_cuda

    def restore(self, sim):
        """Put ``sim`` back to the captured state (arrays copied in place, clock reset)."""
        if self.time is None:
            raise ValueError("no state has been captured yet")
        for name, array in self._arrays(sim):
            wp.copy(array, self._copies[name])
        sim.time, sim.step_count = self.time, self.step_count

    def positions(self) -> np.ndarray:
        """Positions [m] of the captured state, (n, 3) float64."""
        wp.synchronize_device(self._device)  # the capture's copies may still be in flight
        x = self._copies["state.positions"].numpy().astype(np.float64)
        low = self._copies.get("state.position_residuals")
        return x if low is None else x + low.numpy()


def diagnose(sim, particle: int, kind: str) -> tuple[str, str]:
    """(what happened, likely cause) for particle ``particle``; ``kind`` is "unstable" or "overlap"."""
    x = sim.positions()[particle]
    v = sim.state.velocities.numpy()[particle].astype(np.float64)
    w = sim.state.angular_velocities.numpy()[particle].astype(np.float64)
    speed = float(np.linalg.norm(v))
    steps = f"dt = {sim.dt:.3g} s ({sim.rayleigh_percent:.0f} % of Rayleigh, {sim.contact_time / sim.dt:.1f} steps " \
            f"per contact at {sim.expected_impact_speed:.3g} m/s)"
    where = f"particle {particle} at ({x[0]:.6g}, {x[1]:.6g}, {x[2]:.6g}) m"
    if kind == "unstable" and not np.all(np.isfinite(np.r_[x, v, w])):
        what = f"{where} has a non-finite position or velocity"
        cause = (f"the explicit integration diverged: {steps} is too large for the stiffest contact; lower dt "
                 f"(rayleigh_fraction) or the Young's modulus")
    elif kind == "unstable":
        what = f"{where} moves at {speed:.3g} m/s, above speed_limit {sim.speed_limit:.3g} m/s"
        cause = (f"energy is being injected (a step too large for the stiffness: {steps}) or an impact faster "
                 f"than expected; lower dt or raise speed_limit if the speed is real")
    else:
        what = f"{where} overlaps a neighbour or wall by more than {sim.solver.overlap_limit:.0%} of its radius"
        cause = (f"an impact faster than expected_impact_speed {sim.expected_impact_speed:.3g} m/s for this "
                 f"stiffness (raise the Young's modulus or expected_impact_speed), or {steps} too coarse to "
                 f"resolve the contact (lower dt)")
    return what, cause


class InitialOverlapRelaxation:
    """Particles created overlapping are released at no more than ``speed`` [m/s].

    Flagged particles (any initial overlap deeper than INITIAL_OVERLAP_TOLERANCE of the smaller
    radius) have their speed capped after each step; a particle is let go once the elastic
    energy of its contacts could no longer launch it faster than ``speed`` (stored <= m
    speed^2 / 2), and all are let go after ``duration`` [s] (four times the deepest initial
    overlap divided by ``speed``). While a particle is held, the normal-damping entry of the
    energy ledger overstates the loss (the dashpots see the uncapped velocity estimate).
    """

    def __init__(self, sim, *, speed: float, overlap_limit: float):
        self.sim = sim
        self.speed = float(speed)
        self.active = False
        n = sim.model.particle_count
        # a digest of a few bytes per particle, not a contact report (which holds a record per
        # contact: for 1e8 spheres tens of GB on the device and on the host)
        digest = sim.solver.summarize_contacts(sim.state, sim.contacts_history, INITIAL_OVERLAP_TOLERANCE)
        depth = digest["deepest"]
        if n == 0:
            return
        worst = int(np.argmax(depth))
        if depth[worst] > overlap_limit:
            raise ValueError(
                f"particle {worst} and {self._partner(digest['deepest_partner'][worst])} are created overlapping by "
                f"{depth[worst]:.1%} of the smaller radius, more than overlap_limit {overlap_limit:.0%}: move them "
                f"apart or raise overlap_limit")
        deep = digest["deep_overlap"] > 0.0  # particles with a contact deeper than the tolerance
        if not deep.any():
            return
        # hold only particles whose initial contacts store enough energy to launch them faster
        # than the cap (a sphere placed at its resting overlap is left alone)
        host = sim.model.host
        start_speed = np.linalg.norm(sim.velocities(), axis=1)
        self.caps = np.maximum(self.speed, start_speed)
        flagged = deep & (digest["stored"] > 0.5 * host["mass"] * self.caps**2)
        if not flagged.any():
            return
        self.held = flagged
        """Which particles are held (host, bool (particle_count,))."""
        self.speed_caps = wp.array(np.where(flagged, self.caps, 0.0).astype(np.float32), dtype=float,
                                   device=sim.model.device)
        """Speed cap of each held particle [m/s], 0 for the others (device; dropped once all are let go)."""
        self.duration = 4.0 * float(np.max(digest["deep_overlap"])) / self.speed
        self.active = True
        warnings.warn(
            f"{int(digest['deep_count'].sum())} contacts start overlapping (deepest {depth[worst]:.2%} of the smaller "
            f"radius, particle {worst}); the {int(flagged.sum())} particles whose contacts store the most "
            f"energy are released at no more than initial_overlap_speed = {self.speed:g} m/s (or their initial "
            f"speed) for up to {self.duration:.3g} s", stacklevel=3)

    def _partner(self, code: int) -> str:
        """The words for a digest's partner code (see :class:`~warpdem.kernels.types.ContactSummary`)."""
        n = self.sim.model.particle_count
        planes = self.sim.model.plane_point.shape[0]
        if code < n:
            return f"particle {code}"
        if code < n + planes:
            return f"plane {code - n}"
        return f"mesh {code - n - planes}"

    def apply(self):
        """Cap the flagged particles' speeds (after a step)."""
        m, s = self.sim.model, self.sim.state
        wp.launch(cap_relaxing_speed, dim=m.particle_count, device=m.device, inputs=[
            s.velocities, s.angular_velocities, m.particle_mass, m.particle_inv_inertia,
            m.particle_radius, self.speed_caps, s.dissipated])

    def update(self):
        """Let go of the particles whose contacts no longer hold enough energy to launch them
        faster than the cap (host side, between chunks)."""
        if not self.active:
            return
        if self.sim.time >= self.duration:
            self._release()
            return
        stored = self.sim.solver.summarize_contacts(self.sim.state, self.sim.contacts_history,
                                                    INITIAL_OVERLAP_TOLERANCE)["stored"]
        self.held &= stored > 0.5 * self.sim.model.host["mass"] * self.caps**2
        if not self.held.any():
            self._release()
            return
        self.speed_caps.assign(np.where(self.held, self.caps, 0.0).astype(np.float32))

    def permute_slots(self, order: np.ndarray) -> None:
        """Follow a sort of the slots (slot s now holds old slot ``order[s]``: warpdem.reorder)."""
        if getattr(self, "held", None) is not None:
            self.held = self.held[order]
        if isinstance(getattr(self, "caps", None), np.ndarray):
            self.caps = self.caps[order]
        if self.active:
            self.speed_caps.assign(np.where(self.held, self.caps, 0.0).astype(np.float32))

    def _release(self):
        """Let every particle go and give the caps' device memory back."""
        self.active = False
        self.held[:] = False
        self.speed_caps = None

    # -- checkpoints (warpdem.checkpoint's Checkpointable protocol) ----------------------------
    def checkpoint_state(self) -> dict:
        """Which particles are still held, their caps [m/s] and the release deadline [s]."""
        if not self.active:
            return {"active": False}
        return {"active": True, "held": self.held.copy(), "caps": np.asarray(self.caps, dtype=np.float64),
                "duration": float(self.duration)}

    def restore_state(self, data: dict) -> None:
        """Hold what the checkpointed run held (a restarted run must not re-hold particles the
        uninterrupted run had let go, nor let go of those it still held)."""
        if not bool(data.get("active", False)):
            self.active = False
            if getattr(self, "held", None) is not None:
                self.held[:] = False
            self.speed_caps = None
            return
        self.held = np.asarray(data["held"], dtype=bool).copy()
        self.caps = np.asarray(data["caps"], dtype=np.float64).copy()
        self.duration = float(data["duration"])
        self.active = True
        self.speed_caps = wp.array(np.where(self.held, self.caps, 0.0).astype(np.float32), dtype=float,
                                   device=self.sim.model.device)
