"""The step: a list of physics stages assembled once from what the Model contains."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np
import warp as wp

from .kernels.alarms import ALARM_COUNT, ALARM_MIN_SLOTS, NO_PARTICLE
from .kernels.bodies import gather_sphere_loads, integrate_bodies_kick, integrate_bodies_kick_drift, scatter_bodies_to_spheres
from .kernels.contacts import book_contact_losses, count_row_contacts, make_contact_kernel
from .kernels.insertion import remove_bodies
from .kernels.integrate import add_wall_loads, estimates_at_rest, integrate_kick, make_kick_drift_kernel
from .kernels.mesh import MESH_SLOTS, build_mesh_candidate_rows, evaluate_row_candidates, make_mesh_contact_kernel
from .kernels.neighbors import (MAX_MASKED_PLANES, MAX_QUERY_SPAN, bucket_count, build_plane_masks, clear_cells,
                                flag_moved_particles, insert_cells, make_neighbor_kernel)
from .kernels.types import ContactSummary, LossTerms, PairProperties, pair_properties_of
from .model import ContactHistory, Model, State

HALF_PAIRS_ON_CPU = True
"""On Warp's CPU device, evaluate each particle pair once (``half_pairs`` of
:func:`~warpdem.kernels.contacts.make_contact_kernel`; the contact rows then hold the half
layout). False runs the CPU on the full rows of CUDA (both paths are compared in the tests)."""

MESH_ROWS_ROUNDING = 1.0e-5
"""Mesh candidate rows are kept only with a skin of at least this fraction of the mesh walls'
extent (float32 spacing: 6e-8 of it; see ``MeshCandidateRows.smallest_skin``)."""
DEFAULT_MESH_CANDIDATES = 48
"""Least triangles a mesh candidate row holds by default (more for walls finer than the particles)."""
MAX_MESH_CANDIDATES = 4096
"""Most triangles a mesh candidate row holds (``Simulation``'s ``mesh_candidate_capacity``)."""

PLANE_MASKS = True
"""With a neighbour skin, keep each particle's nearby planes as a bitmask built with the rows, so
that the contact kernel tests only those (``NeighborSearch.plane_mask``); False tests every plane
every step (the same contacts: the tests compare both)."""

LAUNCH_SPAN = True
"""Launch the per-particle kernels over the slots 0 .. span - 1 that hold every slot ever active
(``NeighborSearch.span``), not over all slots: factories fill the lowest free slots first, so the
slots sized for a run's whole feed that are never used cost nothing (on the CPU each empty thread
still unpacks its kernel's arguments: 20 % of the trial scene's step at 1,224 against 2,064
slots). Clump factories fill their reserved clumps, and so those clumps' sphere slots, lowest
first too. False launches over every slot (the tests compare both)."""

KICK_EMPTIES_CELLS = {"cpu": False, "cuda": True}
"""Where the drift fills the neighbour cell list (rows rebuilt every step), whether the second
half kick empties it (its threads share the buckets out) or a memset after the rows does, by
device kind: on the CPU a memset beats one thread's loop over the buckets. Tests run the CUDA
choice on the CPU too."""

ROW_CANDIDATES_FIRST = {"cpu": False, "cuda": True}
"""Where the mesh candidate rows are in use and no wall moves, whether each step first computes
every row entry's candidate, and rule 1 over them, in a launch of its own (``MESH_CANDIDATE_LANES``
threads a particle, :func:`~warpdem.kernels.mesh.evaluate_row_candidates`), so that the mesh
contact kernel only merges the kept entries, by device kind. On CUDA a small scene's mesh stage is
one thread's serial chain per particle, and the row's candidates, rule 1's tests and the walk of
the row were most of it; the CPU runs every thread in turn, so the extra launch only adds its
loop. Tests run the CUDA choice on the CPU too; the contacts are the same."""

MESH_BESIDE_PAIRS = {"cpu": True, "cuda": True}
"""Whether, in a scene of mesh walls and no clumps, the mesh contacts write their forces, torques
and loss terms to rows of their own (the mesh kernel built ``apart``), which the second half kick
adds to the particle contacts', so that the mesh stage (row candidates, mesh contact kernel) runs on
a CUDA stream of its own beside the particle contacts: a small scene's step then waits for the
longer of the two, not their sum (a CUDA graph holds the fork). By device kind; on the CPU the
rows of their own let the mesh stage run on a second host thread (``CPU_MESH_LANE``). On an H200
the trial transfer's graph step went from 84.1 to 68.1 us at 400 particles and from 93.5 to 70.4 us
at 1,050 (benchmarks/RESULTS.md, 2026-12-24), and the CUDA test of both ways passes. The forces are
the same to the bit (one sum either way); the loss terms of a particle with several mesh contacts
are summed in another order. Tests run the CUDA choice on the CPU too."""

CPU_MESH_LANE = os.environ.get("WARPDEM_CPU_LANES", "1") != "0"
"""On the CPU, with the mesh stage beside the pair contacts (``MESH_BESIDE_PAIRS``) and at least
two cores, whether the step runs on two host threads: a second thread runs the mesh contact kernel
over the lower ``CPU_MESH_LANE_SHARE`` of the slots while the main thread runs the particle
contacts, then the mesh kernel over the rest (Warp's CPU backend runs a launch on one thread; the
lanes write disjoint rows, and alarms of their own). The results are the same to the bit as on one
thread (``Simulation`` steps so from ``CPU_MESH_LANE_MIN_SPAN`` slots up; below, the graph of
``GRAPH_STEPS`` steps costs less than the threads' hand-over each step). The environment's
``WARPDEM_CPU_LANES=0`` turns it off: a study's CPU workers, one a core, have no core to spare."""

CPU_MESH_LANE_SHARE = 0.7
"""Share of the launch span whose mesh contacts the second host thread evaluates (the main thread
has the particle contacts as well: the trial scene's pair stage takes about a third of its mesh
stage on the CPU)."""

CPU_MESH_LANE_MIN_SPAN = 384
"""Launch span [slots] from which ``Simulation`` steps on two host threads (``CPU_MESH_LANE``)."""

CPU_REBUILD_LANE_SHARE = 0.85
"""Share of the launch span whose mesh candidate rows the second host thread builds in a rebuild
of the rows on two threads (``CPU_MESH_LANE``, :meth:`Solver.lane_stages`): the main thread lists
the neighbour rows as well, which the trial scene's rebuild spends about 0.7 of its candidate rows'
time on (360 against 490 us at 800 particles, eager, on this project's CPU)."""

DRIFT_COUNTS_SHARES = True
"""With rolling friction on full contact rows (CUDA; the CPU with CUDA's choices), whether each
step's kick-drift launch copies the contact counts of the last step into the rolling caps' shares
(``make_kick_drift_kernel``'s ``shares``), instead of a launch of its own before the contact
kernel (:func:`~warpdem.kernels.contacts.count_row_contacts`): the same counts, one launch fewer a
step. False keeps the launch (the tests compare both)."""

MESH_CANDIDATE_LANES = 16
"""Threads a particle of :func:`~warpdem.kernels.mesh.evaluate_row_candidates` (each takes every
16th entry of the row), a power of two up to 32 (a particle's threads are one group of a warp,
which waits for itself between the rules): the trial scene's rows hold at most 10 triangles (12
before the rows' distance test, d7f237b)."""

PARTICLE_BLOCK_DIM = 128
"""Threads per block of the per-particle launches other than the mesh kernel's (benchmarks may set
it). 128, not Warp's default of 256: the contact kernel with EPSD rolling and the ledger takes 156
registers a thread, so an SM holds one block of 256 threads (8 warps) but three of 128 (12 warps).
On an H200 the 1M dense block's step went from 1,127 to 918 us (benchmarks/RESULTS.md); the
kernels with fewer registers, and the trial scene, are the same either way."""

UNROLL_PLANES = {"cpu": True, "cuda": False}
"""Whether the contact kernel unrolls its plane loop, by device kind (``unroll_planes`` of
:func:`~warpdem.kernels.contacts.make_contact_kernel`): 9 % of the CPU contact stage of a dense
block in a box; on CUDA the unrolled copies cost registers (255 and 160 B of spills against 222
and none, with the EPSD law and the ledger; NVRTC for sm_90: benchmarks/cuda_resources.py)."""

FUSE_KICKS = True
"""Whether :meth:`Solver.steps` gives each step's second half kick in the next step's kick-drift
launch where it can (:attr:`Solver.kicks_fuse`); benchmarks switch it off to time the gain."""

SCREEN_PARTNERS = {"cpu": "never", "cuda": "rolling"}
"""Where the contact kernel screens each neighbour with its float32 centre before loading its
position residual and records (``screen_partners`` of
:func:`~warpdem.kernels.contacts.make_contact_kernel`), by device kind: ``"always"``,
``"rolling"`` (with rolling friction compiled in) or ``"never"``. On an H100, 1M dense block: the
constant law 525.3 -> 509.0 us a step, EPSD 791.0 -> 762.6, EPSD with the ledger 884.2 -> 859.9,
but bare 493.8 -> 504.2 (benchmarks/RESULTS.md, 2026-12-24); the CPU's noise hid any difference.
Benchmarks set it."""

QUAD_ROWS = True
"""Whether the contact kernels read the neighbour rows four entries at a time where their columns
are a multiple of 4, as the defaults' 8 and 16 are (``quad_rows`` of
:func:`~warpdem.kernels.contacts.make_contact_kernel`; :attr:`NeighborSearch.neighbor_quads`). On an
H200, 1M dense block: 0.9 % off bare, 1.5 % off the constant law, 2.4 % off the defaults
(benchmarks/RESULTS.md, 2026-12-24). Benchmarks switch it off to time it."""

ONE_RADIUS_ARGUMENT = True
"""Whether a scene whose particle slots all have one radius passes it to the contact kernels as an
argument (:func:`one_particle_radius`) instead of their loading each partner's; benchmarks switch
it off to time it."""

ONE_KIND_ARGUMENTS = True
"""Whether a scene of one kind of particle (one radius and one material in every slot, factories'
included; no clumps) passes its mass and inverse inertia to the contact kernels as arguments
(:func:`one_particle_kind`). On an H200, 1M dense block: 0.8-1.5 % off bare and the constant law,
1.5-2.4 % off the defaults (benchmarks/RESULTS.md, 2026-12-24). Benchmarks switch it off to time
it."""

CONTACT_CUDA_OPTIONS: dict = {}
"""CUDA code generation options of the stepping contact kernel (``cuda_options`` of
:func:`~warpdem.kernels.contacts.make_contact_kernel`: a register cap, shared-memory spills);
empty: the compiler's choice. Benchmarks set it (``--max-registers``, ``--smem-spilling``)."""


def make_cuda_choices_on_the_cpu() -> None:
    """Make the CPU take CUDA's per-device choices: full contact rows (no half pairs), the plane
    loop at run time, the kick emptying the cell list. CUDA's code paths then run where no GPU is
    (``.ci/run`` runs the tests so too); results differ from the CPU's own choices only in float
    rounding. Applied at import where the environment sets ``WARPDEM_CUDA_CHOICES=1``, so that
    subprocesses (the CLI, a sweep's workers) follow."""
    global HALF_PAIRS_ON_CPU
    HALF_PAIRS_ON_CPU = False
    for choice in (UNROLL_PLANES, KICK_EMPTIES_CELLS, ROW_CANDIDATES_FIRST, MESH_BESIDE_PAIRS, SCREEN_PARTNERS):
        choice["cpu"] = choice["cuda"]


def quads_of(rows: wp.array) -> wp.array | None:
    """A view of int32 rows (n, columns) as ``wp.vec4i`` (n, columns / 4), None where the columns
    are not a multiple of 4 (no copy: the view reads the rows as they are rebuilt)."""
    n, columns = rows.shape
    if columns % 4:
        return None
    return rows.reshape((n, columns // 4, 4)).view(wp.vec4i)


def host_cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def slot_range(slots: tuple[int, int] | None, span: int) -> tuple[int, int]:
    """(first, end) of a per-particle launch: ``slots``, or every slot of the launch span."""
    return (0, span) if slots is None else slots


def one_particle_radius(model: Model) -> float | None:
    """The radius [m] (float32) of every particle slot, where they all have one (placed spheres and
    factories' slots: a factory's slots span its size range) and there are no clumps; else None."""
    if model.bodies is not None:
        return None
    radii = np.unique(np.asarray(model.host["radius"], dtype=np.float32))
    return float(radii[0]) if len(radii) == 1 else None


def one_particle_kind(model: Model) -> tuple[float, float] | None:
    """(m [kg], 1/I [1/(kg m^2)]) (float32) of every particle slot, where they all have one (no
    clumps); else None. A factory's slots hold the values of the size it inserts (its size range's
    largest in the first), and an insertion writes the values the scene computed for a placed sphere
    of that radius and material (:meth:`warpdem.factory.FactoryRunner._insert_spheres`), so they stay
    one."""
    if model.bodies is not None:
        return None
    mass = np.unique(np.float32(model.particle_mass.numpy()))
    inv_inertia = np.unique(np.float32(model.particle_inv_inertia.numpy()))
    return (float(mass[0]), float(inv_inertia[0])) if len(mass) == 1 and len(inv_inertia) == 1 else None


def one_particle_material(model: Model) -> PairProperties | None:
    """The pair constants of a particle with another of the same material, where every particle
    slot (placed, or a factory's to fill) has that one material; None where there are several."""
    materials = np.unique(np.asarray(model.host["material"]))
    if len(materials) != 1:
        return None
    mat = int(materials[0])
    return pair_properties_of(model.pair_properties_host[mat][mat])


def lane_split(share: float, span: int) -> int:
    """The first slot of the main host thread's part of a launch over ``span`` slots, the second
    thread taking the lower ``share`` of them (``CPU_MESH_LANE_SHARE``, ``CPU_REBUILD_LANE_SHARE``)."""
    return min(span, max(0, int(round(share * span))))


class LaneStages(NamedTuple):
    """One step on two host threads (:meth:`Solver.lane_stages`), each stage a callable to capture
    in a graph of its own. ``start`` (kick, drift, the rebuild test), then where ``rebuild_main``
    is not None and the rebuild flag is set, ``rebuild_main`` and ``rebuild_second`` at once (the
    rows rebuilt), then ``main`` and ``second`` at once (the contacts), then ``end`` (the kick).
    Without rows kept for a skin beside the neighbour rows, ``start`` holds the neighbour search
    and the rebuild pair is None. ``start_finishing`` (None unless :attr:`Solver.kicks_fuse`):
    ``start`` with the previous step's kick first, for a step that follows one whose ``end`` was
    left out."""

    start: Callable[[], None]
    rebuild_main: Callable[[], None] | None
    rebuild_second: Callable[[], None] | None
    main: Callable[[], None]
    second: Callable[[], None]
    end: Callable[[], None]
    start_finishing: Callable[[], None] | None


def device_kind(device) -> str:
    """The key of the per-device settings above: ``"cuda"`` or ``"cpu"``."""
    return "cuda" if device.is_cuda else "cpu"


MESH_BLOCK_DIM = 64
"""Threads per block of the mesh contact launch. Each thread walks BVHs alone, a long serial chain;
with Warp's default of 256 the ~400 threads of a small scene sit on 2 SMs, with 64 on 7 (at large
counts 64 still fills an SM: 32 blocks of 2 warps)."""


@dataclass
class ContactReport:
    """Contacts at one instant, each listed once (numpy arrays of equal length).

    ``kind`` is "particle" for particle-particle and "plane" for particle-plane contacts;
    ``first`` is a particle index, ``second`` a particle or plane index. Forces act on ``first``.
    """

    kind: np.ndarray
    first: np.ndarray
    second: np.ndarray
    overlap: np.ndarray
    """delta [m]."""
    normal_force: np.ndarray
    """(n, 3) [N]."""
    tangential_force: np.ndarray
    """(n, 3) [N]."""
    elastic_energy: np.ndarray
    """Energy held by the contact's springs [J]."""

    def __len__(self) -> int:
        return len(self.kind)


class NeighborSearch:
    """Hashed cell list (cell = ``cell_size`` [m]) and per-particle neighbour rows.

    Rows hold every pair closer than r_i + r_j + ``skin`` [m], each row ascending in partner
    index. With skin = 0 they are rebuilt every step. With a skin they are rebuilt only when
    some particle has moved more than half the skin since the last build (checked on the device,
    by the drift kernel where it can: ``drift_checks_displacement``), which keeps every contact
    in the rows in between; the rebuild is a conditional node when the step runs in a graph.
    All storage is allocated here, so a rebuild allocates nothing (see
    :mod:`warpdem.kernels.neighbors`).
    """

    def __init__(self, model: Model, *, cell_size: float, capacity: int, skin: float = 0.0):
        self.model = model
        self.cell_size = float(cell_size)
        self.skin = float(skin)
        n = model.particle_count
        device = model.device
        span = 2.0 * (2.0 * model.max_radius + self.skin) * 1.0001 / self.cell_size + 2.0
        if span > MAX_QUERY_SPAN:
            raise ValueError(f"grid cell {self.cell_size:.3g} m is too small for particles up to {model.max_radius:.3g} m: "
                             f"a query would span {span:.0f} cells along an axis (at most {MAX_QUERY_SPAN}); "
                             f"use a cell of at least {2.0 * (2.0 * model.max_radius + self.skin) / (MAX_QUERY_SPAN - 2):.3g} m")
        self.cell_head = wp.full(bucket_count(n), -1, dtype=wp.int32, device=device)
        """First particle of each hash bucket's list, int32 (buckets,); all -1 (empty) between builds."""
        self.cell_next = wp.zeros(n, dtype=wp.int32, device=device)
        """Next particle in the same bucket, int32 (particle_count,)."""
        self.neighbors = wp.full((n, capacity), -1, dtype=wp.int32, device=device)
        """Each slot's neighbours, ascending, int32 (particle_count, columns); a row shorter than the
        columns ends at its first -1 (:func:`~warpdem.kernels.neighbors.make_neighbor_kernel`)."""
        self.neighbor_quads = quads_of(self.neighbors)
        """The same rows viewed as four entries an element, ``wp.vec4i`` (particle_count, columns / 4),
        where the columns are a multiple of 4; else None (the contact kernels' ``quad_rows``)."""
        bodies = getattr(model, "bodies", None)
        self.span = n
        """Slots the per-particle launches cover (0 .. span - 1): every slot that has held a particle
        (see :meth:`cover_active`, :meth:`cover_slot` and LAUNCH_SPAN); the others stay untouched."""
        self._spans_slots = LAUNCH_SPAN
        self.cover_active()
        self._sphere_body = bodies.sphere_body if bodies is not None else wp.zeros(0, dtype=wp.int32, device=device)
        self._kernel = make_neighbor_kernel(bodies is not None)
        self.reference_positions = wp.zeros(n if self.skin > 0.0 else 0, dtype=wp.vec3, device=device)
        """Positions at the last build [m] (empty without a skin)."""
        self.rebuild_flag = wp.ones(1, dtype=wp.int32, device=device)
        self._rebuilds = wp.zeros(1, dtype=wp.int32, device=device)
        self.drift_checks_displacement = self.skin > 0.0 and bodies is None
        """The kick-drift kernel sets ``rebuild_flag`` (clump spheres move after it: then a kernel of its own)."""
        self.drift_inserts = self.skin <= 0.0 and bodies is None
        """In ``Solver.step`` the kick-drift kernel fills the cell list and the kick empties it (rows
        rebuilt every step, no clump spheres placed after the drift): the rows are one launch."""
        self.rebuild_stages: list = []
        """Callables ``(state, alarms)`` that each rebuild launches first, in its conditional node:
        other per-particle rows kept for the skin (the plane masks below, the Solver's mesh
        candidate rows)."""
        masked = self.skin > 0.0 and PLANE_MASKS and 0 < model.plane_count <= MAX_MASKED_PLANES
        self.plane_mask = wp.zeros(n if masked else 0, dtype=wp.int32, device=device)
        """With a skin and at most MAX_MASKED_PLANES planes: each particle's planes within r + skin
        at the last rebuild, one bit a plane (:func:`~warpdem.kernels.neighbors.build_plane_masks`);
        the contact kernel tests only those. Empty otherwise (every plane tested)."""
        if masked:
            self.rebuild_stages.append(self._build_plane_masks)

    def cover_active(self):
        """Set :attr:`span` to cover the slots active now (host read; at the start and after a restore)."""
        if not self._spans_slots:
            self.span = self.model.particle_count
            return
        active = np.nonzero(self.model.particle_active.numpy())[0]
        self.span = self._rounded(int(active[-1]) + 1 if active.size else 1)

    def cover_slot(self, slot: int) -> bool:
        """Widen :attr:`span` to cover ``slot`` (a factory filled it); True if it grew (captured
        step graphs then launch too few threads: capture them again)."""
        if slot < self.span:
            return False
        self.span = self._rounded(slot + 1)
        return True

    def _rounded(self, needed: int) -> int:
        """``needed`` slots rounded up to a sixteenth of the slots (at least 64): a run widens the
        span, and captures its step graphs again, at most 16 times."""
        n = self.model.particle_count
        step = max(64, -(-n // 16))
        return min(n, -(-needed // step) * step)

    def _build_plane_masks(self, state: State, alarms: wp.array):
        m = self.model
        wp.launch(build_plane_masks, dim=self.span, device=m.device, block_dim=PARTICLE_BLOCK_DIM, inputs=[
            state.positions, state.position_residuals, m.particle_radius, m.particle_active, m.plane_point,
            m.plane_point_residuals, m.plane_normal, self.skin, self.plane_mask])

    @property
    def max_displacement_squared(self) -> float:
        """(skin / 2)^2 [m^2]: a rebuild is due when a particle moved farther since the last one."""
        return (0.5 * self.skin) ** 2

    def invalidate(self):
        """Force a rebuild at the next update (after particles were inserted or moved by hand)."""
        self.rebuild_flag.fill_(1)

    def row_counts(self) -> np.ndarray:
        """Each slot's neighbour count (host, int64): the entries before its row's first -1."""
        rows = self.neighbors.numpy()
        ended = rows < 0
        return np.where(ended.any(axis=1), ended.argmax(axis=1), rows.shape[1]).astype(np.int64)

    def resize(self, capacity: int):
        """Rows of ``capacity`` columns (empty: rebuilt at the next update)."""
        if capacity != self.neighbors.shape[1]:
            n = self.model.particle_count
            self.neighbors = self.neighbor_quads = None  # freed before the new rows are allocated
            self.neighbors = wp.full((n, capacity), -1, dtype=wp.int32, device=self.model.device)
            self.neighbor_quads = quads_of(self.neighbors)
        self.invalidate()

    def update(self, state: State, alarms: wp.array):
        """Rebuild the rows if due (always without a skin); no host synchronisation."""
        if self.skin <= 0.0:
            self.rebuild(state, alarms)
            return
        self.flag_moves(state)
        wp.capture_if(self.rebuild_flag, on_true=self.rebuild, state=state, alarms=alarms)

    def flag_moves(self, state: State):
        """With a skin, where the drift does not: set ``rebuild_flag`` if a particle moved more than
        half the skin since the last build (one launch; nothing where the drift checks)."""
        m = self.model
        if self.skin > 0.0 and not self.drift_checks_displacement:
            wp.launch(flag_moved_particles, dim=self.span, device=m.device, block_dim=PARTICLE_BLOCK_DIM,
                      inputs=[state.positions, self.reference_positions, m.particle_active,
                              self.max_displacement_squared, self.rebuild_flag])

    def rebuild(self, state: State, alarms: wp.array, *, stages: list | None = None):
        """Run the ``rebuild_stages`` (or ``stages`` in their place), then :meth:`rebuild_rows`."""
        for stage in self.rebuild_stages if stages is None else stages:
            stage(state, alarms)
        self.rebuild_rows(state, alarms)

    def rebuild_rows(self, state: State, alarms: wp.array):
        """Insert the active particles, list the neighbours, empty the buckets (three launches or,
        on the CPU, two and a memset); with a skin, the positions become the reference ones and
        ``rebuild_flag`` is cleared."""
        m = self.model
        wp.launch(insert_cells, dim=self.span, device=m.device, block_dim=PARTICLE_BLOCK_DIM, inputs=[
            state.positions, m.particle_active, 1.0 / self.cell_size, self.cell_head, self.cell_next,
            self.reference_positions, self.rebuild_flag])
        self.list_inserted(state, alarms)
        self.clear()

    def list_inserted(self, state: State, alarms: wp.array):
        """The rows from the particles in the cell list (inserted by ``rebuild`` or by the drift)."""
        m = self.model
        wp.launch(self._kernel, dim=self.span, device=m.device, block_dim=PARTICLE_BLOCK_DIM, inputs=[
            state.positions, m.particle_radius, m.particle_active, self._sphere_body, self.cell_head, self.cell_next,
            1.0 / self.cell_size, m.max_radius, self.skin, self.neighbors, self._rebuilds, alarms])

    def clear(self):
        """Empty every bucket."""
        if self.model.device.is_cuda:  # a kernel node: sure to be allowed in a conditional graph node
            wp.launch(clear_cells, dim=self.cell_head.shape[0], device=self.model.device, inputs=[self.cell_head])
        else:  # a memset beats a one-thread loop over the buckets
            self.cell_head.fill_(-1)

    @property
    def rebuild_count(self) -> int:
        """How many times the rows were rebuilt (counted on the device, graphs included)."""
        return int(self._rebuilds.numpy()[0])


class MeshCandidateRows:
    """Per-particle rows of candidate triangles of the static mesh walls, kept with the neighbour
    rows of a skin.

    Each row holds the triangles whose box overlaps the particle's box enlarged by ``skin`` [m]
    (the neighbour skin) and which lie within max(r, skin) + skin of its centre, ascending in
    face number (so wall by wall). The rows are built by
    :meth:`build`, a stage of the neighbour search's rebuild (so in its conditional graph node:
    exactly when the neighbour rows are rebuilt, which ``NeighborSearch.invalidate`` forces at the
    start, after a restore and after an insertion), and read by the mesh contact kernel, which then
    walks no static wall's BVH while the particle is within half the skin of the rebuild's
    positions (``search.reference_positions``). Rows are derived state: checkpoints do not hold
    them. See :func:`warpdem.kernels.mesh.build_mesh_candidate_rows`.
    """

    def __init__(self, model: Model, search: NeighborSearch, *, capacity: int):
        self.model = model
        self.search = search
        self.skin = search.skin
        n = model.particle_count
        self.faces = wp.zeros((n, capacity), dtype=wp.int32, device=model.device)
        """Global face numbers of each row, int32 (particle_count, capacity)."""
        self.count = wp.full(n, -1, dtype=wp.int32, device=model.device)
        """Entries of each row, int32 (particle_count,); -1: no row (never built, empty slot, or
        overflowed), the contact kernel walks the BVHs for that particle."""
        self.evaluated_first = not model.meshes.moving and ROW_CANDIDATES_FIRST[device_kind(model.device)]
        """Each step computes every entry's candidate first, a launch of its own (:meth:`evaluate`,
        ``ROW_CANDIDATES_FIRST``), and the mesh contact kernel reads them (no wall moves)."""
        if self.evaluated_first and (MESH_CANDIDATE_LANES not in (1, 2, 4, 8, 16, 32) or MESH_BLOCK_DIM % 32):
            raise ValueError(f"MESH_CANDIDATE_LANES is {MESH_CANDIDATE_LANES} and MESH_BLOCK_DIM {MESH_BLOCK_DIM}: "
                             "the lanes must be a power of two from 1 to 32, the block a multiple of 32 threads")
        self._allocate_candidates()
        self._kernel = build_mesh_candidate_rows
        search.rebuild_stages.append(self.build)

    @property
    def capacity(self) -> int:
        return self.faces.shape[1]

    def resize(self, capacity: int):
        """Rows of ``capacity`` triangles, empty until the next rebuild (graphs captured before
        hold the old array: capture them again)."""
        self.faces = wp.zeros((self.model.particle_count, capacity), dtype=wp.int32, device=self.model.device)
        self._allocate_candidates()
        self.count.fill_(-1)

    def _allocate_candidates(self):
        """The arrays :meth:`evaluate` writes, shaped as :attr:`faces` (empty without ``evaluated_first``):
        each entry's feature (int8, -1: no contact), gap [m], contact point [m] and normal, and the
        entries rule 1 keeps (int16 each, and their count): 31 B a row entry, 1.5 KB a slot at the
        default 48 entries (mesh scenes only)."""
        shape = self.faces.shape if self.evaluated_first else (0, 0)
        device = self.model.device
        self.candidate_feature = wp.zeros(shape, dtype=wp.int8, device=device)
        self.candidate_gap = wp.zeros(shape, dtype=float, device=device)
        self.candidate_point = wp.zeros(shape, dtype=wp.vec3, device=device)
        self.candidate_normal = wp.zeros(shape, dtype=wp.vec3, device=device)
        self.kept_entries = wp.zeros(shape, dtype=wp.int16, device=device)
        self.kept_count = wp.zeros(shape[0], dtype=wp.int32, device=device)

    def evaluate(self, state: State, contacts: ContactHistory, dt: float, alarms: wp.array, *,
                 slots: tuple[int, int] | None = None):
        """Each row entry's candidate at ``state``, and whether rule 1 keeps it (one launch,
        ``MESH_CANDIDATE_LANES`` threads a particle; with :attr:`evaluated_first` only), just
        before the mesh contact kernel reads them; ``alarms`` gets the face-overflow alarm.
        ``slots`` (first, end): only those slots' rows (default: the launch span)."""
        m = self.model
        w = m.meshes
        first, end = slot_range(slots, self.search.span)
        if end <= first:
            return
        wp.launch(evaluate_row_candidates, dim=(end - first, MESH_CANDIDATE_LANES), device=m.device,
                  block_dim=MESH_BLOCK_DIM, inputs=[
            state.positions, state.position_residuals, state.velocities, m.particle_radius, m.particle_active,
            w.corners, w.face_wall, w.face_offset, w.origin, w.origin_residuals, self.faces, self.count,
            contacts.mesh_normal, contacts.mesh_overlap, contacts.mesh_count, dt, MESH_CANDIDATE_LANES,
            self.candidate_feature, self.candidate_gap, self.candidate_point, self.candidate_normal,
            self.kept_entries, self.kept_count, alarms, first])

    def build(self, state: State, alarms: wp.array, *, slots: tuple[int, int] | None = None):
        """Rebuild every row from the current positions (one launch, no host synchronisation);
        ``slots`` (first, end): only those slots' rows (the CPU's rebuild on two host threads)."""
        m = self.model
        w = m.meshes
        first, end = slot_range(slots, self.search.span)
        if end <= first:
            return
        wp.launch(self._kernel, dim=end - first, device=m.device, block_dim=MESH_BLOCK_DIM, inputs=[
            state.positions, m.particle_radius, m.particle_active, self.skin, w.ids, w.corners, w.face_offset,
            w.lower, w.upper, w.origin, w.linear_velocity, w.angular_velocity, self.faces, self.count, alarms, first])

    def kernel_args(self) -> tuple:
        """The mesh contact kernel's row arguments (``cached``)."""
        return (self.faces, self.count, self.search.reference_positions, self.search.max_displacement_squared,
                self.candidate_gap, self.candidate_normal, self.kept_entries, self.kept_count)

    @staticmethod
    def smallest_skin(model: Model) -> float:
        """The smallest skin [m] with which rows are kept: half of it must dwarf the float32
        rounding of a centre's position in a wall's frame (``MESH_ROWS_ROUNDING`` of the walls'
        extent in their frames plus the largest radius)."""
        host = model.meshes.host
        extent = float(np.max(np.abs(np.concatenate([host["lower"] - host["origin"], host["upper"] - host["origin"]]))))
        return MESH_ROWS_ROUNDING * (extent + model.max_radius)

    @staticmethod
    def default_capacity(model: Model, skin: float) -> int:
        """Triangles a row holds by default: those of edge h (the walls' median) near a box of side
        2 (r_max + skin) [m] on a surface, about 2 (2 (r_max + skin) / h + 1)^2, twice that for
        curved and crowded places; within DEFAULT_MESH_CANDIDATES ... MAX_MESH_CANDIDATES."""
        walls = model.meshes
        corners = walls.corners.numpy().reshape(-1, 3, 3)
        h = float(np.median(np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2)))
        estimate = 4.0 * (2.0 * (model.max_radius + skin) / max(h, 1e-30) + 1.0) ** 2
        return int(min(MAX_MESH_CANDIDATES, max(DEFAULT_MESH_CANDIDATES, math.ceil(estimate))))


class Solver:
    """Velocity-Verlet DEM step for the contact model and features of ``model``.

    ``step`` reads as its stages: kick and drift, neighbour search, contact forces, kick.
    Contact kernels are specialised (``wp.static``) on the model's features, so an effect the
    scene lacks is not compiled in.
    """

    def __init__(self, model: Model, *, cell_size: float, capacity: int, overlap_limit: float,
                 speed_limit: float, track_energy: bool = True, neighbor_skin: float = 0.0,
                 neighbor_capacity: int | None = None, mesh_candidate_capacity: int = 0,
                 sphere_orientations: bool = True):
        self.model = model
        self.sphere_orientations = bool(sphere_orientations)
        """The kick-drift integrates lone spheres' orientations (``Simulation(sphere_orientations=)``)."""
        self.overlap_limit = float(overlap_limit)
        self.speed_limit = float(speed_limit)
        self.track_energy = track_energy
        self.search = NeighborSearch(model, cell_size=cell_size, capacity=neighbor_capacity or capacity,
                                     skin=neighbor_skin)
        self.alarms = wp.zeros(ALARM_COUNT, dtype=wp.int32, device=model.device)
        self.lane_alarms = wp.zeros(0, dtype=wp.int32, device=model.device)
        """The second host thread's alarms (with :attr:`mesh_lane`; the CPU's atomics are plain
        read-modify-writes), read with :attr:`alarms` by :meth:`read_alarms`."""
        self.reset_alarms()
        f = model.features
        law = model.contact_model.normal_law
        rolling_model = getattr(model.contact_model, "rolling_model", "constant")
        self.books_in_contact_kernel = track_energy and not f.meshes and model.bodies is None
        """The particle contact kernel sees every force and the kick alone moves the spheres (no mesh
        walls, no clumps): it books the step's losses itself, with the velocities the kick will give
        (no loss-term array, no booking launch)."""
        self.books_in_kick = track_energy and not self.books_in_contact_kernel and model.bodies is None
        """Else, without clumps (whose spheres get their velocities from the bodies' kick after the
        spheres' kick), the second half kick books the losses with the velocities it gives (no
        booking launch)."""
        self.half_pairs = HALF_PAIRS_ON_CPU and not model.device.is_cuda
        """Each particle pair evaluated once, the reaction added by the same thread (the CPU, whose
        launches run their threads in order): the contact rows hold only partners above the row's
        particle, then the planes (see :mod:`warpdem.kernels.contacts`)."""
        self.shares_in_records = f.rolling_friction and not self.half_pairs
        """With rolling friction on full contact rows: the rolling caps' shares are the fourth
        component of :attr:`angular_velocity_estimates` (a partner's share read with its angular
        estimate, no array of their own); the CPU's half rows keep :attr:`share_count`."""
        self._particle_pair = one_particle_material(model)
        """The pair constants of the one material every particle slot has (None: several
        materials): the contact kernels take them as an argument instead of reading the pair table."""
        self._particle_pair_argument = self._particle_pair if self._particle_pair is not None else PairProperties()
        self._particle_radius = one_particle_radius(model) if ONE_RADIUS_ARGUMENT else None
        """The one radius [m] of every particle slot (None: several, or clumps): the contact kernels
        take it as an argument instead of loading each partner's."""
        self._particle_kind = None
        """(m [kg], 1/I [1/(kg m^2)]) of every particle, where there is one kind (one radius and one
        material in every slot, factories' included; no clumps): the contact kernels take them as
        arguments."""
        if ONE_KIND_ARGUMENTS and self._particle_radius is not None and self._particle_pair is not None:
            self._particle_kind = one_particle_kind(model)
        self._build_contact_kernels(capacity)
        self._gravity = wp.vec3(*model.gravity)
        n = model.particle_count
        self.velocity_estimates = wp.zeros(n, dtype=wp.vec4, device=model.device)
        """The kick-drift's end-of-step velocity estimates, each with its mass beside it (estimate
        records, :func:`~warpdem.kernels.integrate.estimate_record`): (v_est [m/s], m [kg])."""
        self.angular_velocity_estimates = wp.zeros(n, dtype=wp.vec4, device=model.device)
        """(omega_est [rad/s], 1/I [1/(kg m^2)]), or with :attr:`shares_in_records` (omega_est, the
        rolling caps' share), as :attr:`velocity_estimates`."""
        clumps = model.bodies.count if model.bodies is not None else 0
        self._clump_velocity_estimates = wp.zeros(clumps, dtype=wp.vec3, device=model.device)
        self._clump_angular_velocity_estimates = wp.zeros(clumps, dtype=wp.vec3, device=model.device)
        # what each particle's contacts did this step, booked as losses after the second kick (with
        # half pairs also where the contact kernel books: the reactions' terms wait there)
        self._losses = wp.zeros(n if track_energy and (self.half_pairs or not self.books_in_contact_kernel) else 0,
                                dtype=LossTerms, device=model.device)
        self._lower_contacts = wp.zeros(n if self.half_pairs else 0, dtype=wp.int32, device=model.device)
        """Half pairs: each particle's contacts with lower partners, counted by the contact kernel
        (the overflow alarm checks the columns the full layout needs)."""
        self.share_count = wp.zeros(n if f.rolling_friction and not self.shares_in_records else 0, dtype=wp.int32,
                                    device=model.device)
        """With rolling friction on the CPU's half rows: each particle's contacts (particles and
        planes) of the last step, counted from the contact rows before each step's contact kernel
        (:func:`~warpdem.kernels.contacts.count_row_contacts`). A body's one-step rolling cap is
        shared among them (at least one), so several capped torques together do not reverse its
        spin. Empty on full rows (:attr:`shares_in_records`)."""
        self._no_losses = wp.zeros(0, dtype=LossTerms, device=model.device)
        self._empty_vec3d = wp.zeros(0, dtype=wp.vec3d, device=model.device)
        self._empty_float2 = wp.zeros((0, 0), dtype=float, device=model.device)
        self._empty_vec2 = wp.zeros((0, 0), dtype=wp.vec3, device=model.device)
        self._empty_vec = wp.zeros(0, dtype=wp.vec3, device=model.device)
        self._empty_vec4 = wp.zeros(0, dtype=wp.vec4, device=model.device)
        self._empty_int = wp.zeros(0, dtype=wp.int32, device=model.device)  # also: no plane masks (every plane)
        self._empty_time = wp.zeros(0, dtype=wp.float64, device=model.device)
        self._no_summary = self._contact_summary(0, 0.0)
        self._no_candidate_rows = (wp.zeros((0, 0), dtype=wp.int32, device=model.device), self._empty_int,
                                   self._empty_vec, 0.0, self._empty_float2, self._empty_vec2,
                                   wp.zeros((0, 0), dtype=wp.int16, device=model.device), self._empty_int)
        self.drift_counts_shares = DRIFT_COUNTS_SHARES and self.shares_in_records
        """The kick-drift copies the shares (``DRIFT_COUNTS_SHARES``) where :meth:`steps` passes it
        the contact rows (and tells the contact launch so); the contact launch counts them otherwise."""
        self._kick_drift_kernel = make_kick_drift_kernel(f.removal, shares=self.drift_counts_shares,
                                                         orientations=self.sphere_orientations)
        self.kick_empties_cells = KICK_EMPTIES_CELLS[device_kind(model.device)]
        """Where the drift fills the cell list: the kick empties it, else a memset after the rows
        (``KICK_EMPTIES_CELLS``)."""
        self.kicks_fuse = FUSE_KICKS and model.bodies is None and not (
            self.search.drift_inserts and self.kick_empties_cells)
        """In :meth:`steps` the kick-drift of each step after the first also gives the previous
        step's second half kick (one launch a step fewer): no clumps (their spheres' velocities
        come from the bodies' kick, after the spheres'), and no kick emptying the cell list that
        the same step's drift fills (``FUSE_KICKS``)."""
        self._finishing_kick_drift_kernel = make_kick_drift_kernel(
            f.removal, True, shares=self.drift_counts_shares,
            orientations=self.sphere_orientations) if self.kicks_fuse else None
        self.mesh_rows = None
        """Mesh candidate rows kept with the neighbour skin (:class:`MeshCandidateRows`), or None:
        no mesh walls, no skin, or ``mesh_candidate_capacity`` 0 (every step walks the BVHs)."""
        if f.meshes and self.search.skin > 0.0 and mesh_candidate_capacity > 0:
            self.mesh_rows = MeshCandidateRows(model, self.search, capacity=mesh_candidate_capacity)
        self.mesh_apart = f.meshes and model.bodies is None and MESH_BESIDE_PAIRS[device_kind(model.device)]
        """The mesh contacts write rows of their own, which the second half kick adds
        (``MESH_BESIDE_PAIRS``): :attr:`wall_forces`, :attr:`wall_torques`, :attr:`wall_losses`."""
        rows = n if self.mesh_apart else 0
        self.wall_forces = wp.zeros(rows, dtype=wp.vec3, device=model.device)
        """With :attr:`mesh_apart`: each particle's mesh contact force this step [N] (else empty)."""
        self.wall_torques = wp.zeros(rows, dtype=wp.vec3, device=model.device)
        """With :attr:`mesh_apart`: their torque about the centre [N m] (else empty)."""
        self.wall_losses = wp.zeros(rows if track_energy else 0, dtype=LossTerms, device=model.device)
        """With :attr:`mesh_apart` and energy tracking: their loss terms (else empty)."""
        self._mesh_stream = wp.Stream(model.device) if self.mesh_apart and model.device.is_cuda else None
        """The CUDA stream of the mesh stage, beside the particle contacts (with :attr:`mesh_apart`)."""
        self.mesh_lane = (self.mesh_apart and not model.device.is_cuda and CPU_MESH_LANE and host_cores() >= 2
                          and not (self.mesh_rows is not None and self.mesh_rows.evaluated_first))
        """On the CPU, with :attr:`mesh_apart`: the step can run on two host threads
        (:meth:`lane_stages`, ``CPU_MESH_LANE``)."""
        if self.mesh_lane:
            self.lane_alarms = wp.zeros(ALARM_COUNT, dtype=wp.int32, device=model.device)
            self.reset_alarms()
        if f.meshes:
            walls = model.meshes
            self._mesh_kernel = make_mesh_contact_kernel(
                law, rolling=f.rolling_friction, moving=walls.moving, belts=walls.belts,
                track_energy=track_energy, report=False, rolling_model=rolling_model,
                cached=self.mesh_rows is not None,
                evaluated=self.mesh_rows is not None and self.mesh_rows.evaluated_first, apart=self.mesh_apart)
            self._mesh_report_kernel = make_mesh_contact_kernel(
                law, rolling=f.rolling_friction, moving=walls.moving, belts=walls.belts,
                track_energy=False, report=True, rolling_model=rolling_model)

    def _build_contact_kernels(self, capacity: int):
        """The stepping and report kernels for contact rows of ``capacity`` columns (a compile-time
        size: the thread-local copy of a row)."""
        m, f = self.model, self.model.features
        law = m.contact_model.normal_law
        rolling_model = getattr(m.contact_model, "rolling_model", "constant")
        kind = device_kind(m.device)
        unroll_planes = UNROLL_PLANES[kind]
        screen = SCREEN_PARTNERS[kind]
        if screen not in ("always", "rolling", "never"):
            raise ValueError(f"SCREEN_PARTNERS[{kind!r}] must be 'always', 'rolling' or 'never', got {screen!r}")
        pair_loop = dict(screen_partners=screen == "always" or (screen == "rolling" and f.rolling_friction),
                         quad_rows=QUAD_ROWS and self.search.neighbor_quads is not None)
        self.pair_loop = pair_loop
        """The pair-loop options the contact kernels are built with (``screen_partners`` and
        ``quad_rows`` of :func:`~warpdem.kernels.contacts.make_contact_kernel`)."""
        self.capacity = int(capacity)
        """Columns of the contact rows the kernels are built for."""
        self._contact_kernel = make_contact_kernel(
            law, rolling=f.rolling_friction, planes=f.planes, track_energy=self.track_energy, report=False,
            rolling_model=rolling_model, capacity=capacity, book_losses=self.books_in_contact_kernel,
            half_pairs=self.half_pairs, plane_count=m.plane_count, unroll_planes=unroll_planes,
            cuda_options=tuple(CONTACT_CUDA_OPTIONS.items()), one_particle_material=self._particle_pair is not None,
            shares_in_records=self.shares_in_records, one_particle_radius=self._particle_radius is not None,
            one_particle_kind=self._particle_kind is not None, **pair_loop)
        self._report_kernel = make_contact_kernel(
            law, rolling=f.rolling_friction, planes=f.planes, track_energy=False, report=True,
            rolling_model=rolling_model, capacity=capacity, half_pairs=self.half_pairs, plane_count=m.plane_count,
            unroll_planes=unroll_planes, one_particle_material=self._particle_pair is not None,
            shares_in_records=self.shares_in_records, one_particle_radius=self._particle_radius is not None,
            one_particle_kind=self._particle_kind is not None, **pair_loop)

    def resize_rows(self, *, capacity: int, neighbor_capacity: int):
        """Kernels for contact rows of ``capacity`` columns and neighbour rows of
        ``neighbor_capacity`` columns (reallocated empty; rebuilt at the next update). Graphs
        captured before hold the old kernels and arrays: capture them again."""
        self.search.resize(neighbor_capacity)
        quads = QUAD_ROWS and self.search.neighbor_quads is not None  # rows of 4k columns: four entries a load
        if capacity != self.capacity or self.pair_loop["quad_rows"] != quads:
            self._build_contact_kernels(capacity)

    # -- stages ------------------------------------------------------------------------------
    def step(self, state: State, contacts: ContactHistory, dt: float):
        """Advance ``state`` and ``contacts`` by ``dt`` [s]. No host synchronisation.

        Where the rows are rebuilt every step (``NeighborSearch.drift_inserts``), the drift fills
        the cell list and the kick empties it (on CUDA; a memset after the rows on the CPU), so
        the neighbour stage is the rows alone.
        """
        self.steps(state, contacts, dt, 1)

    def steps(self, state: State, contacts: ContactHistory, dt: float, count: int):
        """``count`` steps of :meth:`step`, the same to the bit; where :attr:`kicks_fuse`, each
        step's second half kick is given by the next step's kick-drift launch, the last one's by
        a kick of its own (velocities are mid-step between the launches, at the end again as
        :meth:`step` leaves them)."""
        try:
            for k in range(count):
                self.step_start(state, dt, finish_previous=self.kicks_fuse and k > 0, contacts=contacts)
                self.eval_contact_forces(state, contacts, dt, kick_adds_walls=True,
                                         shares_copied=self.drift_counts_shares)
                if not self.kicks_fuse or k == count - 1:
                    self.step_end(state, dt)
        except BaseException:
            if self.search.drift_inserts:  # interrupted between the drift and the kick: the buckets must be empty again
                self.search.clear()
            raise

    def step_start(self, state: State, dt: float, *, rebuild: bool = True, finish_previous: bool = False,
                   contacts: ContactHistory | None = None):
        """The step's stages before the contact forces: kick and drift, the neighbour search.
        ``rebuild`` False (with a skin): the rebuild test only, the rebuild left to the caller
        (:meth:`lane_stages`); ``finish_previous``: the kick-drift first gives the previous step's
        second half kick (:meth:`steps`); ``contacts``: the step's contact rows, whose counts the
        kick-drift copies into the rolling caps' shares where :attr:`drift_counts_shares`."""
        fused = self.search.drift_inserts
        # + device clock, removal, skin check
        self.integrate_kick_drift(state, dt, fill_cells=fused, finish_previous=finish_previous, contacts=contacts)
        self.integrate_clumps_kick_drift(state, dt)
        self.remove_clumps(state, dt)
        if fused:
            self.search.list_inserted(state, self.alarms)
            if not self.kick_empties_cells:
                self.search.clear()
        elif rebuild:
            self.search.update(state, self.alarms)
        else:
            self.search.flag_moves(state)

    def step_end(self, state: State, dt: float):
        """The step's stages after the contact forces: the second half kick, the losses' books."""
        self.integrate_kick(state, dt, empty_cells=self.search.drift_inserts and self.kick_empties_cells,
                            add_walls=self.mesh_apart)
        self.integrate_clumps_kick(state, dt)
        self.book_contact_losses(state, dt)

    def lane_stages(self, state: State, contacts: ContactHistory, dt: float) -> "LaneStages":
        """One step (with :attr:`mesh_lane`) as stages, each to be captured in a graph of its own
        (:class:`LaneStages`). The pairs of lanes run at once, on two host threads: in the step's
        contacts, the second evaluates the mesh contacts of the slots below ``CPU_MESH_LANE_SHARE``
        of the span, the main one the particle contacts, then the mesh contacts of the other slots;
        in a rebuild of the rows (with the mesh candidate rows), the second builds the candidate rows
        of the slots below ``CPU_REBUILD_LANE_SHARE``, the main one the neighbour rows, then the
        other candidate rows. They write disjoint rows (mesh contacts into rows of their own,
        :attr:`mesh_apart`) and alarms of their own, so the step is the same to the bit as
        :meth:`step`."""
        if not self.mesh_lane:
            raise RuntimeError("lane_stages needs mesh_lane (a CPU scene of mesh walls, MESH_BESIDE_PAIRS)")
        search = self.search
        span = search.span
        estimates = (self.velocity_estimates, self.angular_velocity_estimates)
        split = lane_split(CPU_MESH_LANE_SHARE, span)

        def main_lane():
            self.eval_pair_contacts(state, contacts, estimates, dt)
            self.eval_mesh_contacts(state, contacts, estimates, dt, slots=(split, span))

        def second_lane():
            self.eval_mesh_contacts(state, contacts, estimates, dt, slots=(0, split), alarms=self.lane_alarms)

        rebuild_main = rebuild_second = None
        rows = self.mesh_rows
        if rows is not None:  # rows kept for a skin: the rebuild is the caller's, on both lanes
            rows_split = lane_split(CPU_REBUILD_LANE_SHARE, span)
            # the search's own rebuild, with the candidate rows' stage narrowed to the main lane's slots
            stages = [(lambda st, al: rows.build(st, al, slots=(rows_split, span))) if stage == rows.build else stage
                      for stage in search.rebuild_stages]

            def rebuild_main():
                search.rebuild(state, self.alarms, stages=stages)

            def rebuild_second():
                rows.build(state, self.lane_alarms, slots=(0, rows_split))

        start_finishing = None
        if self.kicks_fuse:
            def start_finishing():
                self.step_start(state, dt, rebuild=rows is None, finish_previous=True)

        return LaneStages(lambda: self.step_start(state, dt, rebuild=rows is None), rebuild_main, rebuild_second,
                          main_lane, second_lane, lambda: self.step_end(state, dt), start_finishing)

    def integrate_kick_drift(self, state: State, dt: float, *, fill_cells: bool = False, finish_previous: bool = False,
                             contacts: ContactHistory | None = None):
        """Half kick and drift of every sphere, with what needs the drifted positions folded in
        (one launch): the device clock advances by dt where moving walls read it, free spheres
        that left the domain or entered a sink are removed, and the neighbour skin's
        displacement check runs (see :class:`NeighborSearch`). ``fill_cells``: also insert each
        particle into the neighbour cell list (``Solver.step`` only: the kick must empty it).
        ``finish_previous`` (where :attr:`kicks_fuse`): first the previous step's second half kick,
        as :meth:`step_end` gives it. ``contacts``: see :meth:`step_start`."""
        m = self.model
        search = self.search
        if contacts is not None and self.drift_counts_shares:
            shares = (contacts.count, contacts.capacity)
        else:
            shares = (self._empty_int, 0)
        if search.drift_checks_displacement:
            check = (search.reference_positions, search.max_displacement_squared, search.rebuild_flag)
        else:
            check = (self._empty_vec, 0.0, self._empty_int)
        clock = state.time if state.time is not None and m.features.meshes else self._empty_time
        r = m.removal
        if r is not None:
            removal = (m.particle_mass, search._sphere_body, r.domain_lower, r.domain_upper, r.sink_lower,
                       r.sink_upper, r.park_spacing, r.removed_count, r.removed_mass, r.removed_energy)
        else:
            removal = (m.particle_mass, search._sphere_body, wp.vec3(0.0), wp.vec3(0.0), self._empty_vec,
                       self._empty_vec, 1.0, self._empty_int, self._empty_time, self._empty_time)
        if finish_previous and not self.kicks_fuse:
            raise RuntimeError("finish_previous needs kicks_fuse (no clumps, no kick emptying the cell list)")
        kernel = self._finishing_kick_drift_kernel if finish_previous else self._kick_drift_kernel
        books = self._kick_books(state) if finish_previous else (self._no_losses, self._empty_vec3d)
        kick = (self.speed_limit, self.alarms, *books, *self._kick_walls(finish_previous and self.mesh_apart))
        wp.launch(kernel, dim=self.search.span, device=m.device, block_dim=PARTICLE_BLOCK_DIM, inputs=[
            state.positions, state.position_residuals, state.velocities, state.angular_velocities, state.orientations,
            state.forces, state.torques, m.particle_inv_mass, m.particle_inv_inertia,
            m.particle_active, self._gravity, dt, self.velocity_estimates, self.angular_velocity_estimates,
            clock, *check, *removal, *(self._cell_args() if fill_cells else (self._empty_int, self._empty_int, 1.0)),
            *kick, *shares])

    def _kick_books(self, state: State) -> tuple:
        """The second half kick's loss arguments: the loss terms and ``dissipated`` where it books."""
        return (self._losses, state.dissipated) if self.books_in_kick else (self._no_losses, self._empty_vec3d)

    def _kick_walls(self, add_walls: bool) -> tuple:
        """The second half kick's wall-row arguments: the mesh rows of their own where it adds them."""
        if add_walls:
            return self.wall_forces, self.wall_torques, self.wall_losses
        return self._empty_vec, self._empty_vec, self._no_losses

    def _cell_args(self):
        search = self.search
        return search.cell_head, search.cell_next, 1.0 / search.cell_size

    def integrate_clumps_kick_drift(self, state: State, dt: float):
        """Clumps: half kick, drift (principal-axis rotation splitting), then place their spheres."""
        bodies = self.model.bodies
        if bodies is None:
            return
        b = state.bodies
        wp.launch(integrate_bodies_kick_drift, dim=bodies.count, device=self.model.device, inputs=[
            b.positions, b.position_residuals, b.velocities, b.angular_momenta, b.angular_velocities, b.orientations, b.forces, b.torques,
            bodies.inv_mass, bodies.inertia, bodies.active, self._gravity, dt,
            self._clump_velocity_estimates, self._clump_angular_velocity_estimates])
        self.place_clump_spheres(state, with_estimates=True)

    def place_clump_spheres(self, state: State, *, with_estimates: bool):
        """Sphere positions and velocities from their clumps (and the dashpots' velocity estimates)."""
        bodies = self.model.bodies
        if bodies is None:
            return
        b = state.bodies
        wp.launch(scatter_bodies_to_spheres, dim=self.search.span, device=self.model.device, inputs=[
            bodies.sphere_body, bodies.active, bodies.sphere_offset, b.positions, b.position_residuals, b.velocities,
            b.angular_velocities, b.orientations, self._clump_velocity_estimates,
            self._clump_angular_velocity_estimates, int(with_estimates), state.positions, state.position_residuals,
            state.velocities, state.angular_velocities, state.orientations,
            self.velocity_estimates, self.angular_velocity_estimates])

    def gather_clump_loads(self, state: State):
        """Forces and torques of each clump's spheres summed at its centre of mass."""
        bodies = self.model.bodies
        if bodies is None:
            return
        b = state.bodies
        wp.launch(gather_sphere_loads, dim=bodies.count, device=self.model.device, inputs=[
            bodies.active, bodies.first_sphere, bodies.sphere_count, b.positions, state.positions, state.forces, state.torques,
            b.forces, b.torques])

    def integrate_clumps_kick(self, state: State, dt: float):
        """Clumps: gather the new loads, second half kick, then update their spheres' velocities."""
        bodies = self.model.bodies
        if bodies is None:
            return
        self.gather_clump_loads(state)
        b = state.bodies
        wp.launch(integrate_bodies_kick, dim=bodies.count, device=self.model.device, inputs=[
            b.positions, b.velocities, b.angular_momenta, b.angular_velocities, b.orientations, b.forces, b.torques,
            bodies.inv_mass, bodies.inertia, bodies.active, self._gravity, dt, self.speed_limit, self.alarms])
        self.place_clump_spheres(state, with_estimates=False)

    def remove_clumps(self, state: State, dt: float):
        """Deactivate clumps whose centre of mass left the domain box or entered a sink, as a whole
        (mass and energy counted on the device; ``dt`` [s] the step just drifted); free spheres are
        removed by the drift kernel."""
        m = self.model
        bodies = m.bodies
        if not m.features.removal or bodies is None:
            return
        r = m.removal
        b = state.bodies
        wp.launch(remove_bodies, dim=bodies.count, device=m.device, inputs=[
            b.positions, b.position_residuals, b.velocities, b.angular_momenta, b.angular_velocities, b.orientations,
            b.forces, b.torques, bodies.mass, bodies.active, bodies.first_sphere, bodies.sphere_count, state.positions,
            state.position_residuals, state.velocities, state.angular_velocities, state.forces, state.torques,
            m.particle_active, r.domain_lower, r.domain_upper, r.sink_lower, r.sink_upper, r.park_spacing,
            r.removed_count, r.removed_mass, self._gravity, dt, r.removed_energy])

    def book_contact_losses(self, state: State, dt: float):
        """Book this step's contact losses with the velocities the particles end it with (the
        exact kinetic-energy change of velocity Verlet between mid-steps; see kernels.types.LossTerms)."""
        if not self.track_energy or self.books_in_contact_kernel or self.books_in_kick:
            return
        m = self.model
        wp.launch(book_contact_losses, dim=self.search.span, device=m.device, block_dim=PARTICLE_BLOCK_DIM, inputs=[
            self._losses, state.velocities, state.angular_velocities, m.particle_active, dt, state.dissipated])

    def eval_mesh_forces(self, kernel, state: State, estimates, contacts: ContactHistory, out_rows,
                         dt: float, report_rows, candidate_rows: tuple, summary: ContactSummary | None = None,
                         slots: tuple[int, int] | None = None, alarms: wp.array | None = None):
        """Add the forces of mesh-wall contacts (launched after the particle contact kernel; the
        step's kernel with :attr:`mesh_apart` writes them to :attr:`wall_forces` and the rows beside);
        ``candidate_rows``: the row arguments of a ``cached`` kernel (``MeshCandidateRows.kernel_args``),
        else empty ones. A report kernel writes ``report_rows`` and digests into ``summary`` instead.
        ``slots``: (first, end) of the slots to evaluate (default: the launch span); ``alarms``: the
        array the kernel raises its alarms in (default: :attr:`alarms`)."""
        m = self.model
        w = m.meshes
        if self.mesh_apart and kernel is self._mesh_kernel:
            loads = (self.wall_forces, self.wall_torques, self.wall_losses)
        else:
            loads = (state.forces, state.torques, self._losses)
        first, end = slot_range(slots, self.search.span)
        if end <= first:
            return
        wp.launch(kernel, dim=end - first, device=m.device, block_dim=MESH_BLOCK_DIM, inputs=[
            state.positions, state.position_residuals, state.velocities, state.angular_velocities, *estimates,
            m.particle_radius,
            m.particle_mass, m.particle_inv_inertia, m.particle_material, m.particle_active, m.pair_properties,
            w.ids, w.corners, w.face_wall, w.face_offset, w.lower, w.upper, w.material, w.origin, w.origin_residuals,
            w.linear_velocity,
            w.angular_velocity, w.belt_speed, w.belt_direction, w.belt_pulley_center, w.belt_pulley_axis,
            w.belt_pulley_radius, state.time, *candidate_rows,
            contacts.mesh_wall, contacts.mesh_normal, contacts.mesh_spring, contacts.mesh_rolling,
            contacts.mesh_overlap, contacts.mesh_count, *out_rows,
            dt, self.overlap_limit, *loads, state.wall_work, self.alarms if alarms is None else alarms,
            *report_rows, self._no_summary if summary is None else summary, first])

    def integrate_kick(self, state: State, dt: float, *, empty_cells: bool = False, add_walls: bool = False):
        """Second half kick; ``empty_cells``: also empty the neighbour cell list (see ``step``);
        ``add_walls``: first add the mesh contacts' rows of their own (:attr:`mesh_apart`, after
        ``eval_contact_forces(..., kick_adds_walls=True)``)."""
        m = self.model
        walls = self._kick_walls(add_walls)
        wp.launch(integrate_kick, dim=self.search.span, device=m.device, block_dim=PARTICLE_BLOCK_DIM, inputs=[
            state.positions, state.velocities, state.angular_velocities, state.forces, state.torques,
            m.particle_inv_mass, m.particle_inv_inertia, m.particle_active, self._gravity, dt,
            self.speed_limit, self.alarms, self.search.cell_head if empty_cells else self._empty_int,
            self.search.span,
            *self._kick_books(state), *walls])

    def eval_contact_forces(self, state: State, contacts: ContactHistory, dt: float, *,
                            kick_adds_walls: bool = False, shares_copied: bool = False):
        """Contact forces and torques at the current positions; advances the contact history by dt.

        With dt = 0 (the first evaluation) the dashpots see the state's own velocities. The
        rows are rebuilt in place. With :attr:`mesh_apart` the mesh stage runs beside the particle
        contacts (a stream of its own on CUDA) into rows of its own, which are then added to the
        state's forces, torques and loss terms, or left for the kick to add (``kick_adds_walls``:
        ``Solver.step``, whose kick is passed ``add_walls``). ``shares_copied``: this step's
        kick-drift copied the rolling caps' shares (:meth:`steps`), else the contact launch counts them.
        """
        m = self.model
        estimates = self.estimates(state) if dt == 0.0 else (self.velocity_estimates, self.angular_velocity_estimates)
        side = self._mesh_stream
        if side is not None:  # fork: the mesh stage starts once the drift and the rebuild are done
            main = wp.get_stream(m.device)
            side.wait_stream(main)
            with wp.ScopedStream(side, sync_enter=False):
                self.eval_mesh_contacts(state, contacts, estimates, dt)
        elif self.mesh_apart:
            self.eval_mesh_contacts(state, contacts, estimates, dt)
        self.eval_pair_contacts(state, contacts, estimates, dt, shares_copied=shares_copied)
        if side is not None:
            main.wait_stream(side)  # join
        if m.features.meshes and not self.mesh_apart:
            self.eval_mesh_contacts(state, contacts, estimates, dt)
        if self.mesh_apart and not kick_adds_walls:
            wp.launch(add_wall_loads, dim=self.search.span, device=m.device, block_dim=PARTICLE_BLOCK_DIM, inputs=[
                state.forces, state.torques, self._losses, m.particle_active, self.wall_forces, self.wall_torques,
                self.wall_losses if self._losses.shape[0] > 0 else self._no_losses])

    def eval_pair_contacts(self, state: State, contacts: ContactHistory, estimates, dt: float, *,
                           shares_copied: bool = False):
        """The step's particle and plane contacts (the contact rows rebuilt in place);
        ``shares_copied``: see :meth:`eval_contact_forces`."""
        if self.half_pairs:  # the kernel adds the reactions to particles whose threads run later
            state.forces.zero_()
            state.torques.zero_()
            self._losses.zero_()
        self._launch_contacts(self._contact_kernel, state, estimates, contacts,
                              (contacts.other, contacts.spring, contacts.rolling, contacts.count), dt,
                              self._empty_float2, self._empty_vec2, self._empty_vec2, self._empty_float2,
                              shares_copied=shares_copied)

    def eval_mesh_contacts(self, state: State, contacts: ContactHistory, estimates, dt: float, *,
                           slots: tuple[int, int] | None = None, alarms: wp.array | None = None):
        """The step's mesh-wall contacts: forces added (or, with :attr:`mesh_apart`, written to
        rows of their own), the mesh rows rebuilt in place; the row candidates first where
        :attr:`MeshCandidateRows.evaluated_first` (of the same slots). ``slots`` and ``alarms``:
        see :meth:`eval_mesh_forces`."""
        if self.mesh_rows is not None and self.mesh_rows.evaluated_first:
            self.mesh_rows.evaluate(state, contacts, dt, self.alarms if alarms is None else alarms, slots=slots)
        self.eval_mesh_forces(self._mesh_kernel, state, estimates, contacts,
                              (contacts.mesh_wall, contacts.mesh_normal, contacts.mesh_spring,
                               contacts.mesh_rolling, contacts.mesh_overlap, contacts.mesh_count), dt,
                              (self._empty_vec2, self._empty_vec2, self._empty_float2),
                              self.mesh_rows.kernel_args() if self.mesh_rows is not None else self._no_candidate_rows,
                              slots=slots, alarms=alarms)

    def estimates(self, state: State) -> tuple[wp.array, wp.array]:
        """The estimate records of an evaluation without a step (dt = 0): the velocities themselves
        (:func:`~warpdem.kernels.integrate.estimates_at_rest`), written into :attr:`velocity_estimates`
        and :attr:`angular_velocity_estimates`, which the next kick-drift writes again."""
        m = self.model
        wp.launch(estimates_at_rest, dim=m.particle_count, device=m.device, inputs=[
            state.velocities, state.angular_velocities, m.particle_mass, m.particle_inv_inertia,
            self.velocity_estimates, self.angular_velocity_estimates])
        return self.velocity_estimates, self.angular_velocity_estimates

    def update_neighbors(self, state: State):
        """Rebuild the neighbour rows now (after positions were set from the host: start, restore)."""
        self.search.invalidate()
        self.search.update(state, self.alarms)

    def _launch_contacts(self, kernel, state, estimates, contacts, out_rows, dt, overlap, fn, ft, energy,
                         summary: ContactSummary | None = None, plane_masks: bool = True, shares_copied: bool = False):
        """One launch of a contact kernel; ``plane_masks`` False has it test every plane (reports);
        ``shares_copied``: this step's kick-drift already copied the shares (into the angular estimate records)."""
        m = self.model
        if self.half_pairs:
            self._lower_contacts.zero_()
        # the rolling caps' shares, the contacts of the last step: only a step's rolling torque reads them
        if m.features.rolling_friction and dt > 0.0 and not shares_copied:
            self.count_shares(contacts)
        wp.launch(kernel, dim=self.search.span, device=m.device, block_dim=PARTICLE_BLOCK_DIM, inputs=[
            state.positions, state.position_residuals, state.velocities, state.angular_velocities, *estimates,
            m.particle_radius, m.particle_mass, m.particle_inv_mass, m.particle_inv_inertia, m.particle_material,
            m.particle_active, m.pair_properties,
            self.search.neighbor_quads if self.pair_loop["quad_rows"] else self.search.neighbors, self.share_count,
            contacts.other, contacts.spring, contacts.rolling, contacts.count, *out_rows,
            m.plane_point, m.plane_point_residuals, m.plane_normal, m.plane_material,
            self.search.plane_mask if plane_masks else self._empty_int,
            self._gravity, dt, self.overlap_limit, state.forces, state.torques, self._losses, state.dissipated,
            self.alarms, self._lower_contacts, overlap, fn, ft, energy,
            self._no_summary if summary is None else summary, self._particle_pair_argument,
            self._particle_radius or 0.0, *(self._particle_kind or (0.0, 0.0))])

    def count_shares(self, contacts: ContactHistory):
        """The rolling caps' shares from the contact rows as they stand (before a stepping launch
        rewrites them), each particle's contacts of the last step: into :attr:`share_count`, or on
        full rows into the angular estimate records (:attr:`shares_in_records`), after the
        kick-drift wrote them."""
        m = self.model
        if self.half_pairs:
            self.share_count.zero_()
        records = self.angular_velocity_estimates if self.shares_in_records else self._empty_vec4
        wp.launch(count_row_contacts, dim=self.search.span, device=m.device, block_dim=PARTICLE_BLOCK_DIM, inputs=[
            contacts.other, contacts.count, m.particle_active, int(self.half_pairs), self.share_count, records])

    def share_counts(self) -> np.ndarray:
        """The rolling caps' shares as they stand (host, int64 (particle_count,)): the last
        :meth:`count_shares` or kick-drift copy."""
        if self.shares_in_records:
            return self.angular_velocity_estimates.numpy()[:, 3].astype(np.int64)
        return self.share_count.numpy().astype(np.int64)

    # -- outputs -----------------------------------------------------------------------------
    def report_contacts(self, state: State, contacts: ContactHistory) -> ContactReport:
        """Every current contact once, with its forces, without changing the history."""
        return self._report_contacts(state, contacts, None)

    def report_and_summarize_contacts(self, state: State, contacts: ContactHistory,
                                      tolerance: float) -> tuple[ContactReport, dict]:
        """:meth:`report_contacts` and :meth:`summarize_contacts` from one evaluation of the
        contacts (the same kernels write the report's rows and the digest)."""
        summary = self._contact_summary(self.model.particle_count, tolerance)
        return self._report_contacts(state, contacts, summary), self._digest(summary)

    def _report_contacts(self, state: State, contacts: ContactHistory,
                         summary: ContactSummary | None) -> ContactReport:
        m = self.model
        n = m.particle_count
        capacity = contacts.capacity
        device = m.device
        # scratch rows of the contact rows' width (a report holds what a step's rows hold)
        overlap = wp.zeros((n, capacity), dtype=float, device=device)
        fn = wp.zeros((n, capacity), dtype=wp.vec3, device=device)
        ft = wp.zeros((n, capacity), dtype=wp.vec3, device=device)
        energy = wp.zeros((n, capacity), dtype=float, device=device)
        other = wp.zeros((n, capacity), dtype=wp.int32, device=device)
        no_history = wp.zeros((n, 0), dtype=wp.vec3, device=device)  # a report writes no springs
        count = wp.zeros(n, dtype=wp.int32, device=device)
        self._launch_contacts(self._report_kernel, state, self.estimates(state), contacts,
                              (other, no_history, no_history, count), 0.0, overlap, fn, ft, energy, summary,
                              plane_masks=False)
        overlap_h, fn_h, ft_h, energy_h = overlap.numpy(), fn.numpy(), ft.numpy(), energy.numpy()
        other_h, count_h = other.numpy(), count.numpy()
        rows, cols = np.nonzero(np.arange(capacity)[None, :] < count_h[:, None])
        partners = other_h[rows, cols]
        plane = partners >= n  # plane p is listed as n + p, after the particles
        prow, pslot, pcol = rows[plane], cols[plane], partners[plane] - n
        once = (rows < partners) & ~plane  # each particle pair once
        rows, cols, partners = rows[once], cols[once], partners[once]
        report = ContactReport(
            kind=np.array(["particle"] * len(rows) + ["plane"] * len(prow)),
            first=np.concatenate([rows, prow]).astype(np.int64),
            second=np.concatenate([partners, pcol]).astype(np.int64),
            overlap=np.concatenate([overlap_h[rows, cols], overlap_h[prow, pslot]]).astype(np.float64),
            normal_force=np.concatenate([fn_h[rows, cols], fn_h[prow, pslot]]).astype(np.float64).reshape(-1, 3),
            tangential_force=np.concatenate([ft_h[rows, cols], ft_h[prow, pslot]]).astype(np.float64).reshape(-1, 3),
            elastic_energy=np.concatenate([energy_h[rows, cols], energy_h[prow, pslot]]).astype(np.float64),
        )
        if m.features.meshes:
            report = self._append_mesh_contacts(report, state, contacts, summary)
        return report

    def _contact_summary(self, n: int, tolerance: float) -> ContactSummary:
        """Zeroed digest arrays for ``n`` particles (0: the empty digest the kernels skip)."""
        device = self.model.device
        summary = ContactSummary()
        summary.deepest = wp.zeros(n, dtype=float, device=device)
        summary.deepest_partner = wp.zeros(n, dtype=wp.int32, device=device)
        summary.deep_overlap = wp.zeros(n, dtype=float, device=device)
        summary.deep_count = wp.zeros(n, dtype=wp.int32, device=device)
        summary.stored = wp.zeros(n, dtype=float, device=device)
        summary.elastic = wp.zeros(n, dtype=float, device=device)
        summary.tolerance = float(tolerance)
        summary.wall_partner_base = self.model.particle_count + self.model.plane_point.shape[0]
        return summary

    def summarize_contacts(self, state: State, contacts: ContactHistory, tolerance: float) -> dict:
        """Each particle's digest of its current contacts (:class:`~warpdem.kernels.types.ContactSummary`,
        ``tolerance`` the overlap over the smaller radius [-] above which a contact is deep) as
        numpy arrays, without changing the history. Holds a few bytes per particle where a
        :meth:`report_contacts` holds one record per contact (the start-up overlap check of
        100 million spheres)."""
        m = self.model
        n, capacity, device = m.particle_count, contacts.capacity, m.device
        summary = self._contact_summary(n, tolerance)
        other = wp.zeros((n, capacity), dtype=wp.int32, device=device)
        no_rows_vec, no_rows_float = self._empty_vec2, self._empty_float2
        count = wp.zeros(n, dtype=wp.int32, device=device)
        self._launch_contacts(self._report_kernel, state, self.estimates(state), contacts,
                              (other, no_rows_vec, no_rows_vec, count), 0.0, no_rows_float, no_rows_vec, no_rows_vec,
                              no_rows_float, summary, plane_masks=False)
        del other
        if m.features.meshes:
            self._launch_mesh_report(state, contacts, (no_rows_vec, no_rows_vec, no_rows_float), summary)
        return self._digest(summary)

    @staticmethod
    def _digest(summary: ContactSummary) -> dict:
        """The digest's arrays on the host (float64 and int64)."""
        return {"deepest": summary.deepest.numpy().astype(np.float64),
                "deepest_partner": summary.deepest_partner.numpy().astype(np.int64),
                "deep_overlap": summary.deep_overlap.numpy().astype(np.float64),
                "deep_count": summary.deep_count.numpy().astype(np.int64),
                "stored": summary.stored.numpy().astype(np.float64),
                "elastic": summary.elastic.numpy().astype(np.float64)}

    def _launch_mesh_report(self, state: State, contacts: ContactHistory, report_rows,
                            summary: ContactSummary | None = None):
        """The mesh report kernel on scratch mesh rows (the history is not advanced), writing
        ``report_rows`` (normal force, tangential force, elastic energy; or zero-column rows) and
        digesting into ``summary``. Returns the scratch (wall, overlap, count) rows."""
        n, device = self.model.particle_count, self.model.device

        def rows(dtype):
            return wp.zeros((n, MESH_SLOTS), dtype=dtype, device=device)

        wall, normal, spring, overlap = rows(wp.int32), rows(wp.vec3), rows(wp.vec3), rows(float)
        rolling = wp.zeros((n, 0), dtype=wp.vec3, device=device)  # the report writes no history
        count = wp.zeros(n, dtype=wp.int32, device=device)
        self.eval_mesh_forces(self._mesh_report_kernel, state, self.estimates(state),
                              contacts, (wall, normal, spring, rolling, overlap, count), 0.0, report_rows,
                              self._no_candidate_rows, summary)
        return wall, overlap, count

    def _append_mesh_contacts(self, report: ContactReport, state: State, contacts: ContactHistory,
                              summary: ContactSummary | None = None) -> ContactReport:
        """Mesh contacts (kind "mesh", ``second`` the wall index) evaluated without advancing
        history (and digested into ``summary`` where one is given)."""
        n, device = self.model.particle_count, self.model.device
        fn, ft, energy = (wp.zeros((n, MESH_SLOTS), dtype=dtype, device=device) for dtype in (wp.vec3, wp.vec3, float))
        wall, overlap, count = self._launch_mesh_report(state, contacts, (fn, ft, energy), summary)
        r, c = np.nonzero(np.arange(MESH_SLOTS)[None, :] < count.numpy()[:, None])
        return ContactReport(
            kind=np.concatenate([report.kind, np.array(["mesh"] * len(r))]),
            first=np.concatenate([report.first, r.astype(np.int64)]),
            second=np.concatenate([report.second, wall.numpy()[r, c].astype(np.int64)]),
            overlap=np.concatenate([report.overlap, overlap.numpy()[r, c].astype(np.float64)]),
            normal_force=np.concatenate([report.normal_force, fn.numpy()[r, c].astype(np.float64).reshape(-1, 3)]),
            tangential_force=np.concatenate([report.tangential_force,
                                             ft.numpy()[r, c].astype(np.float64).reshape(-1, 3)]),
            elastic_energy=np.concatenate([report.elastic_energy, energy.numpy()[r, c].astype(np.float64)]),
        )

    def reset_alarms(self):
        clear = np.array([NO_PARTICLE] * ALARM_MIN_SLOTS + [0] * (ALARM_COUNT - ALARM_MIN_SLOTS), dtype=np.int32)
        self.alarms.assign(clear)
        if self.lane_alarms.shape[0]:
            self.lane_alarms.assign(clear)

    def read_alarms(self) -> np.ndarray:
        """The alarm slots (see :mod:`warpdem.kernels.alarms`), the second host thread's merged in."""
        values = self.alarms.numpy()
        if self.lane_alarms.shape[0]:
            lane = self.lane_alarms.numpy()
            k = ALARM_MIN_SLOTS
            values = np.concatenate([np.minimum(values[:k], lane[:k]), np.maximum(values[k:], lane[k:])])
        return values

    def clear_alarm(self, slot: int):
        """Put one alarm slot back to zero (an overflow counter that has been dealt with)."""
        for alarms in (self.alarms, self.lane_alarms):
            if alarms.shape[0]:
                values = alarms.numpy().copy()
                values[slot] = 0
                alarms.assign(values)


def grid_query_cells(cell_size: float, max_radius: float) -> int:
    """Cells one query visits: (2 * ceil(2 r_max / cell) + 1)^3."""
    span = 2 * math.ceil(2.0 * max_radius / cell_size) + 1
    return span**3


if os.environ.get("WARPDEM_CUDA_CHOICES") == "1":
    make_cuda_choices_on_the_cpu()
