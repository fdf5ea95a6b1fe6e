"""Device memory per sphere (issue #8): the dense settling block of benchmarks/bench_settling.py
(Hertz-Mindlin, tangential history, EPSD rolling friction, rows of bench_settling.MAX_CONTACTS, and
the library's default rows: the same 8 columns, grown only where a particle needs more)
holds at most 500 bytes per sphere, every array the simulation holds counted, so that 100 million
spheres fit on an 80 GB card. The watchdog's copy of the last good state is not counted: it takes
device memory only while a quarter of the free memory holds it (``warpdem.watchdog.
SNAPSHOT_FREE_FRACTION``), else it is kept in host memory.

Counted on the CPU at small N, honestly per sphere: every array whose first dimension is the
particle count scales with N and is divided by it; the cell list's bucket table (a power of two
of at least 2 N buckets, at least MIN_BUCKETS) is charged at its worst large-N size, 4 buckets
(16 bytes) per sphere; everything else must be a few kilobytes that do not grow with N.

The budget is for the card, so it is counted on the full contact rows that CUDA holds
(``warpdem.solver.HALF_PAIRS_ON_CPU = False``); the CPU's half pairs hold the reactions' loss terms
and a contact counter on top (host memory: checked apart).
"""

import os
import sys
import warnings

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
import bench_settling  # noqa: E402  (the benchmark's block and its inventory of the arrays held)

import warpdem.solver as solver_module  # noqa: E402

BUDGET = 500
"""Bytes per sphere."""
BUCKET_BYTES = 16
"""Worst case of the bucket table at large N: fewer than 4 N int32 buckets."""
FIXED_LIMIT = 64 * 1024
"""Bytes of the arrays that do not scale with N (alarms, planes, material pairs, counters)."""


def inventory(count: int, skin: float, *, half_pairs: bool = False, **options):
    """(bytes per slot of the per-slot arrays, {name: bytes} of the others but the bucket table),
    on CUDA's full contact rows unless ``half_pairs``."""
    previous = solver_module.HALF_PAIRS_ON_CPU
    solver_module.HALF_PAIRS_ON_CPU = half_pairs
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sim = bench_settling.build(count, "cpu", skin, **options)
            sim.step(2)
    finally:
        solver_module.HALF_PAIRS_ON_CPU = previous
    n = sim.model.particle_count
    per_slot, fixed = 0, {}
    for name, nbytes, shape in bench_settling.array_bytes(sim):
        if shape and shape[0] == n:
            per_slot += nbytes
        elif name != "solver.search.cell_head":
            fixed[name] = nbytes
    assert sim.solver.search.cell_head.shape[0] >= 2 * n  # the table the bucket charge stands for
    return per_slot / n, fixed


def test_dense_epsd_block_holds_at_most_500_bytes_per_sphere():
    small, fixed = inventory(1000, 0.0)
    large, _ = inventory(3000, 0.0)
    assert small == large, "per-slot arrays must not depend on N"
    assert sum(fixed.values()) < FIXED_LIMIT, f"arrays that do not scale with N grew: {fixed}"
    assert small + BUCKET_BYTES <= BUDGET, f"{small:.0f} + {BUCKET_BYTES} bytes per sphere"


def test_default_rows_hold_at_most_500_bytes_per_sphere():
    """The same block with the library's default rows (max_contacts_per_particle unset: 8 columns
    for equal spheres, growing only where a particle needs more, which this block never does)."""
    default, _ = inventory(1000, 0.0, max_contacts=None)
    assert default + BUCKET_BYTES <= BUDGET, f"{default:.0f} + {BUCKET_BYTES} bytes per sphere"
    assert default == inventory(1000, 0.0)[0]


def test_default_rows_with_a_skin_hold_at_most_500_bytes_per_sphere():
    """The block as the benchmarks run it on the GPU, with a neighbour skin of 0.4 R_min and the
    default rows: 16 neighbour columns for equal spheres, and the reference positions the skin
    needs (12 bytes) and the plane masks (4) on top."""
    skinned, fixed = inventory(1000, 0.4, max_contacts=None)
    assert sum(fixed.values()) < FIXED_LIMIT, f"arrays that do not scale with N grew: {fixed}"
    assert skinned + BUCKET_BYTES <= BUDGET, f"{skinned:.0f} + {BUCKET_BYTES} bytes per sphere"
    assert skinned == inventory(3000, 0.4, max_contacts=None)[0], "per-slot arrays must not depend on N"


def test_half_pairs_add_the_reaction_terms_and_a_counter():
    """The CPU's half pairs: the loss terms of each particle (5 vec3 and 2 floats, 68 bytes), its
    count of contacts with lower partners (4 bytes) and the rolling caps' shares (4 bytes: on full
    rows they are the angular estimate records' fourth component), nothing else."""
    full, _ = inventory(1000, 0.0)
    half, _ = inventory(1000, 0.0, half_pairs=True)
    assert half - full == 68 + 4 + 4


@pytest.mark.parametrize("options, change", [(dict(max_contacts=12), 4 * 32), (dict(rolling_friction=0.0), -8 * 12)])
def test_bytes_per_sphere_follow_the_rows(options, change):
    """The count above is not a constant: rows of 12 columns (the library's default before rows
    grew on overflow) hold 4 x 32 bytes per sphere more (28 of history and 4 of neighbour row a
    column, no skin); no rolling friction holds 8 x 12 fewer (no rolling springs; the rolling caps'
    shares take no bytes of their own on full rows)."""
    base, _ = inventory(1000, 0.0)
    other, _ = inventory(1000, 0.0, **options)
    assert other - base == change
