"""Contact force kernels, built by a cached factory from what the scene contains.

One thread per particle gathers the forces of all its contacts (no atomics: deterministic).
A particle pair is therefore evaluated twice, once from each side, and each side keeps its
own copy of the tangential history in its contact row. Features the scene does not use
(rolling friction, planes, energy bookkeeping) are removed at compile time with ``wp.static``.

Contact rows: ``contact_other[i, k]`` is the partner of the k-th contact of particle i and
``contact_spring[i, k]`` its tangential displacement [m]. The rows are double-buffered
(read from ``*_in``, written to ``*_out``) because a row is rebuilt from the neighbour list.
Plane contacts keep their history in ``plane_spring[i, p]``.
"""

import functools

import warp as wp

from .normal import limit_damping
from .rolling import rolling_resistance_torque
from .tangential import tangential_spring_force
from .types import PairProperties

from .alarms import ALARM_CONTACT_OVERFLOW, ALARM_OVERLAP


@wp.func
def find_spring(other: int, row: int, ids: wp.array2d(dtype=wp.int32), springs: wp.array2d(dtype=wp.vec3), count: int) -> wp.vec3:
    """The stored tangential displacement of the contact with ``other`` in ``row``, or zero if new."""
    for k in range(count):
        if ids[row, k] == other:
            return springs[row, k]
    return wp.vec3(0.0)


@functools.cache
def make_contact_kernel(normal_law, *, rolling: bool, planes: bool, track_energy: bool, report: bool):
    """Build the contact kernel for one normal law and one set of scene features.

    Args:
        normal_law: a ``@wp.func`` from :mod:`warpdem.kernels.normal`.
        rolling: compile the rolling-friction torque in.
        planes: compile sphere-plane contacts in.
        track_energy: accumulate the energy dissipated by damping, sliding and rolling.
        report: instead of stepping, evaluate the current contacts without advancing their
            history and write one record per contact (overlap, forces, stored energy); the
            partners go to ``contact_other_out``, which the caller points at scratch rows.
    """

    @wp.kernel(enable_backward=False, module="unique")
    def contact_kernel(
        positions: wp.array(dtype=wp.vec3),
        position_residuals: wp.array(dtype=wp.vec3),
        velocities: wp.array(dtype=wp.vec3),
        angular_velocities: wp.array(dtype=wp.vec3),
        velocity_estimates: wp.array(dtype=wp.vec3),
        angular_velocity_estimates: wp.array(dtype=wp.vec3),
        radius: wp.array(dtype=float),
        mass: wp.array(dtype=float),
        inv_inertia: wp.array(dtype=float),
        material: wp.array(dtype=wp.int32),
        active: wp.array(dtype=wp.int32),
        pair_properties: wp.array2d(dtype=PairProperties),
        neighbors: wp.array2d(dtype=wp.int32),
        neighbor_count: wp.array(dtype=wp.int32),
        contact_other_in: wp.array2d(dtype=wp.int32),
        contact_spring_in: wp.array2d(dtype=wp.vec3),
        contact_count_in: wp.array(dtype=wp.int32),
        contact_other_out: wp.array2d(dtype=wp.int32),
        contact_spring_out: wp.array2d(dtype=wp.vec3),
        contact_count_out: wp.array(dtype=wp.int32),
        plane_point: wp.array(dtype=wp.vec3),
        plane_point_residuals: wp.array(dtype=wp.vec3),
        plane_normal: wp.array(dtype=wp.vec3),
        plane_material: wp.array(dtype=wp.int32),
        plane_spring: wp.array2d(dtype=wp.vec3),
        dt: float,
        overlap_limit: float,
        forces: wp.array(dtype=wp.vec3),
        torques: wp.array(dtype=wp.vec3),
        dissipated: wp.array(dtype=wp.vec3d),
        alarms: wp.array(dtype=wp.int32),
        report_overlap: wp.array2d(dtype=float),
        report_normal_force: wp.array2d(dtype=wp.vec3),
        report_tangential_force: wp.array2d(dtype=wp.vec3),
        report_elastic_energy: wp.array2d(dtype=float),
    ):
        i = wp.tid()
        if active[i] == 0:
            contact_count_out[i] = 0
            return
        xi = positions[i]
        xi_low = position_residuals[i]
        vi = velocities[i]
        wi = angular_velocities[i]
        vi_est = velocity_estimates[i]
        wi_est = angular_velocity_estimates[i]
        ri = radius[i]
        mi = mass[i]
        inv_ii = inv_inertia[i]
        mat_i = material[i]
        force = wp.vec3(0.0)
        torque = wp.vec3(0.0)
        loss_normal = float(0.0)
        loss_sliding = float(0.0)
        rolling_torque = wp.vec3(0.0)
        deepest = float(0.0)
        capacity = contact_other_out.shape[1]
        plane_total = int(0)
        if wp.static(planes):
            plane_total = plane_point.shape[0]
        share_i = float(neighbor_count[i] + plane_total)
        old_count = contact_count_in[i]
        count = int(0)

        for s in range(neighbor_count[i]):
            j = neighbors[i, s]
            rj = radius[j]
            # the difference of two nearby float32 positions is exact; the residuals add the rest
            d = (positions[j] - xi) + (position_residuals[j] - xi_low)
            dist = wp.length(d)
            overlap = ri + rj - dist
            if overlap > 0.0 and dist > 0.0 and count < capacity:
                n = d / dist
                props = pair_properties[mat_i, material[j]]
                mj = mass[j]
                lever_i = n * (ri - 0.5 * overlap)
                lever_j = n * (-(rj - 0.5 * overlap))
                # mid-step velocities move the spring, end-of-step estimates drive the dashpots
                v_mid = vi + wp.cross(wi, lever_i) - velocities[j] - wp.cross(angular_velocities[j], lever_j)
                w_j_est = angular_velocity_estimates[j]
                v_rel = vi_est + wp.cross(wi_est, lever_i) - velocity_estimates[j] - wp.cross(w_j_est, lever_j)
                approach = wp.dot(v_rel, n)
                v_t = v_rel - n * approach
                slip = (v_mid - n * wp.dot(v_mid, n)) * dt
                r_eff = ri * rj / (ri + rj)
                m_eff = mi * mj / (mi + mj)
                normal = wp.static(normal_law)(overlap, approach, r_eff, m_eff, props)
                normal = limit_damping(normal, approach, m_eff,
                                       1.0 / (1.0 / mi + 1.0 / mj + ri * ri * inv_ii + rj * rj * inv_inertia[j]), dt)
                spring_old = find_spring(j, i, contact_other_in, contact_spring_in, old_count)
                stiffness_before = normal.tangential_stiffness
                if wp.static(track_energy and not report):
                    # k_t at the overlap of the previous step (positions moved by dt * velocities)
                    overlap_before = ri + rj - wp.length(d - dt * (velocities[j] - vi))
                    stiffness_before = wp.static(normal_law)(
                        wp.max(overlap_before, 0.0), approach, r_eff, m_eff, props).tangential_stiffness
                tang = tangential_spring_force(
                    spring_old, n, slip, v_t, dt, normal.tangential_stiffness, normal.tangential_damping,
                    normal.force, props.static_friction, stiffness_before,
                )
                f_n = n * (-normal.force)
                force = force + f_n + tang.force
                torque = torque + wp.cross(lever_i, tang.force)
                t_roll = wp.vec3(0.0)
                if wp.static(rolling):
                    w_rel = wi_est - w_j_est
                    # each body shares its cap among all the contacts it may have
                    share_j = float(neighbor_count[j] + plane_total)
                    t_roll = rolling_resistance_torque(
                        w_rel, n, normal.force, props.rolling_friction, 2.0 * r_eff,
                        inv_ii * share_i + inv_inertia[j] * share_j, dt,
                    )
                    torque = torque + t_roll
                if wp.static(report):
                    report_overlap[i, count] = overlap
                    report_normal_force[i, count] = f_n
                    report_tangential_force[i, count] = tang.force
                    report_elastic_energy[i, count] = normal.elastic_energy + tang.elastic_energy
                else:
                    if wp.static(track_energy):
                        # each side of a pair books half of the pair's losses
                        loss_normal += 0.5 * (normal.force - normal.elastic_force) * approach * dt
                        loss_sliding += 0.5 * tang.dissipated
                        rolling_torque = rolling_torque + t_roll
                    deepest = wp.max(deepest, overlap / wp.min(ri, rj))
                contact_other_out[i, count] = j
                if wp.static(not report):
                    contact_spring_out[i, count] = tang.spring
                count += 1
            elif overlap > 0.0 and count >= capacity:
                wp.atomic_max(alarms, ALARM_CONTACT_OVERFLOW, neighbor_count[i])
        contact_count_out[i] = count

        if wp.static(planes):
            for p in range(plane_point.shape[0]):
                pn = plane_normal[p]
                gap = wp.dot(xi - plane_point[p], pn) + wp.dot(xi_low - plane_point_residuals[p], pn)
                overlap = ri - gap
                slot = capacity + p
                if overlap > 0.0:
                    n = -pn
                    props = pair_properties[mat_i, plane_material[p]]
                    lever_i = n * gap
                    v_mid = vi + wp.cross(wi, lever_i)
                    v_rel = vi_est + wp.cross(wi_est, lever_i)
                    approach = wp.dot(v_rel, n)
                    v_t = v_rel - n * approach
                    slip = (v_mid - n * wp.dot(v_mid, n)) * dt
                    normal = wp.static(normal_law)(overlap, approach, ri, mi, props)
                    normal = limit_damping(normal, approach, mi, 1.0 / (1.0 / mi + ri * ri * inv_ii), dt)
                    stiffness_before = normal.tangential_stiffness
                    if wp.static(track_energy and not report):
                        overlap_before = ri - (gap - dt * wp.dot(vi, pn))
                        stiffness_before = wp.static(normal_law)(
                            wp.max(overlap_before, 0.0), approach, ri, mi, props).tangential_stiffness
                    tang = tangential_spring_force(
                        plane_spring[i, p], n, slip, v_t, dt, normal.tangential_stiffness,
                        normal.tangential_damping, normal.force, props.static_friction, stiffness_before,
                    )
                    f_n = n * (-normal.force)
                    force = force + f_n + tang.force
                    torque = torque + wp.cross(lever_i, tang.force)
                    t_roll = wp.vec3(0.0)
                    if wp.static(rolling):
                        t_roll = rolling_resistance_torque(
                            wi_est, n, normal.force, props.rolling_friction, ri, inv_ii * share_i, dt
                        )
                        torque = torque + t_roll
                    if wp.static(report):
                        report_overlap[i, slot] = overlap
                        report_normal_force[i, slot] = f_n
                        report_tangential_force[i, slot] = tang.force
                        report_elastic_energy[i, slot] = normal.elastic_energy + tang.elastic_energy
                    else:
                        plane_spring[i, p] = tang.spring
                        if wp.static(track_energy):
                            loss_normal += (normal.force - normal.elastic_force) * approach * dt
                            loss_sliding += tang.dissipated
                            rolling_torque = rolling_torque + t_roll
                        deepest = wp.max(deepest, overlap / ri)
                else:
                    if wp.static(report):
                        report_overlap[i, slot] = 0.0
                    else:
                        plane_spring[i, p] = wp.vec3(0.0)

        if wp.static(not report):
            forces[i] = force
            torques[i] = torque
            if wp.static(track_energy):
                # rolling torques work against the spin this particle ends the step with (the
                # second half kick adds this step's torque); the capped rolling torque changes
                # the spin by O(1) in one step, so the estimate from the last torque would not do
                loss_rolling = -wp.dot(rolling_torque, wi + (0.5 * dt * inv_ii) * torque) * dt
                dissipated[i] = dissipated[i] + wp.vec3d(
                    wp.float64(loss_normal), wp.float64(loss_sliding), wp.float64(loss_rolling)
                )
            if deepest > overlap_limit:
                wp.atomic_min(alarms, ALARM_OVERLAP, i)

    return contact_kernel
