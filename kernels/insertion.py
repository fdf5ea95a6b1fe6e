"""Particle insertion (factories) and removal (domain box, sinks) on pre-allocated slots.

Slots hold ``active = 0`` until a factory fills them and again once a particle is removed.
Inactive slots are parked far from the scene, each in its own hash-grid cell, so they never
crowd a cell that live particles query.
"""

import warp as wp

PARK_OFFSET = wp.constant(1.0e4)
"""Parked slots sit beyond this coordinate [m]."""


@wp.func
def park_position(i: int, spacing: float) -> wp.vec3:
    """Where slot i waits while inactive [m]: a lattice of pitch ``spacing`` beyond PARK_OFFSET."""
    return wp.vec3(PARK_OFFSET + spacing * float(i % 64), PARK_OFFSET + spacing * float((i / 64) % 64),
                   PARK_OFFSET + spacing * float(i / 4096))


@wp.kernel(enable_backward=False)
def remove_particles(
    positions: wp.array(dtype=wp.vec3),
    velocities: wp.array(dtype=wp.vec3),
    angular_velocities: wp.array(dtype=wp.vec3),
    forces: wp.array(dtype=wp.vec3),
    torques: wp.array(dtype=wp.vec3),
    mass: wp.array(dtype=float),
    active: wp.array(dtype=wp.int32),
    domain_lower: wp.vec3,
    domain_upper: wp.vec3,
    sink_lower: wp.array(dtype=wp.vec3),
    sink_upper: wp.array(dtype=wp.vec3),
    park_spacing: float,
    removed_count: wp.array(dtype=wp.int32),
    removed_mass: wp.array(dtype=wp.float64),
):
    """Deactivate particles whose centre left the domain box (bin 0) or entered sink k (bin k + 1),
    adding their count and mass [kg] to that bin."""
    i = wp.tid()
    if active[i] == 0:
        return
    x = positions[i]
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
    if where >= 0:
        active[i] = 0
        wp.atomic_add(removed_count, where, 1)
        wp.atomic_add(removed_mass, where, wp.float64(mass[i]))
        positions[i] = park_position(i, park_spacing)
        velocities[i] = wp.vec3(0.0)
        angular_velocities[i] = wp.vec3(0.0)
        forces[i] = wp.vec3(0.0)
        torques[i] = wp.vec3(0.0)


@wp.kernel(enable_backward=False)
def insert_particles(
    slots: wp.array(dtype=wp.int32),
    new_positions: wp.array(dtype=wp.vec3),
    new_velocities: wp.array(dtype=wp.vec3),
    new_angular_velocities: wp.array(dtype=wp.vec3),
    new_radius: wp.array(dtype=float),
    new_material: wp.array(dtype=wp.int32),
    density: wp.array(dtype=float),
    positions: wp.array(dtype=wp.vec3),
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
    plane_spring: wp.array2d(dtype=wp.vec3),
):
    """Fill slot ``slots[k]`` with a new solid sphere: m = 4/3 pi r^3 rho, I = 2/5 m r^2."""
    k = wp.tid()
    i = slots[k]
    r = new_radius[k]
    mat = new_material[k]
    m = (4.0 / 3.0) * wp.pi * r * r * r * density[mat]
    positions[i] = new_positions[k]
    velocities[i] = new_velocities[k]
    angular_velocities[i] = new_angular_velocities[k]
    orientations[i] = wp.quat_identity()
    forces[i] = wp.vec3(0.0)
    torques[i] = wp.vec3(0.0)
    radius[i] = r
    mass[i] = m
    inv_mass[i] = 1.0 / m
    inv_inertia[i] = 1.0 / (0.4 * m * r * r)
    material[i] = mat
    active[i] = 1
    for p in range(plane_spring.shape[1]):
        plane_spring[i, p] = wp.vec3(0.0)
