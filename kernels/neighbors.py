"""Neighbour search: a hashed cell list with preallocated storage, and the neighbour rows.

The cell list is a linked list per hash bucket: ``cell_head[b]`` is the last particle inserted
into bucket b (or -1) and ``cell_next[i]`` the particle inserted before i into the same bucket.
A build inserts every active particle with an atomic exchange, lists the neighbours, and
empties the buckets again, with no allocation and no host synchronisation, so it can sit inside
a CUDA graph, also in the conditional node of a neighbour skin. Buckets are empty between
builds. Where the rows are rebuilt every step, the drift kernel inserts each particle as it
moves it and the closing kick empties the buckets (:func:`insert_into_cell`,
:func:`clear_cells_strided`; on the CPU a memset after the rows), so the rows take one launch
of their own.

Cells are cubes of width w [m] at integer coordinates floor(x / w), hashed (in blocks of
4 x 4 x 4 cells, see :func:`cell_bucket`) into a power-of-two table of at least twice as many
buckets as particle slots. Inactive (parked) slots are never inserted. A query visits the cells
that overlap the box x_i -/+ (r_i + r_max + skin), whatever the cell width (at most 2 per axis
once w >= 2 (r_i + r_max + skin)); where the box is wide enough for two of its cells to share a
bucket, it takes a candidate only from its own cell, so bucket collisions add no duplicates.
Rows come out sorted by partner index, which makes them independent of the (nondeterministic
on GPUs) order of the atomic insertions.
"""

import functools

import warp as wp

from .alarms import ALARM_NEIGHBOR_OVERFLOW

EMPTY = wp.constant(-1)
"""An empty bucket or the end of a bucket's list."""
CELL_LIMIT = wp.constant(1073741824.0)
"""Cell coordinates are clamped to -/+ 2^30 (particles that left for infinity stay finite)."""
MAX_QUERY_SPAN = 1023
"""Most cells a query visits along one axis, minus one. NeighborSearch refuses cells so small
that a query could need more, so only a particle whose coordinates have blown up (the watchdog
stops the run) reaches it; scenes need a few tens at most."""


@wp.func
def cell_coordinate(v: float) -> int:
    """floor(v) as an int, clamped to -/+ 2^30 (NaN maps to 0)."""
    c = wp.floor(v)
    if c > CELL_LIMIT:
        return int(CELL_LIMIT)
    if c < -CELL_LIMIT:
        return -int(CELL_LIMIT)
    if c >= -CELL_LIMIT:
        return int(c)
    return 0


@wp.func
def cell_bucket(cx: int, cy: int, cz: int, mask: int) -> int:
    """Bucket of cell (cx, cy, cz) in a table of mask + 1 (a power of two >= 64) buckets.

    Cells are grouped in blocks of 4 x 4 x 4: a block's 64 cells take 64 consecutive buckets
    (neighbouring cells, hence neighbouring queries, read nearby memory), and blocks are spread
    by a multiplicative hash (no systematic collisions along a long or tall domain, as a grid
    wrapped modulo its dimensions has)."""
    bx = wp.uint32(cx >> 2)
    by = wp.uint32(cy >> 2)
    bz = wp.uint32(cz >> 2)
    h = (bx * wp.uint32(73856093)) ^ (by * wp.uint32(19349663)) ^ (bz * wp.uint32(83492791))
    local = wp.uint32(((cz & 3) << 4) | ((cy & 3) << 2) | (cx & 3))
    return int(((h << wp.uint32(6)) | local) & wp.uint32(mask))


@wp.func
def coordinate_scale(x: wp.vec3) -> float:
    """The largest magnitude among x's coordinates [m]: what float32 rounding of x scales with."""
    return wp.max(wp.max(wp.abs(x[0]), wp.abs(x[1])), wp.abs(x[2]))


@wp.func
def query_half_width(radius: float, max_radius: float, skin: float, scale: float) -> float:
    """Half-width [m] of the box a neighbour query of a sphere of ``radius`` visits: the reach
    r + r_max + skin [m], padded so that float32 rounding of x -/+ it (``scale``, see
    :func:`coordinate_scale`) never skips a cell."""
    return (radius + max_radius + skin) * 1.0001 + 1.0e-6 * scale


@wp.func
def within_reach(d: wp.vec3, reach: float, scale: float) -> bool:
    """Whether two centres d [m] apart (float32 positions) may be closer than ``reach`` [m]: the
    test is padded by 1e-6 of the reach and of ``scale``, the size of the coordinates [m]. The
    contact kernels measure the distance with the positions' residuals added (a few float32
    spacings of the coordinates), so an unpadded test could drop a pair they find touching by a
    hair; with a skin the rows then held it, and a skin changed a result."""
    padded = reach * 1.000001 + 1.0e-6 * scale
    return wp.dot(d, d) < padded * padded


@wp.kernel(enable_backward=False)
def clear_cells(cell_head: wp.array(dtype=wp.int32)):
    """Empty every bucket."""
    cell_head[wp.tid()] = EMPTY


@wp.func
def insert_into_cell(i: int, x: wp.vec3, inv_cell: float, cell_head: wp.array(dtype=wp.int32),
                     cell_next: wp.array(dtype=wp.int32)):
    """Push particle i at x [m] onto its cell's bucket list (cells of width 1 / inv_cell [m])."""
    b = cell_bucket(cell_coordinate(x[0] * inv_cell), cell_coordinate(x[1] * inv_cell),
                    cell_coordinate(x[2] * inv_cell), cell_head.shape[0] - 1)
    cell_next[i] = wp.atomic_exch(cell_head, b, i)


@wp.func
def clear_cells_strided(t: int, threads: int, cell_head: wp.array(dtype=wp.int32)):
    """Thread t of ``threads`` empties buckets t, t + threads, ... (a clear folded into another kernel)."""
    for b in range(t, cell_head.shape[0], threads):
        cell_head[b] = EMPTY


@wp.kernel(enable_backward=False)
def insert_cells(
    positions: wp.array(dtype=wp.vec3),
    active: wp.array(dtype=wp.int32),
    inv_cell: float,
    cell_head: wp.array(dtype=wp.int32),
    cell_next: wp.array(dtype=wp.int32),
    reference_positions: wp.array(dtype=wp.vec3),
    rebuild_flag: wp.array(dtype=wp.int32),
):
    """Push each active particle onto its cell's bucket list (buckets empty before).

    With a skin (``reference_positions`` not empty) also keeps each slot's position as the
    reference of the displacement check and clears ``rebuild_flag`` (thread 0).
    """
    i = wp.tid()
    x = positions[i]
    if reference_positions.shape[0] > 0:
        reference_positions[i] = x
        if i == 0:
            rebuild_flag[0] = 0
    if active[i] == 0:
        return
    insert_into_cell(i, x, inv_cell, cell_head, cell_next)


@functools.cache
def make_neighbor_kernel(exclude_same_body: bool):
    """Build the neighbour-row kernel; ``exclude_same_body`` skips spheres of the same clump."""

    @wp.kernel(enable_backward=False, module="unique")
    def build_neighbor_lists(
        positions: wp.array(dtype=wp.vec3),
        radius: wp.array(dtype=float),
        active: wp.array(dtype=wp.int32),
        sphere_body: wp.array(dtype=wp.int32),
        cell_head: wp.array(dtype=wp.int32),
        cell_next: wp.array(dtype=wp.int32),
        inv_cell: float,
        max_radius: float,
        skin: float,
        neighbors: wp.array2d(dtype=wp.int32),
        rebuild_count: wp.array(dtype=wp.int32),
        alarms: wp.array(dtype=wp.int32),
    ):
        """For each sphere i, list every j != i with |x_i - x_j| < r_i + r_j + skin, ascending in j
        (padded for the contact kernels' residuals: :func:`within_reach`); a row shorter than the
        rows' columns ends at its first ``EMPTY`` (-1) entry (no count of its own: 4 bytes a
        sphere fewer; the columns after it are stale).

        Visits the cells within r_i + r_max + skin [m] of x_i (padded for float32 round-off),
        so the list is exact for polydisperse sizes and any cell width.
        ``alarms[ALARM_NEIGHBOR_OVERFLOW]`` receives the largest neighbour count that did not fit;
        thread 0 counts the build in ``rebuild_count[0]``.
        """
        i = wp.tid()
        if i == 0:
            rebuild_count[0] = rebuild_count[0] + 1
        capacity = neighbors.shape[1]
        if active[i] == 0:
            if capacity > 0:
                neighbors[i, 0] = EMPTY
            return
        xi = positions[i]
        ri = radius[i]
        body_i = int(0)
        if wp.static(exclude_same_body):
            body_i = sphere_body[i]
        mask = cell_head.shape[0] - 1
        slots = cell_next.shape[0]
        scale = coordinate_scale(xi)
        q = query_half_width(ri, max_radius, skin, scale)
        lo_x = cell_coordinate((xi[0] - q) * inv_cell)
        lo_y = cell_coordinate((xi[1] - q) * inv_cell)
        lo_z = cell_coordinate((xi[2] - q) * inv_cell)
        hi_x = cell_coordinate((xi[0] + q) * inv_cell)
        hi_y = cell_coordinate((xi[1] + q) * inv_cell)
        hi_z = cell_coordinate((xi[2] + q) * inv_cell)
        # a particle far out of the scene (about to be flagged unstable) must not stall the search
        hi_x = wp.min(hi_x, lo_x + MAX_QUERY_SPAN)
        hi_y = wp.min(hi_y, lo_y + MAX_QUERY_SPAN)
        hi_z = wp.min(hi_z, lo_z + MAX_QUERY_SPAN)
        # Two cells of the box share a bucket only if they are 4 or more cells apart on an axis
        # (the 64 cells of a block have distinct buckets): only then can a bucket be walked twice,
        # and a candidate must then be taken from its own cell alone. Otherwise every bucket is
        # walked once, and the distance test rejects particles of other cells sharing it.
        check_cell = hi_x - lo_x >= 4 or hi_y - lo_y >= 4 or hi_z - lo_z >= 4
        count = int(0)
        for cz in range(lo_z, hi_z + 1):
            for cy in range(lo_y, hi_y + 1):
                for cx in range(lo_x, hi_x + 1):
                    j = cell_head[cell_bucket(cx, cy, cz, mask)]
                    walked = int(0)
                    while j != EMPTY and walked < slots:  # a list holds each slot at most once
                        walked += 1
                        xj = positions[j]
                        candidate = j != i
                        if wp.static(exclude_same_body):
                            candidate = candidate and sphere_body[j] != body_i
                        # only from its own cell: other cells sharing the bucket are visited on their own
                        if candidate and check_cell:
                            candidate = (cell_coordinate(xj[0] * inv_cell) == cx
                                         and cell_coordinate(xj[1] * inv_cell) == cy
                                         and cell_coordinate(xj[2] * inv_cell) == cz)
                        if candidate:
                            if within_reach(xj - xi, ri + radius[j] + skin, scale):
                                if count < capacity:  # insertion keeps the row ascending
                                    k = count
                                    while k > 0 and neighbors[i, k - 1] > j:
                                        neighbors[i, k] = neighbors[i, k - 1]
                                        k -= 1
                                    neighbors[i, k] = j
                                count += 1
                        j = cell_next[j]
        if count > capacity:
            wp.atomic_max(alarms, ALARM_NEIGHBOR_OVERFLOW, count)
        elif count < capacity:
            neighbors[i, count] = EMPTY  # the row's end

    return build_neighbor_lists


@wp.func
def plane_gap(x: wp.vec3, x_low: wp.vec3, point: wp.vec3, point_low: wp.vec3, normal: wp.vec3) -> float:
    """Signed distance [m] of the centre x + x_low (position and residual) from the plane through
    point + point_low with unit ``normal``: the centre relative to the point first (the difference
    of nearby float32 numbers is exact), then the residuals' small terms. The contact kernel's
    test and the plane masks' use this one formula, so that they agree to the last bit."""
    return wp.dot(x - point, normal) + wp.dot(x_low - point_low, normal)


MAX_MASKED_PLANES = 32
"""Most planes a scene may have for :func:`build_plane_masks` (one bit a plane in an int32)."""


@wp.kernel(enable_backward=False)
def build_plane_masks(
    positions: wp.array(dtype=wp.vec3),
    position_residuals: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    active: wp.array(dtype=wp.int32),
    plane_point: wp.array(dtype=wp.vec3),
    plane_point_residuals: wp.array(dtype=wp.vec3),
    plane_normal: wp.array(dtype=wp.vec3),
    skin: float,
    plane_mask: wp.array(dtype=wp.int32),
):
    """plane_mask[i]: bit p set where plane p is within r_i + ``skin`` [m] of sphere i's centre (the
    contact kernel's gap, padded by 1e-5 of the coordinates' size for float32 rounding); 0 for
    an empty slot. Built with the neighbour rows of a skin, from the positions that become the
    reference positions: until the next rebuild no centre moves more than skin / 2, so a plane
    whose bit is clear is farther than r_i + skin / 2 and touches neither now nor in the last
    step (a plane contact of the last step has its bit set). The contact kernel tests only the
    planes whose bit is set: a box's interior spheres test none."""
    i = wp.tid()
    mask = int(0)
    if active[i] != 0:
        xi = positions[i]
        xi_low = position_residuals[i]
        reach = radius[i] + skin
        for p in range(plane_point.shape[0]):
            pn = plane_normal[p]
            point = plane_point[p]
            gap = plane_gap(xi, xi_low, point, plane_point_residuals[p], pn)
            slack = 1.0e-5 * (coordinate_scale(xi) + coordinate_scale(point))
            if gap < reach + slack:
                mask = mask | (1 << p)
    plane_mask[i] = mask


@wp.kernel(enable_backward=False)
def flag_moved_particles(
    positions: wp.array(dtype=wp.vec3),
    reference_positions: wp.array(dtype=wp.vec3),
    active: wp.array(dtype=wp.int32),
    max_displacement_squared: float,
    rebuild: wp.array(dtype=wp.int32),
):
    """Set ``rebuild[0]`` when some particle moved more than half the skin since the last build
    (used where the drift kernel cannot check it: clump spheres are placed after the drift)."""
    i = wp.tid()
    if active[i] == 0:
        return
    d = positions[i] - reference_positions[i]
    if wp.dot(d, d) > max_displacement_squared:
        rebuild[0] = 1


MIN_BUCKETS = 32768
"""Smallest cell table (128 KiB): small scenes spread over a large domain then rarely share buckets."""


def bucket_count(particle_count: int) -> int:
    """Buckets of the cell table: the power of two >= 2 x slots and >= MIN_BUCKETS (8 to 16
    bytes per slot at large counts)."""
    count = MIN_BUCKETS
    while count < 2 * particle_count:
        count *= 2
    return count
