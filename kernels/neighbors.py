"""Neighbour search on Warp's hash grid."""

import functools

import warp as wp

from .alarms import ALARM_NEIGHBOR_OVERFLOW


@functools.cache
def make_neighbor_kernel(exclude_same_body: bool):
    """Build the neighbour-row kernel; ``exclude_same_body`` skips spheres of the same clump."""

    @wp.kernel(enable_backward=False, module="unique")
    def build_neighbor_lists(
        grid: wp.uint64,
        positions: wp.array(dtype=wp.vec3),
        radius: wp.array(dtype=float),
        active: wp.array(dtype=wp.int32),
        sphere_body: wp.array(dtype=wp.int32),
        max_radius: float,
        skin: float,
        neighbors: wp.array2d(dtype=wp.int32),
        neighbor_count: wp.array(dtype=wp.int32),
        alarms: wp.array(dtype=wp.int32),
    ):
        """For each sphere i, list every j != i with |x_i - x_j| < r_i + r_j + skin.

        The grid's cell width may be any size: the query visits every cell within
        r_i + r_max + skin of x_i, so the list is exact for polydisperse sizes.
        ``alarms[ALARM_NEIGHBOR_OVERFLOW]`` receives the largest neighbour count that did not fit.
        """
        tid = wp.tid()
        i = wp.hash_grid_point_id(grid, tid)
        if active[i] == 0:
            neighbor_count[i] = 0
            return
        xi = positions[i]
        ri = radius[i]
        body_i = int(0)
        if wp.static(exclude_same_body):
            body_i = sphere_body[i]
        capacity = neighbors.shape[1]
        count = int(0)
        query = wp.hash_grid_query(grid, xi, ri + max_radius + skin)
        j = int(0)
        while wp.hash_grid_query_next(query, j):
            candidate = j != i and active[j] != 0
            if wp.static(exclude_same_body):
                candidate = candidate and sphere_body[j] != body_i
            if candidate:
                reach = ri + radius[j] + skin
                d = positions[j] - xi
                if wp.dot(d, d) < reach * reach:
                    if count < capacity:
                        neighbors[i, count] = j
                    count += 1
        if count > capacity:
            wp.atomic_max(alarms, ALARM_NEIGHBOR_OVERFLOW, count)
            count = capacity
        neighbor_count[i] = count

    return build_neighbor_lists


@wp.kernel(enable_backward=False)
def flag_moved_particles(
    positions: wp.array(dtype=wp.vec3),
    reference_positions: wp.array(dtype=wp.vec3),
    active: wp.array(dtype=wp.int32),
    max_displacement_squared: float,
    rebuild: wp.array(dtype=wp.int32),
):
    """Set ``rebuild[0]`` when some particle moved more than half the skin since the last build."""
    i = wp.tid()
    if active[i] == 0:
        return
    d = positions[i] - reference_positions[i]
    if wp.dot(d, d) > max_displacement_squared:
        rebuild[0] = 1


@wp.kernel(enable_backward=False)
def count_rebuild(counter: wp.array(dtype=wp.int32)):
    counter[0] = counter[0] + 1
