"""Contact force kernels, built by a cached factory from what the scene contains.

One thread per particle gathers the forces of all its contacts (no atomics: deterministic).
A particle pair is therefore evaluated twice, once from each side, and each side keeps its
own copy of the tangential (and rolling) history in its contact row. Features the scene does
not use (rolling friction, planes, energy bookkeeping) are removed at compile time with
``wp.static``.

Half pairs (``half_pairs``, Warp's CPU device): there a launch runs its threads one after
another, in ascending index, on one host thread, so thread i may evaluate only its partners
j > i and add the reaction to particle j itself: j's thread runs later and starts from what the
threads before it added (``forces``, ``torques`` and, for the books, ``losses`` are zeroed
before the launch). Each pair is evaluated once and its history is held once, in the row of its
lower index, which keeps only partners j > i (then the planes): the pair's owner does not depend
on the neighbour rows, so a rebuild of those (with or without a skin) keeps the history.
Checkpoints store the full layout (``warpdem.checkpoint`` converts), so either device restarts
the other's.

Every contact type (particle pairs and planes here, mesh walls in :mod:`.mesh`) computes only
its geometry (normal, overlap, relative velocities at the contact, lever arm) and finds its
history; the force response is the one ``@wp.func`` that :func:`make_contact_response` builds.

Contact rows: ``contact_other[i, k]`` is the partner of the k-th contact of particle i,
``contact_spring[i, k]`` its tangential displacement [m] and ``contact_rolling[i, k]`` its
rolling-spring torque [N m] (EPSD rolling only). Particle partners come first, ascending, then
the planes touched, ascending, listed as partner ``particle_count + p`` (one row holds both: a
sphere pressed into walls has fewer particle neighbours). A step rebuilds each row from the
neighbour list in place: the thread copies its particle's old row (at most ``capacity`` entries,
a compile-time size) into thread-local storage first, then writes the new row over it, so the
history is held once (the stepping kernel is passed the same arrays as ``*_in`` and ``*_out``;
the report passes scratch rows as ``*_out``).
"""

import functools

import warp as wp

from .normal import limit_damping
from .rolling import (inverse_rolling_inertia, rolling_resistance_torque, rolling_spring_stiffness,
                      rolling_spring_torque)
from .tangential import tangential_spring_force
from .types import ContactResponse, ContactSummary, LossTerms, PairProperties

from .alarms import ALARM_CONTACT_OVERFLOW, ALARM_OVERLAP
from .integrate import acceleration, record_vector, step_losses, with_record_value
from .neighbors import plane_gap


ROLLING_MODELS = ("constant", "epsd")
"""Rolling-resistance laws the kernels know (see :mod:`.rolling`)."""


@wp.func
def add_loss_terms(terms: LossTerms, c: ContactResponse, lever: wp.vec3, stored_share: float) -> LossTerms:
    """The particle's loss terms plus one contact's forces on the particle (``lever`` [m] from its
    centre to the contact) and ``stored_share`` of its springs' stored-energy change."""
    terms.normal_force = terms.normal_force + c.damping_force
    terms.tangential_force = terms.tangential_force + c.tangential_force
    terms.tangential_torque = terms.tangential_torque + wp.cross(lever, c.tangential_force)
    terms.rolling_torque = terms.rolling_torque + c.rolling_torque
    terms.stored_tangential = terms.stored_tangential + stored_share * c.tangential_stored_change
    terms.stored_rolling = terms.stored_rolling + stored_share * c.rolling_stored_change
    return terms


@functools.cache
def make_stored_energy(normal_law, epsd: bool):
    """``stored(overlap, r_eff, m_eff, props, spring, rolling_spring, rolling_radius) -> vec2``: the
    energy [J] a contact's tangential spring (displacement ``spring`` [m]) and rolling spring
    (torque ``rolling_spring`` [N m]) hold at ``overlap`` [m]: 1/2 k_t |spring|^2 and
    |M_r|^2 / (2 k_r). The kernels book it as lost when a contact ends (the history goes)."""
    law = normal_law

    @wp.func
    def stored_energy(overlap: float, r_eff: float, m_eff: float, props: PairProperties, spring: wp.vec3,
                      rolling_spring: wp.vec3, rolling_radius: float) -> wp.vec2:
        if overlap <= 0.0:
            return wp.vec2(0.0)
        normal = wp.static(law)(overlap, 0.0, r_eff, m_eff, props)
        out = wp.vec2(0.5 * normal.tangential_stiffness * wp.dot(spring, spring), 0.0)
        if wp.static(epsd):
            k_r = rolling_spring_stiffness(normal.secant_stiffness, props.rolling_friction, rolling_radius)
            if k_r > 0.0:
                out[1] = 0.5 * wp.dot(rolling_spring, rolling_spring) / k_r
        return out

    return stored_energy


@wp.kernel(enable_backward=False)
def book_contact_losses(
    losses: wp.array(dtype=LossTerms),
    velocities: wp.array(dtype=wp.vec3),
    angular_velocities: wp.array(dtype=wp.vec3),
    active: wp.array(dtype=wp.int32),
    dt: float,
    dissipated: wp.array(dtype=wp.vec3d),
):
    """dissipated[i] += (normal damping, sliding, rolling) losses of this step [J] (see
    :class:`LossTerms`): minus the work of each channel's forces at the velocities the particle
    ends the step with (launch after the second half kick), plus the walls' work, minus what the
    springs stored."""
    i = wp.tid()
    if active[i] == 0:
        return
    dissipated[i] = dissipated[i] + step_losses(losses[i], velocities[i], angular_velocities[i], dt)


@wp.kernel(enable_backward=False)
def count_row_contacts(
    contact_other: wp.array2d(dtype=wp.int32),
    contact_count: wp.array(dtype=wp.int32),
    active: wp.array(dtype=wp.int32),
    half_pairs: int,
    share_count: wp.array(dtype=wp.int32),
    share_records: wp.array(dtype=wp.vec4),
):
    """share_count[i]: the contacts (particles and planes) that particle i's contact row holds, as
    the full layout holds them: the contacts of the last step, by which the stepping kernel shares a
    body's one-step rolling cap among its contacts (launched before it, as it rewrites the rows).
    Full rows with ``share_records`` not empty (the angular estimate records,
    :func:`~warpdem.kernels.integrate.estimate_record`): the count goes to the record's fourth
    component instead (as a float), where the kick-drift copies it otherwise.

    ``half_pairs`` 1 (Warp's CPU device, threads in ascending order; ``share_count`` zeroed before
    the launch): a row holds only its partners above i, so thread i adds its row's count to its own
    and one to each particle partner's, whose threads run later."""
    i = wp.tid()
    count = int(0)
    if active[i] != 0:
        count = wp.min(contact_count[i], contact_other.shape[1])
    if half_pairs == 0:
        if share_records.shape[0] > 0:
            share_records[i] = with_record_value(share_records[i], float(count))
        else:
            share_count[i] = count
        return
    if active[i] == 0:
        return
    share_count[i] = share_count[i] + count
    particles = contact_other.shape[0]
    for k in range(count):
        j = contact_other[i, k]
        if j < particles:
            share_count[j] = share_count[j] + 1


@wp.func
def write_report_row(
    report_overlap: wp.array2d(dtype=float),
    report_normal_force: wp.array2d(dtype=wp.vec3),
    report_tangential_force: wp.array2d(dtype=wp.vec3),
    report_elastic_energy: wp.array2d(dtype=float),
    i: int,
    k: int,
    overlap: float,
    c: ContactResponse,
):
    """Column k of particle i's report row: overlap [m], normal and tangential force [N] on i,
    elastic energy [J] of the contact."""
    report_overlap[i, k] = overlap
    report_normal_force[i, k] = c.normal_force
    report_tangential_force[i, k] = c.tangential_force
    report_elastic_energy[i, k] = c.elastic_energy


@wp.func
def summarize_contact(summary: ContactSummary, i: int, partner: int, depth: float, overlap: float, energy: float,
                      counted_here: bool, share: float):
    """Digest one contact of particle i into ``summary`` (:class:`.types.ContactSummary`): its
    partner code, overlap over the smaller radius ``depth`` [-], overlap [m] and elastic energy
    [J]; ``counted_here``: this side counts the contact among the deep ones (pairs: the lower
    index); ``share``: i's share of the energy (pairs 0.5, walls 1)."""
    if depth > summary.deepest[i]:
        summary.deepest[i] = depth
        summary.deepest_partner[i] = partner
    if depth > summary.tolerance:
        summary.deep_overlap[i] = wp.max(summary.deep_overlap[i], overlap)
        if counted_here:
            summary.deep_count[i] = summary.deep_count[i] + 1
    summary.stored[i] = summary.stored[i] + energy
    summary.elastic[i] = summary.elastic[i] + share * energy


@functools.cache
def make_contact_response(normal_law, rolling_model, track_energy: bool):
    """The force response of one contact, shared by pairs, planes and mesh walls.

    Args:
        normal_law: a ``@wp.func`` from :mod:`warpdem.kernels.normal`.
        rolling_model: None (no rolling friction compiled in), ``"constant"`` or ``"epsd"``.
        track_energy: evaluate k_t and k_r at the previous step's overlap too (for the books).

    The returned ``@wp.func`` takes, for a contact between a first body (whose forces it
    returns) and a second one:

    * ``overlap`` delta [m] > 0; ``overlap_before`` [m] the previous step's (read only with
      ``track_energy``); ``n`` the unit normal from the first body towards the second;
      ``lever`` [m] from the first body's centre to the contact point;
    * ``v_mid`` [m/s] relative velocity of the first body at the contact from the mid-step
      velocities (they move the springs), ``v_rel`` [m/s] the same from the end-of-step
      estimates (they drive the dashpots);
    * ``w_mid``, ``w_est`` [rad/s] relative angular velocity (first minus second), mid-step and
      estimate;
    * ``r_eff`` R* [m], ``m_eff`` m* [kg], ``m_tangential`` [kg] the reduced mass of the
      tangential motion at the contact with rotation (dashpot cap, :func:`limit_damping`);
    * ``spring_old`` [m], ``rolling_old`` [N m] the history found for this contact;
    * ``rolling_radius`` R_r [m] (the rolling lever), ``rolling_inv_inertia`` [1/(kg m^2)]
      the constant law's one-step cap (sum over both bodies of contacts / I),
      ``rolling_inertia`` I_r [kg m^2] the EPSD dashpot's equivalent inertia (Ai et al. 2011,
      eq. 20);
    * ``dt`` [s] the step (0: evaluate without advancing the history or capping).
    """
    law = normal_law
    rolling_on = rolling_model is not None
    epsd = rolling_model == "epsd"
    if rolling_model not in (None, *ROLLING_MODELS):
        raise ValueError(f"rolling_model must be one of {ROLLING_MODELS} or None, got {rolling_model!r}")

    @wp.func
    def contact_response(
        overlap: float,
        overlap_before: float,
        n: wp.vec3,
        lever: wp.vec3,
        v_mid: wp.vec3,
        v_rel: wp.vec3,
        w_mid: wp.vec3,
        w_est: wp.vec3,
        r_eff: float,
        m_eff: float,
        m_tangential: float,
        props: PairProperties,
        spring_old: wp.vec3,
        rolling_old: wp.vec3,
        rolling_radius: float,
        rolling_inv_inertia: float,
        rolling_inertia: float,
        dt: float,
    ) -> ContactResponse:
        approach = wp.dot(v_rel, n)
        v_t = v_rel - n * approach
        slip = (v_mid - n * wp.dot(v_mid, n)) * dt
        normal = wp.static(law)(overlap, approach, r_eff, m_eff, props)
        normal = limit_damping(normal, approach, m_eff, m_tangential, dt)
        stiffness_before = normal.tangential_stiffness
        secant_before = normal.secant_stiffness
        if wp.static(track_energy):
            # k_t (and k_n) at the overlap of the previous step
            before = wp.max(overlap_before, 0.0)
            normal_before = wp.static(law)(before, approach, r_eff, m_eff, props)
            stiffness_before = normal_before.tangential_stiffness
            secant_before = float(0.0)
            if before > 0.0:
                secant_before = normal_before.secant_stiffness
        tang = tangential_spring_force(
            spring_old, n, slip, v_t, dt, normal.tangential_stiffness, normal.tangential_damping,
            normal.force, props.static_friction, stiffness_before,
        )
        out = ContactResponse()
        out.normal_force = n * (-normal.force)
        out.tangential_force = tang.force
        out.torque = wp.cross(lever, tang.force)
        out.spring = tang.spring
        out.elastic_energy = normal.elastic_energy + tang.elastic_energy
        out.damping_force = n * (normal.elastic_force - normal.force)
        out.tangential_stored_change = tang.stored_change
        out.normal_damping = normal.normal_damping
        out.rolling_torque = wp.vec3(0.0)
        out.rolling_spring = wp.vec3(0.0)
        out.rolling_stored_change = float(0.0)
        if wp.static(rolling_on and not epsd):
            out.rolling_torque = rolling_resistance_torque(
                w_est, n, normal.force, props.rolling_friction, rolling_radius, rolling_inv_inertia, dt)
        if wp.static(epsd):
            # k_n: the secant stiffness F_el / delta of the normal spring (Hertz: 4/3 E* sqrt(R* delta))
            k_r = rolling_spring_stiffness(normal.secant_stiffness, props.rolling_friction, rolling_radius)
            k_r_before = rolling_spring_stiffness(secant_before, props.rolling_friction, rolling_radius)
            # dashpot C_r = 2 eta_r sqrt(I_r k_r) (Ai et al. 2011, eq. 19), capped like the constant
            # law's torque so that one step cannot reverse the relative spin of the bodies' contacts
            damping = 2.0 * props.rolling_damping * wp.sqrt(rolling_inertia * k_r)
            if dt > 0.0:
                if damping * rolling_inv_inertia * dt > 1.0:  # C_r > 1 / (inv_inertia_sum dt)
                    damping = 1.0 / (rolling_inv_inertia * dt)
            roll = rolling_spring_torque(rolling_old, n, w_mid, dt, k_r, k_r_before, normal.force,
                                         props.rolling_friction, rolling_radius, damping)
            out.rolling_torque = roll.torque
            out.rolling_spring = roll.spring
            out.elastic_energy = out.elastic_energy + roll.elastic_energy
            out.rolling_stored_change = roll.stored_change
        out.torque = out.torque + out.rolling_torque
        return out

    return contact_response


@wp.func
def add_reaction_loss_terms(terms: LossTerms, c: ContactResponse, lever: wp.vec3, stored_share: float) -> LossTerms:
    """:func:`add_loss_terms` for the second body of the contact whose response on the first body
    is ``c`` (forces and torques reversed; ``lever`` [m] from the second body's centre to the
    contact)."""
    terms.normal_force = terms.normal_force - c.damping_force
    terms.tangential_force = terms.tangential_force - c.tangential_force
    terms.tangential_torque = terms.tangential_torque - wp.cross(lever, c.tangential_force)
    terms.rolling_torque = terms.rolling_torque - c.rolling_torque
    terms.stored_tangential = terms.stored_tangential + stored_share * c.tangential_stored_change
    terms.stored_rolling = terms.stored_rolling + stored_share * c.rolling_stored_change
    return terms


@wp.func
def centre_offset(xj: wp.vec3, xj_low: wp.vec3, xi: wp.vec3, xi_low: wp.vec3) -> wp.vec3:
    """Centre xj + xj_low of a partner relative to the centre xi + xi_low [m] (float32 positions
    and their residuals): the difference of two nearby float32 positions is exact, the residuals
    add the rest. The pair loop and the booking of ended contacts both use it, so that they agree
    to the bit on which contacts still touch."""
    return (xj - xi) + (xj_low - xi_low)


PARTNER_SCREEN_MARGIN = 2.0**-18
"""The partner screen's margin, relative to the larger of the first centre's largest coordinate
and the float32 distance [-]. A position residual is at most one float32 spacing of its position
(2^-23 of it: the round-off of one Fast2Sum, or of a float64 split), so the distance without the
residuals differs from the compensated one by far less than this margin."""


SCREEN_STRETCH = 1.0 / (1.0 - PARTNER_SCREEN_MARGIN)
"""1 / (1 - margin) [-] (:func:`screen_limit`)."""


@wp.func
def screen_limit(reach: float, scale: float) -> float:
    """The squared distance [m^2] beyond which a partner whose float32 offset (the residuals left
    out) has that squared length is certainly not touching: it is farther than ``reach`` = r_i + r_j
    [m] by more than the round-off the residuals could make up, :data:`PARTNER_SCREEN_MARGIN` of
    ``scale`` [m] (the first centre's largest coordinate) plus the distance d. That is,
    reach - d < -margin (scale + d), solved for d: d > (reach + margin scale) / (1 - margin); the
    pair loop's exact test then fails too. Squared, the screen takes no square root."""
    limit = (reach + wp.static(PARTNER_SCREEN_MARGIN) * scale) * wp.static(SCREEN_STRETCH)
    return limit * limit


@wp.struct
class PartnerRecord:
    """What the pair loop reads of a touching partner: its estimate records (v_est [m/s], m [kg])
    and (omega_est [rad/s], 1/I or the rolling cap's share), velocity [m/s] and spin [rad/s] at mid
    step, material index, 1/I [1/(kg m^2)] and the rolling cap's share [-]."""

    estimate: wp.vec4
    spin_estimate: wp.vec4
    velocity: wp.vec3
    angular_velocity: wp.vec3
    material: wp.int32
    inv_inertia: float
    share: float


CUDA_KERNEL_OPTIONS = ("cuda_max_registers", "launch_bounds", "enable_cuda_smem_spilling")
"""The ``wp.kernel`` options ``make_contact_kernel`` passes on (CUDA code generation only)."""


def make_contact_kernel(normal_law, *, rolling: bool, planes: bool, track_energy: bool, report: bool,
                        rolling_model: str = "constant", capacity: int = 12, book_losses: bool = False,
                        half_pairs: bool = False, plane_count: int | None = None,
                        unroll_planes: bool = True, cuda_options: tuple = (), one_particle_material: bool = False,
                        shares_in_records: bool = False, screen_partners: bool = False,
                        one_particle_radius: bool = False, one_particle_kind: bool = False,
                        quad_rows: bool = False):
    """Build the contact kernel for one normal law and one set of scene features.

    Args:
        normal_law: a ``@wp.func`` from :mod:`warpdem.kernels.normal`.
        rolling: compile the rolling-friction torque in.
        planes: compile sphere-plane contacts in.
        track_energy: accumulate the energy dissipated by damping, sliding and rolling.
        report: instead of stepping, evaluate the current contacts without advancing their
            history and write one record per contact (overlap, forces, stored energy) in the
            column of the row it would take; the partners go to ``contact_other_out`` and their
            count to ``contact_count_out``, which the caller points at scratch rows. Report rows
            of zero columns are not written; a ``summary`` of non-empty arrays gets each contact's
            digest (:class:`.types.ContactSummary`). Stepping kernels ignore ``summary``.
        rolling_model: ``"constant"`` or ``"epsd"`` (see :mod:`.rolling`); ``"epsd"`` reads and
            writes the rolling history rows.
        capacity: columns of the contact rows (the size of the thread-local copy of a row),
            particle and plane contacts together.
        book_losses: with ``track_energy``, book the step's losses into ``dissipated`` here,
            with the velocities the second half kick will give the particle (computed as the kick
            computes them), instead of leaving the loss terms in ``losses`` for
            :func:`book_contact_losses`. Only where this kernel sees every force on a particle
            and the kick moves it alone (no mesh walls, no clumps): it saves the loss-term array
            (except with ``half_pairs``, where ``losses`` carries the reactions' terms).
        half_pairs: evaluate each particle pair once, from its lower index, and add the reaction
            to the other particle (see the module's docstring): for Warp's CPU device only, whose
            launches run their threads in order on one host thread. ``forces``, ``torques`` and,
            with ``track_energy``, ``losses`` must be zero before a stepping launch, and
            ``lower_contacts`` (its contacts with lower partners, counted by their threads, so that the
            overflow alarm counts the columns the full layout would need) before every launch; the
            rows hold the half layout.
        plane_count: with ``planes`` (and then needed), the scene's number of planes, compiled in.
        unroll_planes: with ``planes``, loop over the compiled-in ``plane_count``, which Warp
            unrolls (9 % of the CPU contact stage of a dense block in a box); else over the plane
            array at run time. For CPU kernels: on CUDA the unrolled copies raise the kernel's
            registers (NVRTC, sm_90, dense block in a box: 255 with 160 B of spills against 222 and
            none with the EPSD law and the ledger; 184 against 119 with neither).
        cuda_options: CUDA-only options of ``wp.kernel``, as ``(name, value)`` pairs:
            ``cuda_max_registers`` (16-255: the most registers a thread may use, ``__maxnreg__``;
            fewer let more warps share an SM, at the cost of spills), ``launch_bounds`` and
            ``enable_cuda_smem_spilling`` (spills to shared memory; CUDA 13 toolkits). Ignored on
            the CPU.
        one_particle_material: every particle slot has one material (factories' slots too), so
            the constants of a particle pair are the ``particle_pair`` argument (its material with
            itself): no load of the partner's material or of the pair table a contact (nor for the
            books of a contact that ends). Planes still read the table.
        shares_in_records: (full rows, with rolling friction) the rolling caps' shares are the
            angular estimate records' fourth component (the kick-drift's copy, or
            :func:`count_row_contacts`'s), a partner's 1/I a load of ``inv_inertia``; else the
            records carry 1/I and the shares are ``share_count``.
        screen_partners: test each neighbour first with its float32 centre alone
            (:func:`screen_limit`): one certainly apart is skipped without loading its position
            residual, and one past the screen has its records loaded beside the residual (nearly
            every one touches). The contacts found are the same; the results are the same to the
            bit on the CPU, and to float32 rounding on CUDA (whose FMA contractions follow the code's
            shape). On an H100 it took 3 % off the 1M dense block's step with rolling friction and
            added 2 % without (benchmarks/RESULTS.md, 2026-12-24).
        one_particle_radius: every particle slot has one radius (no clumps; factories' slots and
            sizes too), the ``particle_radius`` argument [m]: a partner's radius is not loaded.
        one_particle_kind: (with ``one_particle_radius`` and ``one_particle_material``; no clumps)
            every particle has the mass ``kind_mass`` [kg] and inverse inertia
            ``kind_inv_inertia`` [1/(kg m^2)]: a partner's 1/I is not loaded, and the pair quantities
            (R*, m*, the tangential reduced mass) are computed once a thread.
        quad_rows: the neighbour rows are read four entries at a time: ``neighbors`` is their
            ``(particle_count, columns / 4)`` view of ``wp.vec4i`` (columns a multiple of 4), so the
            next partner's index is in a register, not behind a load.

    Plane masks: with ``planes``, a non-empty ``plane_mask`` (one int32 a particle) makes the
    kernel test only the planes whose bit is set in ``plane_mask[i]``
    (:func:`.neighbors.build_plane_masks`, kept with the neighbour rows of a skin: a plane whose
    bit is clear can have no contact with the sphere, now or in the last step); an empty one tests
    every plane. The choice is made at run time, so that runs with and without masks run the same
    machine code and agree to the bit on every device. Two kernels, one compiled with the mask test
    and one without, disagreed on CUDA in a 1,500-step run with the ledger and EPSD rolling, likely
    because CUDA contracts multiplies and adds into FMAs by the code's shape.
    """
    if planes and (plane_count is None or int(plane_count) < 1):
        raise ValueError(f"a contact kernel with planes needs plane_count >= 1, got {plane_count!r}")
    cuda_options = tuple(sorted(dict(cuda_options).items()))
    unknown = {name for name, _ in cuda_options} - set(CUDA_KERNEL_OPTIONS)
    if unknown:
        raise ValueError(f"cuda_options: unknown {sorted(unknown)}; allowed {sorted(CUDA_KERNEL_OPTIONS)}")
    registers = dict(cuda_options).get("cuda_max_registers")
    if registers is not None and not 16 <= int(registers) <= 255:
        raise ValueError(f"cuda_options: cuda_max_registers must be in [16, 255], got {registers!r}")
    track_energy = bool(track_energy)
    report = bool(report)
    return _build_contact_kernel(normal_law, rolling=bool(rolling), planes=bool(planes), track_energy=track_energy,
                                 report=report, rolling_model=rolling_model if rolling else None,
                                 capacity=int(capacity), book_losses=bool(book_losses) and track_energy and not report,
                                 half_pairs=bool(half_pairs), plane_count=int(plane_count) if planes else 0,
                                 unroll_planes=bool(unroll_planes) and bool(planes),
                                 cuda_options=cuda_options, one_particle_material=bool(one_particle_material),
                                 shares_in_records=bool(shares_in_records) and bool(rolling) and not bool(half_pairs),
                                 screen_partners=bool(screen_partners), one_particle_radius=bool(one_particle_radius),
                                 one_particle_kind=bool(one_particle_kind) and bool(one_particle_radius)
                                 and bool(one_particle_material),
                                 quad_rows=bool(quad_rows))


@functools.cache
def _build_contact_kernel(normal_law, *, rolling, planes, track_energy, report, rolling_model, capacity, book_losses,
                          half_pairs, plane_count, unroll_planes, cuda_options, one_particle_material,
                          shares_in_records, screen_partners, one_particle_radius, one_particle_kind,
                          quad_rows):
    """The cached build (arguments normalised by the public factory)."""
    row_columns = capacity
    row_ids = wp.types.vector(length=row_columns, dtype=wp.int32)  # thread-local copy of a row
    row_vectors = wp.types.matrix(shape=(row_columns, 3), dtype=wp.float32)
    response = make_contact_response(normal_law, rolling_model if rolling else None, track_energy and not report)
    epsd = rolling and rolling_model == "epsd"
    stored_energy = make_stored_energy(normal_law, epsd)
    books = track_energy and not report
    neighbor_entry = wp.vec4i if quad_rows else wp.int32  # quad_rows: four row entries a load

    @wp.func
    def merge_column(ids: row_ids, first: int, count: int, partner: int) -> wp.vec2i:
        """(column of ``partner`` among entries ``first`` to ``count - 1`` of a row copy, or -1; the
        first entry not below it). The row ascends, so the scan stops at the first entry not below
        ``partner``; partners that ascend too start each search where the last one stopped, one pass
        over the old row in all (on an H200 this took 1.1-1.4 % off the 1M dense block's step,
        benchmarks/RESULTS.md, 2026-12-24)."""
        column = int(-1)
        k = first
        while k < count:
            if ids[k] >= partner:
                if ids[k] == partner:
                    column = k
                break
            k += 1
        return wp.vec2i(column, k)

    @wp.func
    def column_of(ids: row_ids, first: int, count: int, partner: int) -> int:
        """The column of ``partner`` among entries ``first`` to ``count - 1`` of a row copy, -1 if
        absent (:func:`merge_column`)."""
        return merge_column(ids, first, count, partner)[0]

    @wp.func
    def load_partner(velocity_estimates: wp.array(dtype=wp.vec4), angular_velocity_estimates: wp.array(dtype=wp.vec4),
                     velocities: wp.array(dtype=wp.vec3), angular_velocities: wp.array(dtype=wp.vec3),
                     inv_inertia: wp.array(dtype=float), material: wp.array(dtype=wp.int32),
                     share_count: wp.array(dtype=wp.int32), j: int) -> PartnerRecord:
        """Every load of a touching partner j, side by side: on a GPU the contact waits on these
        gathers' latency (this load order took 2 % off the 1M constant-rolling step on an H100,
        timed in another tree: benchmarks/RESULTS.md, 2026-12-24). m and 1/I, or the cap's share,
        are in the estimate records: two 16-byte loads for four; with one particle material, its
        pair constants are a kernel argument: no load."""
        out = PartnerRecord()
        if wp.static(not one_particle_material):
            out.material = material[j]
        out.estimate = velocity_estimates[j]
        out.spin_estimate = angular_velocity_estimates[j]
        out.velocity = velocities[j]
        out.angular_velocity = angular_velocities[j]
        if wp.static(shares_in_records):
            if wp.static(not one_particle_kind):
                out.inv_inertia = inv_inertia[j]  # (one kind of particle: the kernel's argument)
            out.share = out.spin_estimate[3]
        else:
            out.inv_inertia = out.spin_estimate[3]
            if wp.static(rolling):
                out.share = float(share_count[j])
        return out

    @wp.kernel(enable_backward=False, module="unique", **dict(cuda_options))
    def contact_kernel(
        positions: wp.array(dtype=wp.vec3),
        position_residuals: wp.array(dtype=wp.vec3),
        velocities: wp.array(dtype=wp.vec3),
        angular_velocities: wp.array(dtype=wp.vec3),
        velocity_estimates: wp.array(dtype=wp.vec4),
        angular_velocity_estimates: wp.array(dtype=wp.vec4),
        radius: wp.array(dtype=float),
        mass: wp.array(dtype=float),
        inv_mass: wp.array(dtype=float),
        inv_inertia: wp.array(dtype=float),
        material: wp.array(dtype=wp.int32),
        active: wp.array(dtype=wp.int32),
        pair_properties: wp.array2d(dtype=PairProperties),
        neighbors: wp.array2d(dtype=neighbor_entry),
        share_count: wp.array(dtype=wp.int32),
        contact_other_in: wp.array2d(dtype=wp.int32),
        contact_spring_in: wp.array2d(dtype=wp.vec3),
        contact_rolling_in: wp.array2d(dtype=wp.vec3),
        contact_count_in: wp.array(dtype=wp.int32),
        contact_other_out: wp.array2d(dtype=wp.int32),
        contact_spring_out: wp.array2d(dtype=wp.vec3),
        contact_rolling_out: wp.array2d(dtype=wp.vec3),
        contact_count_out: wp.array(dtype=wp.int32),
        plane_point: wp.array(dtype=wp.vec3),
        plane_point_residuals: wp.array(dtype=wp.vec3),
        plane_normal: wp.array(dtype=wp.vec3),
        plane_material: wp.array(dtype=wp.int32),
        plane_mask: wp.array(dtype=wp.int32),
        gravity: wp.vec3,
        dt: float,
        overlap_limit: float,
        forces: wp.array(dtype=wp.vec3),
        torques: wp.array(dtype=wp.vec3),
        losses: wp.array(dtype=LossTerms),
        dissipated: wp.array(dtype=wp.vec3d),
        alarms: wp.array(dtype=wp.int32),
        lower_contacts: wp.array(dtype=wp.int32),
        report_overlap: wp.array2d(dtype=float),
        report_normal_force: wp.array2d(dtype=wp.vec3),
        report_tangential_force: wp.array2d(dtype=wp.vec3),
        report_elastic_energy: wp.array2d(dtype=float),
        summary: ContactSummary,
        particle_pair: PairProperties,
        particle_radius: float,
        kind_mass: float,
        kind_inv_inertia: float,
    ):
        i = wp.tid()
        if active[i] == 0:
            contact_count_out[i] = 0  # a slot a factory refills starts without history
            return
        xi = positions[i]
        xi_low = position_residuals[i]
        scale_i = float(0.0)  # the partner screen's scale [m]: the centre's largest coordinate
        if wp.static(screen_partners):
            scale_i = wp.max(wp.max(wp.abs(xi[0]), wp.abs(xi[1])), wp.abs(xi[2]))
        screen_limit_i = float(0.0)  # the screen's limit [m^2] (screen_limit), once a thread with one radius
        vi = velocities[i]
        wi = angular_velocities[i]
        estimate_i = velocity_estimates[i]
        spin_estimate_i = angular_velocity_estimates[i]
        vi_est = record_vector(estimate_i)
        wi_est = record_vector(spin_estimate_i)
        ri = radius[i]
        mi = mass[i]
        inv_ii = inv_inertia[i]
        if wp.static(screen_partners and one_particle_radius):
            screen_limit_i = screen_limit(ri + particle_radius, scale_i)
        mat_i = material[i]
        # i's own terms of the pair quantities below, once per particle instead of per contact
        inv_mi = 1.0 / mi
        lever_inv_inertia_i = ri * ri * inv_ii  # r_i^2 / I_i [1/kg]
        inv_rolling_inertia_i = float(0.0)
        if wp.static(epsd):
            inv_rolling_inertia_i = inverse_rolling_inertia(inv_ii, mi, ri)
        # one kind of particle: the pair quantities of every particle contact, once per thread
        kind_r_eff = float(0.0)
        kind_m_eff = float(0.0)
        kind_m_t = float(0.0)
        if wp.static(one_particle_kind):
            kind_r_eff = ri * particle_radius / (ri + particle_radius)
            kind_m_eff = mi * kind_mass / (mi + kind_mass)
            kind_m_t = 1.0 / (inv_mi + 1.0 / kind_mass + lever_inv_inertia_i
                              + particle_radius * particle_radius * kind_inv_inertia)
        force = wp.vec3(0.0)
        torque = wp.vec3(0.0)
        terms = LossTerms()
        if wp.static(half_pairs and not report):
            # the reactions of the contacts with lower partners, added by their (earlier) threads
            force = forces[i]
            torque = torques[i]
            if wp.static(track_energy):
                terms = losses[i]
        deepest = float(0.0)
        capacity = contact_other_out.shape[1]
        plane_id = positions.shape[0]  # plane p's contacts are listed as partner plane_id + p
        # the contacts it had in the last step, at least one: this one (count_row_contacts)
        share_i = float(0.0)
        if wp.static(shares_in_records):
            share_i = wp.max(spin_estimate_i[3], 1.0)
        elif wp.static(rolling):
            share_i = float(wp.max(share_count[i], 1))
        # the old row (particles ascending, then planes ascending), copied before the new one is
        # written over it (in place)
        old_count = wp.min(contact_count_in[i], wp.static(row_columns))
        old_ids = row_ids()
        old_springs = row_vectors()
        old_planes = old_count  # the old row's first plane entry (particles ascend first, then planes)
        for k in range(old_count):
            old_ids[k] = contact_other_in[i, k]
            old_springs[k] = contact_spring_in[i, k]
            if old_planes == old_count and old_ids[k] >= plane_id:
                old_planes = k
        if wp.static(epsd):
            old_rolling = row_vectors()
            for k in range(old_count):
                old_rolling[k] = contact_rolling_in[i, k]
        count = int(0)
        overflow = int(0)  # contacts that did not fit the row
        old_cursor = int(0)  # the old row's first entry not below the last touching partner (both ascend)
        if wp.static(books):
            # contacts with particles of the last step that end in this one: their springs' energy
            # leaves the books' elastic energy, so it is booked as lost (half per side of the pair).
            # A contact continues where the pair loop below finds it touching (the same overlap,
            # computed alike; a row too short for it raises the overflow alarm, and the chunk is
            # run again); booked here, before that loop, with few other values live (on CUDA the
            # same booking after the loop took 66 more registers a thread). Planes: in their loop.
            for k in range(old_planes):
                j = old_ids[k]
                rj = particle_radius
                if wp.static(not one_particle_radius):
                    rj = radius[j]
                d = centre_offset(positions[j], position_residuals[j], xi, xi_low)
                dist = wp.length(d)
                if not (ri + rj - dist > 0.0 and dist > 0.0):
                    overlap_before = ri + rj - wp.length(d - dt * (velocities[j] - vi))
                    rolling_old = wp.vec3(0.0)
                    if wp.static(epsd):
                        rolling_old = wp.vec3(old_rolling[k])
                    ended_props = particle_pair
                    if wp.static(not one_particle_material):
                        ended_props = pair_properties[mat_i, material[j]]
                    lost = wp.static(stored_energy)(overlap_before, ri * rj / (ri + rj), mi * mass[j] / (mi + mass[j]),
                                                    ended_props, wp.vec3(old_springs[k]), rolling_old,
                                                    2.0 * ri * rj / (ri + rj))
                    terms.stored_tangential = terms.stored_tangential - 0.5 * lost[0]
                    terms.stored_rolling = terms.stored_rolling - 0.5 * lost[1]
                    if wp.static(half_pairs):
                        # j's share (its row does not hold the pair)
                        terms_j = losses[j]
                        terms_j.stored_tangential = terms_j.stored_tangential - 0.5 * lost[0]
                        terms_j.stored_rolling = terms_j.stored_rolling - 0.5 * lost[1]
                        losses[j] = terms_j

        quad = wp.vec4i(-1)  # with quad_rows: the row entries s .. s + 3 still to visit, in order
        for s in range(neighbors.shape[1] * wp.static(4 if quad_rows else 1)):
            j = int(-1)
            if wp.static(quad_rows):
                if (s & 3) == 0:
                    quad = neighbors[i, s >> 2]
                j = quad[0]
                quad = wp.vec4i(quad[1], quad[2], quad[3], -1)
            else:
                j = neighbors[i, s]
            if j < 0:
                break  # the row's end (neighbors.EMPTY)
            if wp.static(half_pairs):
                if j < i:
                    continue  # evaluated by j's thread
            xj = positions[j]
            rj = particle_radius  # with one particle radius: no load
            if wp.static(not one_particle_radius):
                rj = radius[j]
            partner = PartnerRecord()
            if wp.static(screen_partners):
                d_float = xj - xi
                limit = screen_limit_i
                if wp.static(not one_particle_radius):
                    limit = screen_limit(ri + rj, scale_i)
                if wp.dot(d_float, d_float) > limit:
                    continue  # not touching: neither its residual nor its records are loaded
                # nearly every partner past the screen touches: its records are loaded beside its residual
                partner = wp.static(load_partner)(velocity_estimates, angular_velocity_estimates, velocities,
                                                  angular_velocities, inv_inertia, material, share_count, j)
            d = centre_offset(xj, position_residuals[j], xi, xi_low)
            dist = wp.length(d)
            overlap = ri + rj - dist
            if overlap > 0.0 and dist > 0.0 and count < capacity:
                n = d / dist
                if wp.static(not screen_partners):
                    partner = wp.static(load_partner)(velocity_estimates, angular_velocity_estimates, velocities,
                                                      angular_velocities, inv_inertia, material, share_count, j)
                mat_j = partner.material
                vj = partner.velocity
                wj = partner.angular_velocity
                share_j = partner.share
                inv_ij = partner.inv_inertia
                mj = partner.estimate[3]
                if wp.static(one_particle_kind):
                    inv_ij = kind_inv_inertia
                    mj = kind_mass
                v_j_est = record_vector(partner.estimate)
                w_j_est = record_vector(partner.spin_estimate)
                props = particle_pair
                if wp.static(not one_particle_material):
                    props = pair_properties[mat_i, mat_j]
                lever_i = n * (ri - 0.5 * overlap)
                lever_j = n * (-(rj - 0.5 * overlap))
                # mid-step velocities move the springs, end-of-step estimates drive the dashpots
                v_mid = vi + wp.cross(wi, lever_i) - vj - wp.cross(wj, lever_j)
                v_rel = vi_est + wp.cross(wi_est, lever_i) - v_j_est - wp.cross(w_j_est, lever_j)
                r_eff = kind_r_eff
                m_eff = kind_m_eff
                m_t = kind_m_t
                if wp.static(not one_particle_kind):
                    r_eff = ri * rj / (ri + rj)
                    m_eff = mi * mj / (mi + mj)
                    m_t = 1.0 / (inv_mi + 1.0 / mj + lever_inv_inertia_i + rj * rj * inv_ij)
                found = merge_column(old_ids, old_cursor, old_planes, j)
                old = found[0]  # this contact's column in the old row, -1 if new
                old_cursor = found[1]
                spring_old = wp.vec3(0.0)
                rolling_old = wp.vec3(0.0)
                if old >= 0:
                    spring_old = wp.vec3(old_springs[old])
                    if wp.static(epsd):
                        rolling_old = wp.vec3(old_rolling[old])
                overlap_before = overlap
                if wp.static(track_energy and not report):
                    # the overlap of the previous step (positions moved by dt * velocities)
                    overlap_before = ri + rj - wp.length(d - dt * (vj - vi))
                rolling_cap = float(0.0)
                rolling_inertia = float(0.0)
                if wp.static(rolling):
                    # each body shares its (constant-law) cap among its contacts
                    rolling_cap = inv_ii * share_i + inv_ij * wp.max(share_j, 1.0)
                    if wp.static(epsd):
                        # Ai et al. 2011, eq. 20: 1/I_r = 1/(I_i + m_i r_i^2) + 1/(I_j + m_j r_j^2)
                        rolling_inertia = 1.0 / (inv_rolling_inertia_i + inverse_rolling_inertia(inv_ij, mj, rj))
                c = wp.static(response)(overlap, overlap_before, n, lever_i, v_mid, v_rel, wi - wj, wi_est - w_j_est,
                                        r_eff, m_eff, m_t, props, spring_old, rolling_old, 2.0 * r_eff, rolling_cap,
                                        rolling_inertia, dt)
                force = force + c.normal_force + c.tangential_force
                torque = torque + c.torque
                if wp.static(report):
                    if report_overlap.shape[1] > 0:
                        write_report_row(report_overlap, report_normal_force, report_tangential_force,
                                         report_elastic_energy, i, count, overlap, c)
                    if summary.deepest.shape[0] > 0:
                        depth = overlap / wp.min(ri, rj)
                        summarize_contact(summary, i, j, depth, overlap, c.elastic_energy, i < j, 0.5)
                        if wp.static(half_pairs):
                            summarize_contact(summary, j, i, depth, overlap, c.elastic_energy, False, 0.5)  # j's side
                else:
                    if wp.static(track_energy):
                        # each side books the work done on its own body, and half of what the
                        # pair's springs stored
                        terms = add_loss_terms(terms, c, lever_i, 0.5)
                    if wp.static(half_pairs):
                        # the reaction on j (> i: its thread has not run yet); the overlap alarm
                        # keeps the lowest index, i, as when j also saw this contact
                        forces[j] = forces[j] - (c.normal_force + c.tangential_force)
                        torques[j] = torques[j] - (wp.cross(lever_j, c.tangential_force) + c.rolling_torque)
                        if wp.static(track_energy):
                            losses[j] = add_reaction_loss_terms(losses[j], c, lever_j, 0.5)
                    deepest = wp.max(deepest, overlap / wp.min(ri, rj))
                contact_other_out[i, count] = j
                if wp.static(not report):
                    contact_spring_out[i, count] = c.spring
                    if wp.static(epsd):
                        contact_rolling_out[i, count] = c.rolling_spring
                count += 1
                if wp.static(half_pairs):
                    lower_contacts[j] = lower_contacts[j] + 1  # j's row would hold it in the full layout
            elif overlap > 0.0 and count >= capacity:
                overflow += 1
                if wp.static(half_pairs):
                    lower_contacts[j] = lower_contacts[j] + 1
        if wp.static(planes):
            # plane contacts follow the particle contacts in the same row
            near_planes = int(-1)  # one bit a plane: those that may touch (every plane without masks)
            if plane_mask.shape[0] > 0:
                near_planes = plane_mask[i]
            for p in range(wp.static(plane_count) if wp.static(unroll_planes) else plane_point.shape[0]):
                if p < 32:  # masks are kept for at most 32 planes (MAX_MASKED_PLANES)
                    if ((near_planes >> p) & 1) == 0:
                        continue  # farther than r + skin / 2: no contact now or in the last step
                pn = plane_normal[p]
                gap = plane_gap(xi, xi_low, plane_point[p], plane_point_residuals[p], pn)
                overlap = ri - gap
                old = column_of(old_ids, old_planes, old_count, plane_id + p)  # -1 if the plane was not touched
                spring_old = wp.vec3(0.0)
                rolling_old = wp.vec3(0.0)
                if old >= 0:
                    spring_old = wp.vec3(old_springs[old])
                    if wp.static(epsd):
                        rolling_old = wp.vec3(old_rolling[old])
                if overlap > 0.0:
                    n = -pn
                    props = pair_properties[mat_i, plane_material[p]]
                    lever_i = n * gap
                    v_mid = vi + wp.cross(wi, lever_i)
                    v_rel = vi_est + wp.cross(wi_est, lever_i)
                    overlap_before = overlap
                    if wp.static(track_energy and not report):
                        overlap_before = ri - (gap - dt * wp.dot(vi, pn))
                    rolling_inertia = float(0.0)
                    if wp.static(epsd):
                        rolling_inertia = 1.0 / inv_rolling_inertia_i  # Ai et al. 2011, eq. 20, against a wall
                    c = wp.static(response)(overlap, overlap_before, n, lever_i, v_mid, v_rel, wi, wi_est, ri, mi,
                                            1.0 / (inv_mi + lever_inv_inertia_i), props, spring_old,
                                            rolling_old, ri, inv_ii * share_i, rolling_inertia, dt)
                    force = force + c.normal_force + c.tangential_force
                    torque = torque + c.torque
                    if count < capacity:
                        contact_other_out[i, count] = plane_id + p
                        if wp.static(report):
                            if report_overlap.shape[1] > 0:
                                write_report_row(report_overlap, report_normal_force, report_tangential_force,
                                                 report_elastic_energy, i, count, overlap, c)
                        else:
                            contact_spring_out[i, count] = c.spring
                            if wp.static(epsd):
                                contact_rolling_out[i, count] = c.rolling_spring
                        count += 1
                    else:
                        overflow += 1
                    if wp.static(report):
                        if summary.deepest.shape[0] > 0:
                            summarize_contact(summary, i, plane_id + p, overlap / ri, overlap, c.elastic_energy, True,
                                              1.0)
                    else:
                        if wp.static(track_energy):
                            terms = add_loss_terms(terms, c, lever_i, 1.0)
                        deepest = wp.max(deepest, overlap / ri)
                else:
                    if wp.static(not report):
                        if wp.static(books):
                            if old >= 0:
                                # an ending contact: its springs' energy is booked as lost
                                lost = wp.static(stored_energy)(ri - (gap - dt * wp.dot(vi, pn)), ri, mi,
                                                                pair_properties[mat_i, plane_material[p]],
                                                                spring_old, rolling_old, ri)
                                terms.stored_tangential = terms.stored_tangential - lost[0]
                                terms.stored_rolling = terms.stored_rolling - lost[1]

        needed = count + overflow  # the columns of this particle's full row
        if wp.static(half_pairs):
            needed = needed + lower_contacts[i]  # as the full layout holds it: the same limit on every device
        if needed > capacity:  # also from a report: the next watchdog check stops the run
            wp.atomic_max(alarms, ALARM_CONTACT_OVERFLOW, needed)
        contact_count_out[i] = count
        if wp.static(not report):
            forces[i] = force
            torques[i] = torque
            if wp.static(book_losses):
                if dt > 0.0:
                    # the velocities the second half kick gives this particle (integrate_kick)
                    v_end = vi + (0.5 * dt) * acceleration(force, inv_mass[i], gravity)
                    w_end = wi + (0.5 * dt) * (torque * inv_ii)
                    dissipated[i] = dissipated[i] + step_losses(terms, v_end, w_end, dt)
            elif wp.static(track_energy):
                losses[i] = terms  # booked after the second half kick (book_contact_losses)
            if deepest > overlap_limit:
                wp.atomic_min(alarms, ALARM_OVERLAP, i)

    return contact_kernel
