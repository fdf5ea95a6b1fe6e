"""Simulation: owns the model, state, contact history and solver, and runs the time loop."""

from __future__ import annotations

import contextlib
import math
import os
import warnings
from dataclasses import dataclass

import numpy as np
import warp as wp

from . import _validate as check
from . import solver as solver_settings
from .contact_models import ContactModel
from .energy import EnergyReport, mechanical_energy
from .errors import CapacityError, SimulationUnstableError
from .kernels.alarms import ALARM_MESH_CANDIDATE_OVERFLOW, NO_PARTICLE
from .kernels.mesh import MESH_SLOTS
from .lanes import host_lane
from .model import ContactHistory
from .rows import DEFAULT_CONTACT_COLUMNS, DEFAULT_SKIN_NEIGHBOR_COLUMNS, MAX_ROW_COLUMNS, RowSizes, skin_volume_factor
from .scene import Scene
from .solver import MAX_MESH_CANDIDATES, ContactReport, LaneStages, MeshCandidateRows, Solver, grid_query_cells
from .timestep import rayleigh_time_step
from .watchdog import InitialOverlapRelaxation, LastGoodState, diagnose

GRAPH_STEPS = 16
"""Steps in the long step graph (even: see ``Simulation._graph``)."""
RAYLEIGH_WARN_FRACTION = 0.4
MIN_STEPS_PER_CONTACT = 10
MAX_IMPACT_SPEED = 1.0e4
"""Largest ``expected_impact_speed`` [m/s] accepted (sound crosses rock at about 5e3 m/s)."""


class Simulation:
    """Run a :class:`Scene`.

    Args:
        scene: what to simulate.
        contact_model: ``"hertz_mindlin"``, ``"linear"`` or a :class:`ContactModel` instance.
        dt: time step [s]; if ``None``, ``rayleigh_fraction`` of the Rayleigh time of the
            smallest particle.
        rayleigh_fraction: step as a fraction of the Rayleigh time, in (0, 1]; used when dt is None.
        grid_cell: neighbour cell-list cell size as a multiple of R_min (> 0); default: the
            largest particle's diameter plus the neighbour skin, the farthest a query reaches
            (r_i + r_max + skin), so that it visits at most 27 cells. Any size is exact (the
            neighbour rows and the results do not depend on it); cells much larger than the reach
            make each query scan more particles, much smaller ones more cells.
        device: ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or ``None`` (Warp's default: CUDA if present).
        max_contacts_per_particle: size of each particle's contact rows (the contact history
            against particles and planes together, 28 bytes a column with EPSD rolling, 16
            without). Left unset (None), the rows start at 8 columns for equal spheres (a dense
            packing holds about 6 contacts a sphere; 8 x ((1 + R_max/R_min) / 2)^2 for mixed
            sizes, at most 512) and grow where a particle needs more: the simulation goes back to
            its last good state (the start of the watchdog chunk, or the initial state), widens
            the rows to max(needed, 1.5 x the old size) columns, at most 512, keeping every
            contact's history, and runs the steps since again, with a warning naming the new size
            (pass it to skip the rerun). The result equals a run with the wider rows from the
            start (bit for bit on the CPU). A size that is set is respected: contacts beyond it
            stop the run with a CapacityError that asks for more.
        max_neighbors_per_particle: size of each particle's neighbour rows (4 bytes a column),
            >= max_contacts_per_particle. Left unset: as wide as the contact rows without a skin
            (the neighbours are then the pairs within r_i + r_j, the contacts), growing with them;
            with a skin max(max_contacts_per_particle, 8 for equal spheres, times the size
            factor for mixed sizes, and for skins above 0.4 R_min the volume of the larger reach,
            ((2 + skin) / 2.4)^3; the rows of equal spheres then hold 16 columns up to a skin of
            0.4 R_min), growing on overflow as the contact rows do. Set, a full row
            raises CapacityError.
        neighbor_skin: neighbour-list skin as a multiple of R_min (>= 0; default 0.4). A skin
            rebuilds the neighbour rows only when a particle has moved half of it (rows then hold
            max_neighbors_per_particle + max(8, half) entries); 0 rebuilds them every step (the
            least memory, 440 against 494 B a sphere in CUDA's rows of a dense block of equal
            spheres, but slower: on this project's CPU the settling block of 2,000 and 10,000
            spheres stepped 1.5 to 1.9 times faster with the skin, benchmarks/RESULTS.md).
            With mesh walls, each particle also keeps the triangles of the static walls (belts
            included) near its box enlarged by the skin, rebuilt with the neighbour rows, and the
            walls' trees are not searched in between; the contacts are bit-identical to those of
            skin 0. Walls that move rigidly are searched every step, and so are all walls when
            the skin is below 1e-5 of the walls' extent (float32 rounding: see
            ``warpdem.solver.MeshCandidateRows.smallest_skin``).
        mesh_candidate_capacity: triangles each particle's mesh candidate row holds (4 bytes each,
            1 ... MAX_MESH_CANDIDATES of warpdem.solver); default from the walls' median edge and
            the largest radius plus the skin, at least DEFAULT_MESH_CANDIDATES. A particle with
            more has its walls searched instead (the same contacts); left unset, the rows then
            widen to max(needed, 1.5 x) at the next rebuild, with a warning naming the size to
            pass; set, the run stops with a CapacityError that asks for more. Only with mesh
            walls and a neighbour skin that keeps rows.
        expected_impact_speed: fastest impact [m/s] for the steps-per-contact check, in (0, 1e4];
            default from initial speeds and the fall height to the lowest floor.
        overlap_limit: stop when an overlap exceeds this fraction of the radius (watchdog).
        speed_limit: stop when a particle is faster than this [m/s] (watchdog).
        watchdog_interval: steps between watchdog checks (>= 1); the last good state is copied
            at the start of each such chunk and restored when a check fails.
        failure_checkpoint: path of the checkpoint to write of the last good state when the
            watchdog stops the run; ``None`` keeps it in memory only (``last_good``).
        initial_overlap_speed: particles created overlapping are released at no more than this
            speed [m/s] (> 0) until they separate; a warning says how many.
        sort_interval: steps between sorts of the particles' slots by cell (integer >= 0; 0, the
            default: never), which keep neighbours in nearby memory as a flow mixes them (see
            :meth:`sort_particles`; not with clumps).
        sphere_orientations: integrate the orientation of each lone sphere from its spin (True,
            the default). False leaves a lone sphere's orientation as it was placed: it enters no
            force or torque, so positions, velocities and spins are the same to the bit, and each
            step's kick-drift reads and writes 32 bytes a sphere fewer (about 7 us of the 1M
            dense block's 490 us step on an H200, benchmarks/RESULTS.md; LIGGGHTS' ``fix
            nve/sphere`` does not integrate it either). Clumps always carry their orientation.
    """

    def __init__(self, scene: Scene, *, contact_model: ContactModel | str = "hertz_mindlin", dt: float | None = None,
                 rayleigh_fraction: float = 0.2, grid_cell: float | None = None, device=None,
                 max_contacts_per_particle: int | None = None, max_neighbors_per_particle: int | None = None,
                 neighbor_skin: float = 0.4, mesh_candidate_capacity: int | None = None,
                 expected_impact_speed: float | None = None,
                 overlap_limit: float = 0.3, speed_limit: float | None = None, track_energy: bool = True,
                 watchdog_interval: int = 1000, failure_checkpoint=None, initial_overlap_speed: float = 0.1,
                 sort_interval: int = 0, sphere_orientations: bool = True):
        if not isinstance(scene, Scene):
            raise ValueError(f"scene must be a warpdem.Scene, got {type(scene).__name__}")
        rayleigh_fraction = check.in_range("rayleigh_fraction", rayleigh_fraction, 0.0, 1.0,
                                           low_open=True, high_open=False)
        if dt is not None:
            dt = check.positive("dt", dt, "s")
        overlap_limit = check.in_range("overlap_limit", overlap_limit, 0.0, 1.0, low_open=True, high_open=False)
        self.watchdog_interval = check.positive_int("watchdog_interval", watchdog_interval)
        initial_overlap_speed = check.positive("initial_overlap_speed", initial_overlap_speed, "m/s")
        if failure_checkpoint is not None and not isinstance(failure_checkpoint, (str, os.PathLike)):
            raise ValueError(f"failure_checkpoint must be a path or None, got {failure_checkpoint!r}")
        self.failure_checkpoint = failure_checkpoint
        track_energy = check.boolean("track_energy", track_energy)
        sphere_orientations = check.boolean("sphere_orientations", sphere_orientations)
        sort_interval = check.non_negative_int("sort_interval", sort_interval)  # before the scene's checks
        if not isinstance(contact_model, (str, ContactModel)):
            raise ValueError(f"contact_model must be a name or a ContactModel, got {type(contact_model).__name__}")
        self.model, self.state = scene.finalize(contact_model, device=device)
        m = self.model
        # persistent ids (host only: they change only where the host inserts): the scene's
        # particles 0, 1, ... in slot order; factories number theirs on from the largest id
        initially = m.particle_active.numpy() != 0
        m.host["particle_id"] = np.where(initially, np.cumsum(initially) - 1, -1).astype(np.int64)
        r_min, r_max = m.min_radius, m.max_radius
        if grid_cell is None:
            # a query reaches r_i + r_max + skin <= one cell: it visits at most 3 cells an axis (27), not 4 (64)
            grid_cell = 2.0 * r_max / r_min + check.non_negative("neighbor_skin", neighbor_skin, "R_min")
        self.grid_cell = check.positive("grid_cell", grid_cell, "R_min")
        if grid_query_cells(self.grid_cell * r_min, r_max) > 50_000:
            warnings.warn(f"grid_cell = {self.grid_cell:g} R_min is small for particles up to "
                          f"{r_max / r_min:.3g} R_min: each neighbour query visits "
                          f"{grid_query_cells(self.grid_cell * r_min, r_max)} cells (slow but correct)")
        size_factor = ((1.0 + r_max / r_min) / 2.0) ** 2  # more and smaller neighbours around a large sphere
        contacts_grow = max_contacts_per_particle is None
        if contacts_grow:
            max_contacts_per_particle = int(min(MAX_ROW_COLUMNS, math.ceil(DEFAULT_CONTACT_COLUMNS * size_factor)))
        capacity = check.positive_int("max_contacts_per_particle", max_contacts_per_particle)
        skin = check.non_negative("neighbor_skin", neighbor_skin, "R_min") * r_min
        neighbors_follow = max_neighbors_per_particle is None and skin == 0.0
        self._neighbor_setting = "max_contacts_per_particle" if neighbors_follow else "max_neighbors_per_particle"
        """The setting that sizes the neighbour rows (named when they overflow)."""
        neighbors_grow = max_neighbors_per_particle is None and (contacts_grow or skin > 0.0)
        if max_neighbors_per_particle is None:
            if skin == 0.0:
                max_neighbors_per_particle = capacity
            else:
                max_neighbors_per_particle = max(capacity, int(min(MAX_ROW_COLUMNS, math.ceil(
                    DEFAULT_SKIN_NEIGHBOR_COLUMNS * size_factor * skin_volume_factor(skin / r_min)))))
        neighbor_capacity = check.positive_int("max_neighbors_per_particle", max_neighbors_per_particle)
        if neighbor_capacity < capacity:
            raise ValueError(f"max_neighbors_per_particle ({neighbor_capacity}) must be >= max_contacts_per_particle "
                             f"({capacity}): contacts are found among the neighbours")
        self.row_sizes = RowSizes(contacts=capacity, neighbors=neighbor_capacity, skin=skin > 0.0,
                                  contacts_grow=contacts_grow, neighbors_grow=neighbors_grow,
                                  neighbors_follow=neighbors_follow)
        """Columns of the contact and neighbour rows now, and which grow on overflow (see :mod:`warpdem.rows`)."""

        self.rayleigh_time = min(
            rayleigh_time_step(float(r), mat.density, mat.shear_modulus, mat.poisson_ratio)
            for mat_index, mat in enumerate(m.materials)
            for r in m.host["radius"][m.host["material"] == mat_index][:1].tolist()
            + ([float(m.host["radius"][m.host["material"] == mat_index].min())]
               if np.any(m.host["material"] == mat_index) else [])
        )
        self.dt = dt if dt is not None else rayleigh_fraction * self.rayleigh_time
        self._check_time_step(scene, expected_impact_speed)
        if speed_limit is None:
            speed_limit = max(100.0, 10.0 * self.expected_impact_speed)
        self.speed_limit = check.positive("speed_limit", speed_limit, "m/s")

        self.contacts_history = ContactHistory.allocate(
            m.particle_count, capacity, m.device, mesh_slots=MESH_SLOTS if m.features.meshes else 0,
            rolling_history=m.features.rolling_friction and m.contact_model.rolling_model == "epsd")
        self.solver = Solver(m, cell_size=self.grid_cell * r_min, capacity=capacity, neighbor_skin=skin,
                             neighbor_capacity=self.row_sizes.neighbor_rows,
                             overlap_limit=overlap_limit, speed_limit=self.speed_limit, track_energy=track_energy,
                             mesh_candidate_capacity=self._mesh_candidate_capacity(skin, mesh_candidate_capacity),
                             sphere_orientations=sphere_orientations)
        self._mesh_candidates_grow = mesh_candidate_capacity is None
        """Mesh candidate rows left at their default size widen where a particle needs more."""
        self.time = 0.0
        self.step_count = 0
        self._reads: dict | None = None  # inside reading(): one contact evaluation, one host copy of each array read
        self._graphs: dict = {}  # step graphs by step count; "lanes": the two-thread step's stages
        from .factory import FactoryRunner

        self.factories = FactoryRunner(self, list(scene._factories)) if scene._factories else None
        """Host side of the scene's factories (insertion between chunks of steps), or None."""
        self.components: dict[str, object] = {}
        """Named parts with state of their own (factories, belts, sensors): see register_component."""
        self._slot_followers: list = []
        """Parts outside ``components`` whose per-slot state follows a sort (a Recorder's sensors
        and ledger): see :meth:`follow_slots`."""
        self._last_sort = 0
        self.set_sort_interval(sort_interval)
        self.last_good = LastGoodState()
        """The state at the start of the latest watchdog chunk (see :mod:`warpdem.watchdog`); before
        the first, the initial state (rows that overflow at once grow and start again from it)."""
        self.last_good.capture(self)
        self._initial_forces()
        while self._grow_full_rows(self.solver.read_alarms(), stacklevel=3):
            self._initial_forces()
        if np.any(self.solver.read_alarms()[2:] != 0):
            self._check_alarms()  # rows overflowed: CapacityError before looking at overlaps
        self.relaxation = InitialOverlapRelaxation(self, speed=initial_overlap_speed, overlap_limit=overlap_limit)
        """Gentle release of particles created overlapping."""
        self._check_alarms()

    def _initial_forces(self):
        """The forces of the contacts the scene starts with, for the first half kick."""
        self.solver.update_neighbors(self.state)
        self.solver.eval_contact_forces(self.state, self.contacts_history, 0.0)
        self.solver.gather_clump_loads(self.state)

    def _mesh_candidate_capacity(self, skin: float, setting) -> int:
        """The mesh candidate rows' capacity from ``mesh_candidate_capacity``, checked; 0: no rows
        (no mesh walls, no skin [m], or one too small for the walls' extent)."""
        m = self.model
        if m.meshes is None or skin == 0.0:
            if setting is not None:
                raise ValueError("mesh_candidate_capacity applies to mesh walls with a neighbour skin, and this "
                                 f"simulation has {'no mesh walls' if m.meshes is None else 'neighbor_skin 0'}: "
                                 "leave it unset")
            return 0
        smallest = MeshCandidateRows.smallest_skin(m)
        if skin < smallest:
            # rows would need a margin the float32 rounding eats: search the walls every step
            if setting is not None:
                raise ValueError(f"mesh_candidate_capacity applies only where mesh candidate rows are kept, and "
                                 f"neighbor_skin {skin / m.min_radius:g} R_min is below the "
                                 f"{smallest / m.min_radius:.3g} R_min the mesh walls' extent needs (float32 "
                                 f"rounding): leave it unset or use a larger neighbor_skin")
            return 0
        if setting is None:
            return MeshCandidateRows.default_capacity(m, skin)
        capacity = check.positive_int("mesh_candidate_capacity", setting)
        if capacity > MAX_MESH_CANDIDATES:
            raise ValueError(f"mesh_candidate_capacity must be in 1 ... {MAX_MESH_CANDIDATES}, got {capacity}")
        return capacity

    # -- time-step checks --------------------------------------------------------------------
    @property
    def rayleigh_percent(self) -> float:
        """dt as a percentage of the Rayleigh time of the smallest particle."""
        return 100.0 * self.dt / self.rayleigh_time

    def _check_time_step(self, scene: Scene, expected_impact_speed):
        m = self.model
        host = m.host
        if expected_impact_speed is None:
            x, speeds = scene._launch_points()
            g = np.asarray(m.gravity)
            g_norm = float(np.linalg.norm(g))
            height = 0.0
            if g_norm > 0.0:
                up = -g / g_norm
                floors = [k for k in range(m.plane_count) if host["plane_normal"][k] @ up > 0.5]
                if m.meshes is not None:  # the lowest mesh wall is a floor too
                    height = float(np.max(x @ up) - np.min(m.meshes.host["lower"] @ up))
                if floors:
                    gaps = [(x - host["plane_point"][k]) @ host["plane_normal"][k] for k in floors]
                    height = float(np.max(np.min(np.stack(gaps), axis=0)))
                elif m.meshes is None:
                    height = float(np.ptp(x @ up))
            expected_impact_speed = float(speeds.max()) + math.sqrt(2.0 * g_norm * max(height, 0.0))
            expected_impact_speed = max(expected_impact_speed, 0.1)
            if not expected_impact_speed <= MAX_IMPACT_SPEED:
                raise ValueError(
                    f"the scene's initial speeds and fall height give impacts at {expected_impact_speed:.3g} m/s, "
                    f"above {MAX_IMPACT_SPEED:g} m/s (faster than sound in rock): check the particles' "
                    "velocities and the gravity, or pass expected_impact_speed in (0, "
                    f"{MAX_IMPACT_SPEED:g}] m/s")
        self.expected_impact_speed = check.in_range("expected_impact_speed [m/s]", expected_impact_speed, 0.0,
                                                    MAX_IMPACT_SPEED, low_open=True, high_open=False)

        if self.dt > RAYLEIGH_WARN_FRACTION * self.rayleigh_time:
            warnings.warn(f"dt = {self.dt:.3g} s is {self.rayleigh_percent:.0f} % of the Rayleigh time "
                          f"{self.rayleigh_time:.3g} s (above {RAYLEIGH_WARN_FRACTION:.0%}): dense packings may "
                          f"go unstable; lower rayleigh_fraction")
        # shortest contact: the smallest particle against its own material and against each wall
        k = int(np.argmin(host["radius"]))
        r, mass = float(host["radius"][k]), float(host["mass"][k])
        table = m.pair_properties_host[host["material"][k]]
        partners = [(table[host["material"][k]]["youngs_modulus_eff"], 0.5 * r, 0.5 * mass)]
        partners += [(table[mat]["youngs_modulus_eff"], r, mass) for mat in set(host["plane_material"].tolist())]
        if m.meshes is not None:
            partners += [(table[mat]["youngs_modulus_eff"], r, mass) for mat in set(m.meshes.host["material"].tolist())]
        t_contact = min(m.contact_model.contact_time(r_eff, m_eff, e_eff, self.expected_impact_speed)
                        for e_eff, r_eff, m_eff in partners)
        self.contact_time = t_contact
        if t_contact / self.dt < MIN_STEPS_PER_CONTACT:
            warnings.warn(f"dt = {self.dt:.3g} s gives {t_contact / self.dt:.1f} steps per contact at the "
                          f"expected impact speed {self.expected_impact_speed:.3g} m/s (contact time "
                          f"{t_contact:.3g} s); at least {MIN_STEPS_PER_CONTACT} are needed: lower dt")

    def register_component(self, name: str, component) -> None:
        """Attach a part that has state or energy of its own (a factory, a belt, a sensor).

        Checkpoints save and restore any component that has ``checkpoint_state() -> dict`` and
        ``restore_state(dict)`` (see :mod:`warpdem.checkpoint`); the energy ledger adds the terms
        of any that has ``energy_terms() -> dict`` (see :mod:`warpdem.ledger`).
        """
        if not isinstance(name, str) or not name or "/" in name:
            raise ValueError(f"component name must be a non-empty string without '/', got {name!r}")
        if name in self.components and self.components[name] is not component:
            raise ValueError(f"a different component is already registered as {name!r}")
        self.components[name] = component

    # -- time loop ---------------------------------------------------------------------------
    def step(self, count: int = 1):
        """Advance ``count`` steps of dt; checks the watchdog once at the end.

        With factories, the steps run in chunks that end at each insertion time, where the
        factories insert what fell due (on the host).
        """
        count = check.positive_int("step(count)", count) if count != 0 else 0
        if self._reads:
            self._reads.clear()  # a step inside reading() moves the state on
        if self.factories is None:
            self._step_chunk(count)
            return
        remaining = count
        while True:
            self.factories.insert_due(self.time)
            self.solver.search.invalidate()  # new particles are in no neighbour row yet
            if remaining == 0:
                break
            wait = self.factories.next_time() - self.time
            chunk = remaining if not math.isfinite(wait) else max(1, min(remaining, math.ceil(wait / self.dt - 1e-6)))
            self._step_chunk(chunk)
            remaining -= chunk

    def active(self) -> np.ndarray:
        """Which particle slots hold a particle now (bool, (n,)); factory slots wait inactive."""
        return self.model.particle_active.numpy() != 0

    def particle_ids(self) -> np.ndarray:
        """Persistent id of the particle in each slot (int64, (n,)), -1 for an empty slot.

        A particle keeps its id for its life; ids are never reused (a refilled slot gets a new
        one). Scene particles are numbered 0, 1, ... in slot order, factory particles on from
        there in insertion order (each sphere of a clump has its own id). Checkpoints keep them.
        """
        return np.where(self.active(), self.model.host["particle_id"], -1)

    def removed(self) -> dict:
        """{"domain" or sink name: (particles removed, mass removed [kg])} so far."""
        if self.model.removal is None:
            return {}
        return self.model.removal.totals()

    def sort_particles(self) -> bool:
        """Reorder the particles' slots by hash-grid cell (Morton order), moving every per-slot
        array, so that neighbours sit in nearby slots: see :mod:`warpdem.reorder`. The physics
        stays that of the unsorted run up to the order in which a particle's contact forces are
        summed. Returns False, changing nothing, where the slots are in cell order already.
        ``sort_interval`` runs it every so many steps (at the start of a watchdog chunk)."""
        from .reorder import sort_particles

        return sort_particles(self)

    def set_sort_interval(self, steps: int, field: str = "sort_interval") -> None:
        """Sort the slots by cell every ``steps`` steps (integer >= 0; 0: never; not with clumps);
        ``field`` names the setting in the error (``warpdem run --sort-every``)."""
        steps = check.non_negative_int(field, steps)
        if steps and self.model.bodies is not None:
            raise ValueError(f"{field} must be 0 for a scene with clumps (their bodies name their spheres' slots), "
                             f"got {steps}")
        self.sort_interval = steps
        """Steps between sorts of the slots by cell (0: never); see :meth:`sort_particles`."""

    def follow_slots(self, component) -> None:
        """Have ``component`` follow sorts of the slots (its ``permute_slots(order)``: slot s then
        holds old slot ``order[s]``); components registered with :meth:`register_component` do."""
        if not any(component is c for c in self._slot_followers):
            self._slot_followers.append(component)

    def _step_chunk(self, count: int):
        """``count`` steps in watchdog chunks: sort the slots when due, copy the last good state,
        step, check the alarms."""
        while count > 0:
            chunk = min(count, self.watchdog_interval)
            if self.relaxation.active:
                chunk = min(chunk, 100)
            if self.sort_interval and self.step_count - self._last_sort >= self.sort_interval:
                self._last_sort = self.step_count
                self.sort_particles()
            self.last_good.capture(self)
            self._steps(chunk)
            alarms = self.solver.read_alarms()
            while self._grow_full_rows(alarms):
                self._steps(chunk)  # again, from the last good state, with the wider rows
                alarms = self.solver.read_alarms()
            self._check_alarms(alarms)
            self.relaxation.update()
            count -= chunk

    def _steps(self, count: int):
        if self.relaxation.active:
            for _ in range(count):
                self.solver.step(self.state, self.contacts_history, self.dt)
                self.relaxation.apply()
        elif self.solver.mesh_lane and self.solver.search.span >= solver_settings.CPU_MESH_LANE_MIN_SPAN:
            self._lane_steps(count)
        else:
            self._graph_steps(count)
        self.step_count += count
        self.time = self.step_count * self.dt

    def _graph_steps(self, count: int):
        # CUDA graphs, and Warp's CPU graphs (3x fewer microseconds per step at 1,000 spheres). With a
        # neighbour skin the rebuild is a conditional node (wp.capture_if); the cell list allocates
        # nothing, so the node can be instantiated and no step reads the rebuild test on the host.
        # Long runs replay a graph of GRAPH_STEPS steps (fewer graph launches: small scenes are
        # bound by launch latency), the rest a graph of two, an odd last step a graph of one.
        runs, rest = divmod(count, GRAPH_STEPS)
        if runs:
            graph = self._graph(GRAPH_STEPS)
            for _ in range(runs):
                wp.capture_launch(graph)
        pairs, rest = divmod(rest, 2)
        if pairs:
            graph = self._graph(2)
            for _ in range(pairs):
                wp.capture_launch(graph)
        if rest:  # a graph too: chunks end at factory events and sensor samples, so half of them are odd
            wp.capture_launch(self._graph(1))

    def _lane_steps(self, count: int):
        """Steps on two host threads (``Solver.lane_stages``): the same results to the bit. Where
        the rows are rebuilt on both threads, the host reads the rebuild flag after each drift (a
        CPU array: no copy, no wait). Where the kicks fuse, each step after the first starts with
        the previous step's kick (``start_finishing``) and only the last one ends with ``end``."""
        graphs = self._lane_graphs()
        lane = host_lane()
        rebuild_flag = self.solver.search.rebuild_flag.numpy() if graphs.rebuild_main is not None else None
        fused = graphs.start_finishing is not None
        for k in range(count):
            wp.capture_launch(graphs.start_finishing if fused and k > 0 else graphs.start)
            if rebuild_flag is not None and rebuild_flag[0]:
                self._on_two_lanes(lane, graphs.rebuild_main, graphs.rebuild_second)
            self._on_two_lanes(lane, graphs.main, graphs.second)
            if not fused or k == count - 1:
                wp.capture_launch(graphs.end)

    @staticmethod
    def _on_two_lanes(lane, main, second):
        """Replay graph ``second`` on the host lane while this thread replays ``main``."""
        lane.start(second)
        try:
            wp.capture_launch(main)
        finally:
            lane.join()

    def run(self, duration: float):
        """Advance by ``duration`` [s] (rounded to whole steps)."""
        duration = check.non_negative("run(duration)", duration, "s")
        steps = int(round(duration / self.dt))
        if steps:
            self.step(steps)

    def _graph(self, steps: int = 2):
        """A graph (CUDA, or Warp's CPU graph) of ``steps`` steps (the contact rows are rebuilt in
        place, so any graph replays from any step)."""
        if steps < 1:
            raise ValueError(f"a step graph holds at least one step, got {steps}")
        key = steps
        if key not in self._graphs:
            with wp.ScopedCapture(device=self.model.device) as capture:
                self.solver.steps(self.state, self.contacts_history, self.dt, steps)
            self._graphs[key] = capture.graph
        return self._graphs[key]

    def _lane_graphs(self) -> LaneStages:
        """One step's graphs for two host threads: ``Solver.lane_stages`` with each stage captured
        in a graph (None stays None), kept with the step graphs (captured again when those are)."""
        key = "lanes"
        if key not in self._graphs:
            graphs = []
            for stage in self.solver.lane_stages(self.state, self.contacts_history, self.dt):
                if stage is None:
                    graphs.append(None)
                    continue
                with wp.ScopedCapture(device=self.model.device) as capture:
                    stage()
                graphs.append(capture.graph)
            self._graphs[key] = LaneStages(*graphs)
        return self._graphs[key]

    # -- rows that grow ----------------------------------------------------------------------
    def _grow_full_rows(self, alarms: np.ndarray, *, stacklevel: int = 4) -> bool:
        """Where a contact or neighbour row overflowed (``alarms``, as read from the solver) and its
        size was left unset: put the last good state back, widen the rows (see :mod:`warpdem.rows`)
        and return True, for the caller to run the steps since that state again. False where no
        row overflowed, or one whose size was set did (``_check_alarms`` then raises CapacityError)."""
        contacts_needed, neighbors_needed, face_overflow = (int(a) for a in alarms[2:5])
        if face_overflow or not (contacts_needed or neighbors_needed):
            return False
        old = self.row_sizes
        new = old.grown(contacts_needed, neighbors_needed)
        if new is None:
            return False
        self.last_good.restore(self)
        self._resize_rows(new)
        self.last_good.capture(self)  # in the new shapes, should the rerun overflow again
        grew, settings = [], []
        if new.contacts != old.contacts:
            grew.append(f"contact rows from {old.contacts} to {new.contacts}")
            settings.append(f"max_contacts_per_particle={new.contacts}")
        if new.neighbor_rows != old.neighbor_rows and not new.neighbors_follow:
            grew.append(f"neighbour rows from {old.neighbor_rows} to {new.neighbor_rows}")
            settings.append(f"max_neighbors_per_particle={new.neighbors}")
        needed = ([f"{contacts_needed} contacts (particles and planes)"] if contacts_needed else []) + (
            [f"{neighbors_needed} neighbours"] if neighbors_needed else [])
        warnings.warn(f"{' and '.join(grew).replace(' rows from', ' rows grew from', 1)} columns: a particle had "
                      f"{' and '.join(needed)}; the simulation went back to t = {self.time:.6g} s and runs again "
                      f"from there. Pass {' and '.join(settings)} to Simulation to start with rows that fit "
                      f"(no rerun)", stacklevel=stacklevel)
        return True

    def _resize_rows(self, sizes: RowSizes):
        """Rows of ``sizes`` (contact history kept column by column, neighbour rows rebuilt at the
        next update), the kernels built for them, the step graphs to be captured again."""
        self._graphs.clear()  # captured with the old kernels and rows (and holding them)
        if sizes.contacts != self.contacts_history.capacity:
            self.contacts_history.widen(sizes.contacts)
        self.row_sizes = sizes
        self.solver.resize_rows(capacity=sizes.contacts, neighbor_capacity=sizes.neighbor_rows)
        self.solver.reset_alarms()

    def fit_contact_rows(self, columns: int, where: str):
        """Widen the contact rows to ``columns`` (those of a checkpoint) where they are narrower and
        ``max_contacts_per_particle`` was left unset; a ValueError naming ``where`` where it was set."""
        sizes = self.row_sizes.holding(columns)
        if sizes is None:
            raise ValueError(f"{where}: its contact rows hold {columns} columns, this simulation's "
                             f"max_contacts_per_particle = {self.row_sizes.contacts}: build it with "
                             f"max_contacts_per_particle >= {columns}, or leave it unset (rows then grow to fit)")
        if sizes != self.row_sizes:
            self._resize_rows(sizes)

    def _grow_mesh_candidate_rows(self, needed: int) -> bool:
        """Widen the mesh candidate rows left at their default size to hold ``needed`` triangles
        (max(needed, 1.5 x the old size), at most MAX_MESH_CANDIDATES), rebuilt at the next step;
        False where the size was set or cannot grow enough. No rerun: a particle whose row
        overflowed had its walls searched, which gives the same contacts."""
        rows = self.solver.mesh_rows
        if not self._mesh_candidates_grow or needed > MAX_MESH_CANDIDATES:
            return False
        old = rows.capacity
        new = min(MAX_MESH_CANDIDATES, max(needed, math.ceil(1.5 * old)))
        self._graphs.clear()  # captured with the old rows
        rows.resize(new)
        self.solver.search.invalidate()  # the rows are rebuilt with the neighbour rows
        self.solver.clear_alarm(ALARM_MESH_CANDIDATE_OVERFLOW)
        warnings.warn(f"mesh candidate rows grew from {old} to {new} triangles: a particle had {needed} within "
                      f"the neighbour skin (its walls were searched meanwhile: same contacts). Pass "
                      f"mesh_candidate_capacity={new} to Simulation to start with rows that fit", stacklevel=4)
        return True

    def _check_alarms(self, alarms: np.ndarray | None = None):
        """Raise for the alarms up (``alarms`` as read from the solver; read now if None)."""
        if alarms is None:
            alarms = self.solver.read_alarms()
        unstable, overlap, contact_overflow, neighbor_overflow, face_overflow, candidate_overflow = (
            int(a) for a in alarms)
        capacity = self.contacts_history.capacity
        if candidate_overflow and self._grow_mesh_candidate_rows(candidate_overflow):
            candidate_overflow = 0
        if candidate_overflow:
            rows = self.solver.mesh_rows.capacity
            raise CapacityError(f"a particle had {candidate_overflow} mesh triangles within the neighbour skin "
                                f"(neighbor_skin {self.solver.search.skin / self.model.min_radius:g} R_min) but "
                                f"mesh candidate rows hold {rows}: pass mesh_candidate_capacity >= "
                                f"{candidate_overflow} to Simulation (or a smaller neighbor_skin)")
        if face_overflow:
            from .kernels.mesh import MAX_NEAR_FACES

            raise CapacityError(f"a particle touched more than {MAX_NEAR_FACES} triangles of one mesh wall: "
                                f"the mesh is much finer than the particles; decimate it (for example with "
                                f"trimesh's simplify_quadric_decimation) to triangles no smaller than a particle")
        # a full neighbour row also hides contacts: its count is the one to fix first
        if neighbor_overflow:
            rows = self.solver.search.neighbors.shape[1]
            skin = " (with the skin, rows hold max_neighbors_per_particle plus max(8, half of it))" \
                if self.solver.search.skin > 0.0 else ""
            raise CapacityError(f"a particle had {neighbor_overflow} neighbours but neighbour rows hold {rows}: pass "
                                f"{self._neighbor_setting} >= {neighbor_overflow} to Simulation{skin}")
        if contact_overflow:
            raise CapacityError(f"a particle had {contact_overflow} contacts (particles and planes) but contact rows "
                                f"hold {capacity}: pass max_contacts_per_particle >= {contact_overflow} to Simulation")
        if unstable != NO_PARTICLE or overlap != NO_PARTICLE:
            k = unstable if unstable != NO_PARTICLE else overlap
            what, cause = diagnose(self, k, "unstable" if unstable != NO_PARTICLE else "overlap")
            position = self.positions()[k]
            failed_at = self.time
            message = f"{what} by t = {failed_at:.6g} s. Likely cause: {cause}."
            last_good_time, path = None, None
            last_good = getattr(self, "last_good", None)
            if last_good is not None and last_good.time is not None:
                last_good.restore(self)
                self.solver.search.invalidate()  # positions went back: rows and skin reference with them
                self.solver.reset_alarms()
                last_good_time = last_good.time
                message += f" The simulation was put back to its last good state, t = {last_good_time:.6g} s"
                if self.failure_checkpoint is not None:
                    from .checkpoint import save_checkpoint

                    path = save_checkpoint(self, self.failure_checkpoint)
                    message += f", saved in {path}"
                message += "."
            raise SimulationUnstableError(message, particle=k, position=position, time=failed_at, cause=cause,
                                          last_good_time=last_good_time, checkpoint=path)

    # -- views -------------------------------------------------------------------------------
    def positions(self) -> np.ndarray:
        """x [m], (n, 3) float64 copy (the compensated float32 pair, see ``State.position_residuals``)."""
        return self.state.positions.numpy().astype(np.float64) + self.state.position_residuals.numpy()

    def velocities(self) -> np.ndarray:
        """v [m/s], (n, 3)."""
        return self.state.velocities.numpy().astype(np.float64)

    def angular_velocities(self) -> np.ndarray:
        """omega [rad/s], (n, 3)."""
        return self.state.angular_velocities.numpy().astype(np.float64)

    def orientations(self) -> np.ndarray:
        """q (x, y, z, w), (n, 4)."""
        return self.state.orientations.numpy().astype(np.float64)

    def clump_positions(self) -> np.ndarray:
        """Centres of mass of the clumps [m], (clumps, 3); empty without clumps."""
        return self._clump_view("positions", 3) + self._clump_view("position_residuals", 3)

    def clump_velocities(self) -> np.ndarray:
        """Velocities of the clumps' centres of mass [m/s], (clumps, 3)."""
        return self._clump_view("velocities", 3)

    def clump_angular_velocities(self) -> np.ndarray:
        """Angular velocities of the clumps [rad/s], world frame, (clumps, 3)."""
        return self._clump_view("angular_velocities", 3)

    def clump_orientations(self) -> np.ndarray:
        """Orientations (x, y, z, w) of the clumps' principal axes, (clumps, 4)."""
        return self._clump_view("orientations", 4)

    def clump_active(self) -> np.ndarray:
        """Which clump slots hold a clump now (bool, (clumps,)); a clump factory's reserved
        clumps wait inactive, removed clumps become inactive."""
        if self.model.bodies is None:
            return np.zeros(0, dtype=bool)
        return self.model.bodies.active.numpy() != 0

    def clump_masses(self) -> np.ndarray:
        """Mass of each clump [kg], (clumps,) (a factory sets it when it fills the slot)."""
        if self.model.bodies is None:
            return np.zeros(0)
        return self.model.bodies.host["mass"].copy()

    def _clump_view(self, name: str, width: int) -> np.ndarray:
        if self.state.bodies is None:
            return np.zeros((0, width))
        return getattr(self.state.bodies, name).numpy().astype(np.float64)

    @contextlib.contextmanager
    def reading(self):
        """A scope in which the state is read and not changed (a frame's writers, sensors and
        energy ledger): :meth:`contacts` and :meth:`elastic_energy` then share one evaluation of
        the contacts, made at the first call, and :meth:`read_once` one host copy of each array.
        A step inside the scope starts anew."""
        if self._reads is not None:  # nested: the outer scope's reads hold
            yield self
            return
        self._reads = {}
        try:
            yield self
        finally:
            self._reads = None

    def read_once(self, key: str, read):
        """``read()`` (a host copy of some device array, say), made once per :meth:`reading`
        scope and shared by every caller that asks for ``key`` there (do not change it in place);
        outside a scope, ``read()`` itself. Sensors read positions and velocities so: on a GPU
        each read is a device-to-host copy and a synchronisation."""
        reads = self._reads
        if reads is None:
            return read()
        if key not in reads:
            reads[key] = read()
        return reads[key]

    def _read_contacts(self) -> tuple[ContactReport, dict]:
        """The scope's contact report and digest (one evaluation: see :meth:`reading`)."""
        return self.read_once("contacts", lambda: self.solver.report_and_summarize_contacts(
            self.state, self.contacts_history, 0.0))

    def contacts(self) -> ContactReport:
        """The current contacts, each once, with overlap and forces on the first body."""
        if self._reads is not None:
            return self._read_contacts()[0]
        return self.solver.report_contacts(self.state, self.contacts_history)

    def elastic_energy(self) -> float:
        """Energy [J] held by the contacts' springs now: the sum of each particle's share from the
        contact digest (a few bytes per particle on the device, where a contact report holds a
        record per contact), summed in float64 on the host. Inside :meth:`reading`, the digest
        comes with the scope's contact report."""
        if self._reads is not None:
            digest = self._read_contacts()[1]
        else:
            digest = self.solver.summarize_contacts(self.state, self.contacts_history, 0.0)
        return float(digest["elastic"].sum())

    def energy(self) -> EnergyReport:
        """Kinetic, potential, elastic and dissipated energy [J] (float64 sums on the host)."""
        active = self.model.particle_active.numpy() != 0
        kinetic_t, kinetic_r, potential = mechanical_energy(self.model, self.state)
        lost = self.state.dissipated.numpy()[active].sum(axis=0)
        return EnergyReport(
            kinetic_translational=kinetic_t,
            kinetic_rotational=kinetic_r,
            potential=potential,
            elastic=self.elastic_energy(),
            dissipated_normal=float(lost[0]),
            dissipated_sliding=float(lost[1]),
            dissipated_rolling=float(lost[2]),
        )
