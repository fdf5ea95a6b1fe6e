"""Particle insertion (factories) and removal (domain box, sinks) on pre-allocated slots.

Slots hold ``active = 0`` until a factory fills them and again once a particle is removed.
Inactive slots are parked far from the scene (the neighbour cell list leaves them out). Free
spheres are removed by the drift kernel (:func:`remove_particle`, see
:func:`warpdem.kernels.integrate.make_kick_drift_kernel`), clumps by :func:`remove_bodies`.
"""

import warp as wp

PARK_OFFSET = wp.constant(1.0e4)
"""Parked slots sit beyond this coordinate [m]."""


@wp.func
def park_position(i: int, spacing: float) -> wp.vec3:
    """Where slot i waits while inactive [m]: a lattice of pitch ``spacing`` beyond PARK_OFFSET."""
    return wp.vec3(PARK_OFFSET + spacing * float(i % 64), PARK_OFFSET + spacing * float((i / 64) % 64),
                   PARK_OFFSET + spacing * float(i / 4096))


@wp.func
def removal_bin(x: wp.vec3, domain_lower: wp.vec3, domain_upper: wp.vec3, sink_lower: wp.array(dtype=wp.vec3),
                sink_upper: wp.array(dtype=wp.vec3)) -> int:
    """0 if ``x`` left the domain box, k + 1 if it is in sink k, -1 otherwise."""
    where = int(-1)
    if (x[0] < domain_lower[0] or x[1] < domain_lower[1] or x[2] < domain_lower[2] or x[0] > domain_upper[0]
            or x[1] > domain_upper[1] or x[2] > domain_upper[2]):
        where = 0
    else:
        for k in range(sink_lower.shape[0]):
            lo = sink_lower[k]
            hi = sink_upper[k]
            if (where < 0 and x[0] >= lo[0] and x[1] >= lo[1] and x[2] >= lo[2] and x[0] <= hi[0]
                    and x[1] <= hi[1] and x[2] <= hi[2]):
                where = k + 1
    return where


@wp.func
def park_slot(i: int, spacing: float, positions: wp.array(dtype=wp.vec3), velocities: wp.array(dtype=wp.vec3),
              angular_velocities: wp.array(dtype=wp.vec3), forces: wp.array(dtype=wp.vec3),
              torques: wp.array(dtype=wp.vec3)):
    """Move slot i to its parking place at rest, with no load (the caller deactivates it)."""
    positions[i] = park_position(i, spacing)
    velocities[i] = wp.vec3(0.0)
    angular_velocities[i] = wp.vec3(0.0)
    forces[i] = wp.vec3(0.0)
    torques[i] = wp.vec3(0.0)


@wp.func
def mechanical_energy(mass: float, rotational: wp.float64, v: wp.vec3, x: wp.vec3d, gravity: wp.vec3) -> wp.float64:
    """1/2 m |v|^2 + ``rotational`` - m g . x [J] of a body (mass [kg], its rotational energy [J],
    velocity [m/s], centre [m] in float64), summed in float64 as the ledger sums it."""
    m = wp.float64(mass)
    vd = wp.vec3d(v)
    return wp.float64(0.5) * m * wp.dot(vd, vd) + rotational - m * wp.dot(wp.vec3d(gravity), x)


@wp.func
def sphere_rotational_energy(inertia: float, w: wp.vec3) -> wp.float64:
    """1/2 I |w|^2 [J] in float64 (moment of inertia [kg m^2], spin [rad/s])."""
    wd = wp.vec3d(w)
    return wp.float64(0.5) * wp.float64(inertia) * wp.dot(wd, wd)


@wp.func
def remove_particle(i: int, where: int, positions: wp.array(dtype=wp.vec3), velocities: wp.array(dtype=wp.vec3),
                    angular_velocities: wp.array(dtype=wp.vec3), forces: wp.array(dtype=wp.vec3),
                    torques: wp.array(dtype=wp.vec3), mass: wp.array(dtype=float), active: wp.array(dtype=wp.int32),
                    park_spacing: float, removed_count: wp.array(dtype=wp.int32),
                    removed_mass: wp.array(dtype=wp.float64), energy: wp.float64,
                    removed_energy: wp.array(dtype=wp.float64)):
    """Deactivate and park particle i, adding it, its mass [kg] and its mechanical ``energy`` [J]
    (that of the step it was last part of the books) to removal bin ``where``."""
    active[i] = 0
    wp.atomic_add(removed_count, where, 1)
    wp.atomic_add(removed_mass, where, wp.float64(mass[i]))
    wp.atomic_add(removed_energy, where, energy)
    park_slot(i, park_spacing, positions, velocities, angular_velocities, forces, torques)


@wp.kernel(enable_backward=False)
def remove_bodies(
    body_positions: wp.array(dtype=wp.vec3),
    body_position_residuals: wp.array(dtype=wp.vec3),
    body_velocities: wp.array(dtype=wp.vec3),
    body_angular_momenta: wp.array(dtype=wp.vec3),
    body_angular_velocities: wp.array(dtype=wp.vec3),
    body_orientations: wp.array(dtype=wp.quat),
    body_forces: wp.array(dtype=wp.vec3),
    body_torques: wp.array(dtype=wp.vec3),
    body_mass: wp.array(dtype=float),
    body_active: wp.array(dtype=wp.int32),
    first_sphere: wp.array(dtype=wp.int32),
    sphere_count: wp.array(dtype=wp.int32),
    positions: wp.array(dtype=wp.vec3),
    position_residuals: wp.array(dtype=wp.vec3),
    velocities: wp.array(dtype=wp.vec3),
    angular_velocities: wp.array(dtype=wp.vec3),
    forces: wp.array(dtype=wp.vec3),
    torques: wp.array(dtype=wp.vec3),
    active: wp.array(dtype=wp.int32),
    domain_lower: wp.vec3,
    domain_upper: wp.vec3,
    sink_lower: wp.array(dtype=wp.vec3),
    sink_upper: wp.array(dtype=wp.vec3),
    park_spacing: float,
    removed_count: wp.array(dtype=wp.int32),
    removed_mass: wp.array(dtype=wp.float64),
    gravity: wp.vec3,
    dt: float,
    removed_energy: wp.array(dtype=wp.float64),
):
    """Remove whole clumps whose centre of mass left the domain or entered a sink: the clump and
    all its spheres become inactive and parked, and the bin counts one particle of the clump's
    mass and its mechanical energy [J] as the ledger last counted it, at the start of the step: the
    drift and the half kick of the centre undone (the step's first half kick used ``body_forces``
    and gravity over ``dt`` [s]), 1/2 M |v|^2 - M g . x, plus 1/2 L . w with the mid-step angular
    momentum L (body frame) and spin w turned into the body frame (exact where no torque acts)."""
    b = wp.tid()
    if body_active[b] == 0:
        return
    where = removal_bin(body_positions[b], domain_lower, domain_upper, sink_lower, sink_upper)
    if where < 0:
        return
    body_active[b] = 0
    wp.atomic_add(removed_count, where, 1)
    wp.atomic_add(removed_mass, where, wp.float64(body_mass[b]))
    v_mid = body_velocities[b]
    vb = v_mid - (0.5 * dt) * (body_forces[b] / body_mass[b] + gravity)
    xb = wp.vec3d(body_positions[b]) + wp.vec3d(body_position_residuals[b]) - wp.float64(dt) * wp.vec3d(v_mid)
    rotational = wp.float64(0.5) * wp.dot(wp.vec3d(body_angular_momenta[b]),
                                          wp.vec3d(wp.quat_rotate_inv(body_orientations[b], body_angular_velocities[b])))
    wp.atomic_add(removed_energy, where, mechanical_energy(body_mass[b], rotational, vb, xb, gravity))
    first = first_sphere[b]
    body_positions[b] = park_position(first, park_spacing)
    body_position_residuals[b] = wp.vec3(0.0)
    body_velocities[b] = wp.vec3(0.0)
    body_angular_momenta[b] = wp.vec3(0.0)
    body_angular_velocities[b] = wp.vec3(0.0)
    body_forces[b] = wp.vec3(0.0)
    body_torques[b] = wp.vec3(0.0)
    for s in range(first, first + sphere_count[b]):
        active[s] = 0
        park_slot(s, park_spacing, positions, velocities, angular_velocities, forces, torques)
        position_residuals[s] = wp.vec3(0.0)


@wp.kernel(enable_backward=False)
def insert_particles(
    new_slots: wp.array2d(dtype=wp.int32),
    new_values: wp.array2d(dtype=float),
    positions: wp.array(dtype=wp.vec3),
    position_residuals: wp.array(dtype=wp.vec3),
    velocities: wp.array(dtype=wp.vec3),
    angular_velocities: wp.array(dtype=wp.vec3),
    orientations: wp.array(dtype=wp.quat),
    forces: wp.array(dtype=wp.vec3),
    torques: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    mass: wp.array(dtype=float),
    inv_mass: wp.array(dtype=float),
    inv_inertia: wp.array(dtype=float),
    material: wp.array(dtype=wp.int32),
    active: wp.array(dtype=wp.int32),
    contact_count: wp.array(dtype=wp.int32),
):
    """Fill slot ``new_slots[k, 0]`` with a new solid sphere of material ``new_slots[k, 1]``. Row k
    of ``new_values`` (one upload for every new sphere) holds its centre [m] (0-2), the centre's
    float32 round-off [m] (3-5), velocity [m/s] (6-8), angular velocity [rad/s] (9-11), radius [m]
    (12), and m = 4/3 pi r^3 rho [kg], 1/m [1/kg] and 1/I = 1/(2/5 m r^2) [1/(kg m^2)] (13-15),
    computed in float64 on the host as the scene computes a placed sphere's, then rounded."""
    k = wp.tid()
    i = new_slots[k, 0]
    mat = new_slots[k, 1]
    r = new_values[k, 12]
    positions[i] = wp.vec3(new_values[k, 0], new_values[k, 1], new_values[k, 2])
    position_residuals[i] = wp.vec3(new_values[k, 3], new_values[k, 4], new_values[k, 5])
    velocities[i] = wp.vec3(new_values[k, 6], new_values[k, 7], new_values[k, 8])
    angular_velocities[i] = wp.vec3(new_values[k, 9], new_values[k, 10], new_values[k, 11])
    orientations[i] = wp.quat_identity()
    forces[i] = wp.vec3(0.0)
    torques[i] = wp.vec3(0.0)
    radius[i] = r
    mass[i] = new_values[k, 13]
    inv_mass[i] = new_values[k, 14]
    inv_inertia[i] = new_values[k, 15]
    material[i] = mat
    active[i] = 1
    contact_count[i] = 0  # no contact history (the row of an inactive slot is empty already)


@wp.kernel(enable_backward=False)
def insert_bodies(
    slots: wp.array(dtype=wp.int32),
    new_positions: wp.array(dtype=wp.vec3),
    new_residuals: wp.array(dtype=wp.vec3),
    new_velocities: wp.array(dtype=wp.vec3),
    new_angular_momenta: wp.array(dtype=wp.vec3),
    new_angular_velocities: wp.array(dtype=wp.vec3),
    new_orientations: wp.array(dtype=wp.quat),
    new_mass: wp.array(dtype=float),
    new_inertia: wp.array(dtype=wp.vec3),
    positions: wp.array(dtype=wp.vec3),
    position_residuals: wp.array(dtype=wp.vec3),
    velocities: wp.array(dtype=wp.vec3),
    angular_momenta: wp.array(dtype=wp.vec3),
    angular_velocities: wp.array(dtype=wp.vec3),
    orientations: wp.array(dtype=wp.quat),
    forces: wp.array(dtype=wp.vec3),
    torques: wp.array(dtype=wp.vec3),
    mass: wp.array(dtype=float),
    inv_mass: wp.array(dtype=float),
    inertia: wp.array(dtype=wp.vec3),
    active: wp.array(dtype=wp.int32),
):
    """Fill clump slot ``slots[k]`` (a factory's reserved body) with a new clump."""
    k = wp.tid()
    b = slots[k]
    positions[b] = new_positions[k]
    position_residuals[b] = new_residuals[k]
    velocities[b] = new_velocities[k]
    angular_momenta[b] = new_angular_momenta[k]
    angular_velocities[b] = new_angular_velocities[k]
    orientations[b] = new_orientations[k]
    forces[b] = wp.vec3(0.0)
    torques[b] = wp.vec3(0.0)
    mass[b] = new_mass[k]
    inv_mass[b] = 1.0 / new_mass[k]
    inertia[b] = new_inertia[k]
    active[b] = 1


@wp.kernel(enable_backward=False)
def insert_clump_spheres(
    slots: wp.array(dtype=wp.int32),
    new_positions: wp.array(dtype=wp.vec3),
    new_residuals: wp.array(dtype=wp.vec3),
    new_velocities: wp.array(dtype=wp.vec3),
    new_angular_velocities: wp.array(dtype=wp.vec3),
    new_orientations: wp.array(dtype=wp.quat),
    new_offsets: wp.array(dtype=wp.vec3),
    new_radius: wp.array(dtype=float),
    new_mass: wp.array(dtype=float),
    new_inv_inertia: wp.array(dtype=float),
    new_material: wp.array(dtype=wp.int32),
    positions: wp.array(dtype=wp.vec3),
    position_residuals: wp.array(dtype=wp.vec3),
    velocities: wp.array(dtype=wp.vec3),
    angular_velocities: wp.array(dtype=wp.vec3),
    orientations: wp.array(dtype=wp.quat),
    forces: wp.array(dtype=wp.vec3),
    torques: wp.array(dtype=wp.vec3),
    sphere_offset: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    mass: wp.array(dtype=float),
    inv_mass: wp.array(dtype=float),
    inv_inertia: wp.array(dtype=float),
    material: wp.array(dtype=wp.int32),
    active: wp.array(dtype=wp.int32),
    contact_count: wp.array(dtype=wp.int32),
):
    """Fill sphere slot ``slots[k]`` with a component of a new clump: its mass entry is the clump's
    mass (for m* in the contact laws), its inverse mass 0 (the clump integrator moves it)."""
    k = wp.tid()
    i = slots[k]
    positions[i] = new_positions[k]
    position_residuals[i] = new_residuals[k]
    velocities[i] = new_velocities[k]
    angular_velocities[i] = new_angular_velocities[k]
    orientations[i] = new_orientations[k]
    forces[i] = wp.vec3(0.0)
    torques[i] = wp.vec3(0.0)
    sphere_offset[i] = new_offsets[k]
    radius[i] = new_radius[k]
    mass[i] = new_mass[k]
    inv_mass[i] = 0.0
    inv_inertia[i] = new_inv_inertia[k]
    material[i] = new_material[k]
    active[i] = 1
    contact_count[i] = 0  # no contact history (the row of an inactive slot is empty already)


# -- factory queries: what an insertion needs from the device, without reading every slot ----------
@wp.kernel(enable_backward=False)
def flag_free_slots(
    slots: wp.array(dtype=wp.int32),
    active: wp.array(dtype=wp.int32),
    sphere_body: wp.array(dtype=wp.int32),
    flags: wp.array(dtype=wp.int32),
):
    """``flags[k] = 1`` where slot ``slots[k]`` (k itself if ``slots`` is empty) is inactive and,
    with ``sphere_body`` not empty, holds no clump sphere (clump factories keep their own)."""
    k = wp.tid()
    i = k
    if slots.shape[0] > 0:
        i = slots[k]
    free = active[i] == 0
    if sphere_body.shape[0] > 0:
        free = free and sphere_body[i] < 0
    flags[k] = wp.where(free, 1, 0)


@wp.kernel(enable_backward=False)
def compact_flagged_slots(
    slots: wp.array(dtype=wp.int32),
    flags: wp.array(dtype=wp.int32),
    ranks: wp.array(dtype=wp.int32),
    out: wp.array(dtype=wp.int32),
):
    """``out[0]``: how many slots are flagged; ``out[1:]``: the flagged slots in ascending order
    of k (``ranks`` is the exclusive scan of ``flags``). The count and the first slots then come
    to the host in one read."""
    k = wp.tid()
    i = k
    if slots.shape[0] > 0:
        i = slots[k]
    if flags[k] != 0:
        out[1 + ranks[k]] = i
    if k == flags.shape[0] - 1:
        out[0] = ranks[k] + flags[k]


@wp.kernel(enable_backward=False)
def gather_near_particles(
    positions: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    active: wp.array(dtype=wp.int32),
    center: wp.vec3,
    reach: float,
    count: wp.array(dtype=wp.int32),
    near: wp.array(dtype=wp.vec4),
):
    """Active particles whose centre is within ``reach`` + r_i [m] of ``center`` (padded by
    0.1 % and 1e-6 |center| for round-off: the caller applies the exact test), appended in any
    order to ``near`` as (x, y, z, r) [m]; ``count[0]`` receives how many."""
    i = wp.tid()
    if active[i] == 0:
        return
    x = positions[i]
    d = x - center
    scale = wp.max(wp.max(wp.abs(center[0]), wp.abs(center[1])), wp.abs(center[2]))
    limit = (reach + radius[i]) * 1.001 + 1.0e-6 * scale
    if wp.dot(d, d) < limit * limit:
        k = wp.atomic_add(count, 0, 1)
        near[k] = wp.vec4(x[0], x[1], x[2], radius[i])
