"""Kernels of the sort of the particles' slots by cell (warpdem.reorder): Morton keys, gathers of
per-slot rows, and the contact rows' partners renumbered (each row again ascending)."""

from typing import Any

import warp as wp

MORTON_OFFSET = 1 << 20
"""Added to each cell coordinate (floor(x / cell)) before it is clamped to [0, 2^21): cells from
-2^20 to 2^20 - 1 along each axis keep distinct coordinates."""


@wp.func
def spread_bits(v: wp.uint64) -> wp.uint64:
    """The low 21 bits of v spread to every third bit (bit k to bit 3k)."""
    v = v & wp.uint64(0x1FFFFF)
    v = (v | (v << wp.uint64(32))) & wp.uint64(0x1F00000000FFFF)
    v = (v | (v << wp.uint64(16))) & wp.uint64(0x1F0000FF0000FF)
    v = (v | (v << wp.uint64(8))) & wp.uint64(0x100F00F00F00F00F)
    v = (v | (v << wp.uint64(4))) & wp.uint64(0x10C30C30C30C30C3)
    v = (v | (v << wp.uint64(2))) & wp.uint64(0x1249249249249249)
    return v


@wp.func
def cell_coordinate(x: float, inv_cell: float) -> wp.uint64:
    """floor(x / cell) + MORTON_OFFSET, clamped to [0, 2^21 - 1]."""
    c = wp.floor(x * inv_cell) + float(MORTON_OFFSET)
    return wp.uint64(wp.clamp(c, 0.0, float((1 << 21) - 1)))


@wp.kernel(enable_backward=False)
def morton_cell_keys(
    positions: wp.array(dtype=wp.vec3),
    active: wp.array(dtype=wp.int32),
    inv_cell: float,
    keys: wp.array(dtype=wp.uint64),
    slots: wp.array(dtype=wp.int32),
):
    """keys[i]: the Morton key of slot i's cell (x / cell, floored), one past every key (2^63)
    for a free slot, so that free slots sort last; slots[i] = i (the values the sort carries)."""
    i = wp.tid()
    key = wp.uint64(1) << wp.uint64(63)
    if active[i] != 0:
        x = positions[i]
        key = (spread_bits(cell_coordinate(x[0], inv_cell)) | (spread_bits(cell_coordinate(x[1], inv_cell)) << wp.uint64(1))
               | (spread_bits(cell_coordinate(x[2], inv_cell)) << wp.uint64(2)))
    keys[i] = key
    slots[i] = i


@wp.kernel(enable_backward=False)
def invert_order(order: wp.array(dtype=wp.int32), new_slot: wp.array(dtype=wp.int32)):
    """new_slot[order[s]] = s."""
    s = wp.tid()
    new_slot[order[s]] = s


@wp.kernel(enable_backward=False)
def gather_slots(source: wp.array(dtype=Any), order: wp.array(dtype=wp.int32), target: wp.array(dtype=Any)):
    """target[s] = source[order[s]]."""
    s = wp.tid()
    target[s] = source[order[s]]


@wp.kernel(enable_backward=False)
def gather_slot_rows(source: wp.array2d(dtype=Any), order: wp.array(dtype=wp.int32), target: wp.array2d(dtype=Any)):
    """target[s, k] = source[order[s], k]."""
    s, k = wp.tid()
    target[s, k] = source[order[s], k]


@wp.kernel(enable_backward=False)
def renumber_contact_rows(
    new_slot: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    other: wp.array2d(dtype=wp.int32),
    spring: wp.array2d(dtype=wp.vec3),
    rolling: wp.array2d(dtype=wp.vec3),
):
    """Contact rows (full layout, rows already moved) with their particle partners renumbered
    (p < n becomes new_slot[p]; planes, listed as n + p, stay) and each row sorted again ascending
    in partner by insertion, the springs (and rolling springs, where the rows have columns) moved
    along."""
    i = wp.tid()
    n = new_slot.shape[0]
    for k in range(count[i]):
        p = other[i, k]
        if p < n:
            p = new_slot[p]
        # insert entry k among the first k (already ascending)
        s = spring[i, k]
        r = wp.vec3(0.0)
        if rolling.shape[1] > 0:
            r = rolling[i, k]
        j = k
        while j > 0:
            if other[i, j - 1] < p:
                break
            other[i, j] = other[i, j - 1]
            spring[i, j] = spring[i, j - 1]
            if rolling.shape[1] > 0:
                rolling[i, j] = rolling[i, j - 1]
            j -= 1
        other[i, j] = p
        spring[i, j] = s
        if rolling.shape[1] > 0:
            rolling[i, j] = r
