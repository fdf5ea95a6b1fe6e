"""Time integration: velocity Verlet (kick-drift-kick), as LAMMPS's nve/sphere does.

Contact forces are evaluated at the drifted positions with the half-step velocities.
"""

import functools

import warp as wp

from .alarms import ALARM_UNSTABLE
from .insertion import mechanical_energy, remove_particle, removal_bin, sphere_rotational_energy
from .neighbors import clear_cells_strided, insert_into_cell
from .types import LossTerms


@wp.func
def acceleration(force: wp.vec3, inv_mass: float, gravity: wp.vec3) -> wp.vec3:
    """f / m + g [m/s^2]; a fixed particle (inverse mass 0) feels no gravity either."""
    g = gravity
    if inv_mass == 0.0:
        g = wp.vec3(0.0)
    return force * inv_mass + g


@wp.func
def runaway(x: wp.vec3, v: wp.vec3, w: wp.vec3, speed_limit: float) -> bool:
    """Whether a body at x [m] moving at v [m/s], spinning at w [rad/s] is non-finite or faster
    than ``speed_limit`` [m/s] (the watchdog's instability test). One finiteness test of the sum
    of the nine components' magnitudes (a NaN or an infinity in any makes it non-finite) and the
    squared speed against the squared limit: on Warp's CPU this cuts the second kick by a third
    against nine component tests and a square root (20 -> 13 ns a particle in the dense block of
    benchmarks/bench_settling.py)."""
    size = (wp.abs(x[0]) + wp.abs(x[1]) + wp.abs(x[2]) + wp.abs(v[0]) + wp.abs(v[1]) + wp.abs(v[2])
            + wp.abs(w[0]) + wp.abs(w[1]) + wp.abs(w[2]))
    return not wp.isfinite(size) or wp.dot(v, v) > speed_limit * speed_limit


@wp.func
def compensated_drift(positions: wp.array(dtype=wp.vec3), position_residuals: wp.array(dtype=wp.vec3), i: int,
                      displacement: wp.vec3) -> wp.vec3:
    """positions[i] += displacement [m] with Fast2Sum: the float32 round-off is kept in
    position_residuals[i], so steps far smaller than the spacing of float32 numbers at x (stiff
    steel at rest; scenes 1 km from the origin) are not lost or biased. Returns the new position."""
    x = positions[i]
    y = position_residuals[i] + displacement
    t = x + y
    position_residuals[i] = y - (t - x)
    positions[i] = t
    return t


@wp.func
def estimate_record(velocity: wp.vec3, value: float) -> wp.vec4:
    """A velocity estimate and a value of its body that the contact kernels read with it, in one
    16-byte record: (v_est [m/s], m [kg], the mass m* uses: a clump sphere's is its clump's) and
    (omega_est [rad/s], 1/I [1/(kg m^2)], or with rolling friction on full contact rows the rolling
    caps' share: the contacts of the last step). A contact kernel reads a partner's two records in
    two aligned loads instead of four scalar and vector ones (the 1M dense block's contact kernel
    waits on its partners' loads: benchmarks/RESULTS.md, 2026-12-24, twenty-first session)."""
    return wp.vec4(velocity[0], velocity[1], velocity[2], value)


@wp.func
def record_vector(record: wp.vec4) -> wp.vec3:
    """The velocity of an estimate record (:func:`estimate_record`)."""
    return wp.vec3(record[0], record[1], record[2])


@wp.func
def with_record_value(record: wp.vec4, value: float) -> wp.vec4:
    """An estimate record (:func:`estimate_record`) with its fourth component set to ``value``."""
    return estimate_record(record_vector(record), value)


@wp.kernel(enable_backward=False)
def estimates_at_rest(
    velocities: wp.array(dtype=wp.vec3),
    angular_velocities: wp.array(dtype=wp.vec3),
    mass: wp.array(dtype=float),
    inv_inertia: wp.array(dtype=float),
    velocity_estimates: wp.array(dtype=wp.vec4),
    angular_velocity_estimates: wp.array(dtype=wp.vec4),
):
    """Estimate records of the velocities themselves (an evaluation without a step, dt = 0), with
    ``mass`` [kg] (a clump sphere's: its clump's) and 1/I."""
    i = wp.tid()
    velocity_estimates[i] = estimate_record(velocities[i], mass[i])
    angular_velocity_estimates[i] = estimate_record(angular_velocities[i], inv_inertia[i])


@functools.cache
def make_kick_drift_kernel(removal: bool, finish_previous: bool = False, shares: bool = False,
                           orientations: bool = True):
    """Build the kick-drift kernel; ``removal`` compiles in the domain-box and sink test of
    free spheres right after their drift (no launch of its own: clumps go whole, by their centre
    of mass, in :func:`warpdem.kernels.insertion.remove_bodies`); ``finish_previous`` first gives
    each particle the previous step's second half kick (:func:`second_half_kick`, as
    :func:`integrate_kick` gives it, with the same arguments), so that consecutive steps take one
    launch fewer; ``shares`` compiles in the copy of each particle's contact count of the last
    step into the rolling caps' shares, the angular estimate records' fourth component
    (:func:`~warpdem.kernels.contacts.count_row_contacts` on full rows, one launch fewer a step);
    ``orientations`` False leaves the orientations as they are (no quaternion read or written: a
    lone sphere's orientation enters no force)."""

    integrate_orientations = bool(orientations)

    @wp.kernel(enable_backward=False, module="unique")
    def integrate_kick_drift(
        positions: wp.array(dtype=wp.vec3),
        position_residuals: wp.array(dtype=wp.vec3),
        velocities: wp.array(dtype=wp.vec3),
        angular_velocities: wp.array(dtype=wp.vec3),
        orientations: wp.array(dtype=wp.quat),
        forces: wp.array(dtype=wp.vec3),
        torques: wp.array(dtype=wp.vec3),
        inv_mass: wp.array(dtype=float),
        inv_inertia: wp.array(dtype=float),
        active: wp.array(dtype=wp.int32),
        gravity: wp.vec3,
        dt: float,
        velocity_estimates: wp.array(dtype=wp.vec4),
        angular_velocity_estimates: wp.array(dtype=wp.vec4),
        time: wp.array(dtype=wp.float64),
        reference_positions: wp.array(dtype=wp.vec3),
        max_displacement_squared: float,
        rebuild_flag: wp.array(dtype=wp.int32),
        mass: wp.array(dtype=float),
        sphere_body: wp.array(dtype=wp.int32),
        domain_lower: wp.vec3,
        domain_upper: wp.vec3,
        sink_lower: wp.array(dtype=wp.vec3),
        sink_upper: wp.array(dtype=wp.vec3),
        park_spacing: float,
        removed_count: wp.array(dtype=wp.int32),
        removed_mass: wp.array(dtype=wp.float64),
        removed_energy: wp.array(dtype=wp.float64),
        cell_head: wp.array(dtype=wp.int32),
        cell_next: wp.array(dtype=wp.int32),
        inv_cell: float,
        speed_limit: float,
        alarms: wp.array(dtype=wp.int32),
        losses: wp.array(dtype=LossTerms),
        dissipated: wp.array(dtype=wp.vec3d),
        wall_forces: wp.array(dtype=wp.vec3),
        wall_torques: wp.array(dtype=wp.vec3),
        wall_losses: wp.array(dtype=LossTerms),
        contact_count: wp.array(dtype=wp.int32),
        contact_columns: int,
    ):
        """First half kick of v and omega with the last forces, then a full drift of x and q.

        Also writes v and omega extrapolated to the end of the step with the last accelerations
        (v_n + dt a_n). Dashpots use them, which keeps velocity-dependent forces second order in dt
        and the dissipated energy consistent with the kinetic energy the kicks remove. They are
        written as estimate records (:func:`estimate_record`), with m and 1/I (or the share) beside
        them (a clump sphere's velocities are written again by the clumps' placement, which keeps
        these fourth components).

        Folded in so that a step needs fewer launches: thread 0 advances the device clock
        ``time[0]`` [s] by dt (if ``time`` is not empty); with removal compiled in, a free sphere
        (``sphere_body[i] < 0`` or the array empty) whose drifted centre left the domain box (bin
        0) or entered sink k (bin k + 1) is deactivated, parked, and counted with its mass [kg] in
        that bin, with the energy it had at the start of the step in ``removed_energy`` [J]
        (:func:`warpdem.kernels.insertion.remove_particle`);
        with ``reference_positions`` not empty, ``rebuild_flag[0]`` is set when a particle
        moved more than sqrt(``max_displacement_squared``) [m] since the last neighbour build;
        with ``cell_head`` not empty, each particle still active is pushed onto the neighbour
        cell list at its drifted position (cells of width 1 / ``inv_cell`` [m]). With
        ``finish_previous`` compiled in, the previous step's second half kick comes first (its
        arguments from ``speed_limit`` on are :func:`integrate_kick`'s; the other kernel ignores them).
        With ``shares`` compiled in and ``contact_count`` not empty, the angular estimate record's
        fourth component gets min(``contact_count[i]``, ``contact_columns``), the contacts particle
        i's full contact row holds from the last step (the rolling caps' share; 0 for a slot not
        active after the drift), before the contact kernel rewrites the rows; else it gets 1/I.
        """
        i = wp.tid()
        if i == 0 and time.shape[0] > 0:
            time[0] = time[0] + wp.float64(dt)
        copy_shares = False
        if wp.static(shares):
            copy_shares = contact_count.shape[0] > 0
        if active[i] == 0:
            if copy_shares:
                angular_velocity_estimates[i] = with_record_value(angular_velocity_estimates[i], 0.0)
            return
        # the angular record's fourth component: the rolling caps' share where copied, else 1/I
        spin_record = inv_inertia[i]
        if copy_shares:
            spin_record = float(wp.min(contact_count[i], contact_columns))
        f = forces[i]
        tau = torques[i]
        v_start = velocities[i]
        w_start = angular_velocities[i]
        if wp.static(finish_previous):
            f, tau = wall_summed_loads(i, forces, torques, wall_forces, wall_torques)
            v_start, w_start = second_half_kick(i, v_start, w_start, f, tau, positions[i], inv_mass[i], inv_inertia[i],
                                                gravity, dt, speed_limit, alarms, losses, dissipated, wall_losses)
        a = acceleration(f, inv_mass[i], gravity)
        alpha = tau * inv_inertia[i]
        v = v_start + (0.5 * dt) * a
        w = w_start + (0.5 * dt) * alpha
        velocities[i] = v
        angular_velocities[i] = w
        velocity_estimates[i] = estimate_record(v + (0.5 * dt) * a, mass[i])
        angular_velocity_estimates[i] = estimate_record(w + (0.5 * dt) * alpha, spin_record)
        t = compensated_drift(positions, position_residuals, i, dt * v)
        if wp.static(integrate_orientations):
            q = orientations[i]
            dq = wp.quat(w[0], w[1], w[2], 0.0) * q
            orientations[i] = wp.normalize(q + dq * (0.5 * dt))
        if wp.static(removal):
            free = True
            if sphere_body.shape[0] > 0:
                free = sphere_body[i] < 0
            if free:
                where = removal_bin(t, domain_lower, domain_upper, sink_lower, sink_upper)
                if where >= 0:
                    # its energy as the ledger last counted it: at the start of the step (the drift
                    # undone in float64: the centre to float32 round-off of dt v)
                    x_start = wp.vec3d(t) + wp.vec3d(position_residuals[i]) - wp.float64(dt) * wp.vec3d(v)
                    inertia = wp.where(inv_inertia[i] > 0.0, 1.0 / inv_inertia[i], 0.0)
                    energy = mechanical_energy(mass[i], sphere_rotational_energy(inertia, w_start), v_start, x_start,
                                               gravity)
                    remove_particle(i, where, positions, velocities, angular_velocities, forces, torques, mass,
                                    active, park_spacing, removed_count, removed_mass, energy, removed_energy)
                    if copy_shares:
                        angular_velocity_estimates[i] = with_record_value(angular_velocity_estimates[i], 0.0)
                    return
        if cell_head.shape[0] > 0:
            insert_into_cell(i, t, inv_cell, cell_head, cell_next)
        if reference_positions.shape[0] > 0:
            d = t - reference_positions[i]
            if wp.dot(d, d) > max_displacement_squared:
                rebuild_flag[0] = 1

    return integrate_kick_drift


@wp.func
def step_losses(t: LossTerms, v: wp.vec3, w: wp.vec3, dt: float) -> wp.vec3d:
    """(normal damping, sliding, rolling) losses of one step [J] from a particle's loss terms
    and the velocity v [m/s] and spin w [rad/s] it ends the step with (see :class:`LossTerms`):
    minus the work of each channel's forces, plus the walls' work, minus what the springs stored."""
    normal = -(wp.dot(t.normal_force, v) - t.wall_power[0]) * dt  # the normal forces pass through the centre
    sliding = -(wp.dot(t.tangential_force, v) + wp.dot(t.tangential_torque, w) - t.wall_power[1]) * dt \
        - t.stored_tangential
    rolling = -(wp.dot(t.rolling_torque, w) - t.wall_power[2]) * dt - t.stored_rolling
    return wp.vec3d(wp.float64(normal), wp.float64(sliding), wp.float64(rolling))


@wp.func
def loss_terms_sum(a: LossTerms, b: LossTerms) -> LossTerms:
    """The loss terms of two sets of contacts of one particle (field by field)."""
    t = LossTerms()
    t.normal_force = a.normal_force + b.normal_force
    t.tangential_force = a.tangential_force + b.tangential_force
    t.tangential_torque = a.tangential_torque + b.tangential_torque
    t.rolling_torque = a.rolling_torque + b.rolling_torque
    t.wall_power = a.wall_power + b.wall_power
    t.stored_tangential = a.stored_tangential + b.stored_tangential
    t.stored_rolling = a.stored_rolling + b.stored_rolling
    return t


@wp.func
def wall_summed_loads(i: int, forces: wp.array(dtype=wp.vec3), torques: wp.array(dtype=wp.vec3),
                      wall_forces: wp.array(dtype=wp.vec3), wall_torques: wp.array(dtype=wp.vec3)):
    """Particle i's force [N] and torque [N m] from every contact: with ``wall_forces`` not empty
    (a mesh kernel built ``apart`` wrote the mesh contacts' rows of their own) the sums, stored
    back, so that the state's forces and torques hold every contact's."""
    f = forces[i]
    tau = torques[i]
    if wall_forces.shape[0] > 0:
        f = f + wall_forces[i]
        tau = tau + wall_torques[i]
        forces[i] = f
        torques[i] = tau
    return f, tau


@wp.func
def second_half_kick(i: int, v: wp.vec3, w: wp.vec3, f: wp.vec3, tau: wp.vec3, position: wp.vec3, inv_mass: float,
                     inv_inertia: float, gravity: wp.vec3, dt: float, speed_limit: float,
                     alarms: wp.array(dtype=wp.int32), losses: wp.array(dtype=LossTerms),
                     dissipated: wp.array(dtype=wp.vec3d), wall_losses: wp.array(dtype=LossTerms)):
    """The second half kick of particle i, from the mid-step velocity v [m/s] and spin w [rad/s]
    with the step's force f [N] and torque tau [N m]; returns the velocity and spin the step ends
    with. With ``losses`` not empty, books the step's contact losses into ``dissipated`` [J] (and
    ``wall_losses``' if not empty, see :func:`step_losses`); flags i in ``alarms`` where it is
    non-finite or faster than ``speed_limit`` [m/s] at ``position`` [m]."""
    v_end = v + (0.5 * dt) * acceleration(f, inv_mass, gravity)
    w_end = w + (0.5 * dt) * (tau * inv_inertia)
    if losses.shape[0] > 0:
        terms = losses[i]
        if wall_losses.shape[0] > 0:
            terms = loss_terms_sum(terms, wall_losses[i])
        dissipated[i] = dissipated[i] + step_losses(terms, v_end, w_end, dt)
    if runaway(position, v_end, w_end, speed_limit):
        wp.atomic_min(alarms, ALARM_UNSTABLE, i)
    return v_end, w_end


@wp.kernel(enable_backward=False)
def add_wall_loads(
    forces: wp.array(dtype=wp.vec3),
    torques: wp.array(dtype=wp.vec3),
    losses: wp.array(dtype=LossTerms),
    active: wp.array(dtype=wp.int32),
    wall_forces: wp.array(dtype=wp.vec3),
    wall_torques: wp.array(dtype=wp.vec3),
    wall_losses: wp.array(dtype=LossTerms),
):
    """Add the mesh contacts' rows of their own (a mesh kernel built ``apart``) to the particle
    contacts' forces [N], torques [N m] and loss terms, where no kick follows to do it (the first
    evaluation)."""
    i = wp.tid()
    if active[i] == 0:
        return
    forces[i] = forces[i] + wall_forces[i]
    torques[i] = torques[i] + wall_torques[i]
    if wall_losses.shape[0] > 0:
        losses[i] = loss_terms_sum(losses[i], wall_losses[i])


@wp.kernel(enable_backward=False)
def integrate_kick(
    positions: wp.array(dtype=wp.vec3),
    velocities: wp.array(dtype=wp.vec3),
    angular_velocities: wp.array(dtype=wp.vec3),
    forces: wp.array(dtype=wp.vec3),
    torques: wp.array(dtype=wp.vec3),
    inv_mass: wp.array(dtype=float),
    inv_inertia: wp.array(dtype=float),
    active: wp.array(dtype=wp.int32),
    gravity: wp.vec3,
    dt: float,
    speed_limit: float,
    alarms: wp.array(dtype=wp.int32),
    cell_head: wp.array(dtype=wp.int32),
    threads: int,
    losses: wp.array(dtype=LossTerms),
    dissipated: wp.array(dtype=wp.vec3d),
    wall_forces: wp.array(dtype=wp.vec3),
    wall_torques: wp.array(dtype=wp.vec3),
    wall_losses: wp.array(dtype=LossTerms),
):
    """Second half kick with the new forces; flags the first particle that is non-finite or too fast.

    With ``cell_head`` not empty, also empties the neighbour cell list's buckets (filled by the
    drift kernel of the same step, read by the neighbour rows since), thread t of the launch's
    ``threads`` the buckets t, t + threads, ... (the launch may cover fewer threads than there are
    slots: ``NeighborSearch.span``). With ``losses`` not empty,
    also books the step's contact losses into ``dissipated`` [J] with the velocities the kick
    gives (as ``book_contact_losses`` does in a launch of its own; see :func:`step_losses`).
    With ``wall_forces`` not empty (a mesh kernel built ``apart`` wrote the mesh contacts' rows
    of their own), first adds them, ``wall_torques`` and ``wall_losses`` (if not empty) to the
    particle contacts', and stores the sums: the state's forces and torques hold every contact's.
    """
    i = wp.tid()
    if cell_head.shape[0] > 0:
        clear_cells_strided(i, threads, cell_head)
    if active[i] == 0:
        return
    f, tau = wall_summed_loads(i, forces, torques, wall_forces, wall_torques)
    v, w = second_half_kick(i, velocities[i], angular_velocities[i], f, tau, positions[i], inv_mass[i], inv_inertia[i],
                            gravity, dt, speed_limit, alarms, losses, dissipated, wall_losses)
    velocities[i] = v
    angular_velocities[i] = w
