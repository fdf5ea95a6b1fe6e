"""Make an instrumented copy of the tree: the mesh-wall kernel reads the SM's cycle counter
(``clock64``) at its stage boundaries, so a GPU run shows where ONE thread's time goes.

The library's kernel is not changed: this copies the tree's kernels/, warpdem/, scenes/ and
benchmarks/ into ``DEST`` and
edits the copy's kernels/mesh.py, kernels/contacts.py and warpdem/solver.py by exact text
replacement. Every replacement must match once; if the kernel's code moved, this stops with
the text it could not find (then update the anchors below).

In the copy, environment variables select what is compiled in:
    WARPDEM_PROBE=1     write the stage clocks into warpdem.solver.PROBE_CLOCKS (particle, 10)
    WARPDEM_NOINLINE=1  compile the candidate, closest-point, collect and response funcs out of line

Usage (on the GPU machine, warp on PYTHONPATH):
    python3 benchmarks/mesh_stage_clocks/make_probe_copy.py /tmp/probe
    cd /tmp/probe && WARPDEM_PROBE=1 PYTHONPATH=$PWD:$PYTHONPATH \
        python3 benchmarks/mesh_stage_clocks/probe_mesh.py

Columns of PROBE_CLOCKS: 0..6 the clock at the kernel's start, after the old rows are copied (and, with candidate rows, before the row is looked up),
after the wall loop (BVH walks, rules 1 and 2), after the new rows are written, after the
forces, after the ended contacts' books, at the end; 8 and 9 minus the cycles spent in pass 1
(BVH walk or candidate row, one candidate per triangle) and pass 2 (rules 1 and 2), summed over walls;
10 and 11 the cycles of pass 1 spent creating the hit lists and sorting them, summed over walls.
"""

import pathlib
import shutil
import sys

CLOCK_FUNC = '''PROBE = os.environ.get("WARPDEM_PROBE") == "1"
NOINLINE = os.environ.get("WARPDEM_NOINLINE") == "1"
INL = False if NOINLINE else None


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return clock64();
#else
return (long long)__builtin_readcyclecounter();
#endif
""")
def cycle_clock() -> wp.int64: ...


MESH_SLOTS = 8
'''


def probed(text: str, indent: str) -> str:
    """A line of the probe copy, compiled in only with WARPDEM_PROBE=1."""
    return f"{indent}if wp.static(PROBE):\n{indent}    {text}\n"


def mark(column: int, indent: str) -> str:
    return probed(f"stage_clock[i, {column}] = cycle_clock()", indent)


MESH_EDITS = [
    ("import functools\nimport math\n", "import functools\nimport math\nimport os\n"),
    ("MESH_SLOTS = 8\n", CLOCK_FUNC),
    ("@wp.func\ndef closest_point_on_triangle(", "@wp.func(inline=INL)\ndef closest_point_on_triangle("),
    ("@wp.func\ndef mesh_candidate(", "@wp.func(inline=INL)\ndef mesh_candidate("),
    ("    @wp.func\n    def collect_wall_contacts(", "    @wp.func(inline=INL)\n    def collect_wall_contacts("),
    ("        row_last: int,\n    ) -> KeptContacts:",
     "        row_last: int,\n        stage_clock: wp.array2d(dtype=wp.int64),\n    ) -> KeptContacts:"),
    ("        hit_code = HitInts()  # face * 4 + feature",
     "        if wp.static(PROBE):\n            t_pass1 = cycle_clock()\n            stage_clock[i, 8] = stage_clock[i, 8] + t_pass1\n"
     "        hit_code = HitInts()  # face * 4 + feature"),
    ("        hit_gap = HitFloats()\n        hits = int(0)\n",
     "        hit_gap = HitFloats()\n"
     "        if wp.static(PROBE):\n            stage_clock[i, 10] = stage_clock[i, 10] + (cycle_clock() - t_pass1)\n"
     "        hits = int(0)\n"),
    ("        # in ascending face order: rules 1 and 2 then see",
     "        if wp.static(PROBE):\n            t_sort = cycle_clock()\n"
     "        # in ascending face order: rules 1 and 2 then see"),
    ("        tolerance = ON_TRIANGLE_TOLERANCE * r\n        tie = GAP_TIE * r\n        for h in range(hits):",
     "        if wp.static(PROBE):\n            tq = cycle_clock()\n            stage_clock[i, 8] = stage_clock[i, 8] - tq\n"
     "            stage_clock[i, 9] = stage_clock[i, 9] + tq\n"
     "            stage_clock[i, 11] = stage_clock[i, 11] + (tq - t_sort)\n"
     "        tolerance = ON_TRIANGLE_TOLERANCE * r\n        tie = GAP_TIE * r\n        for h in range(hits):"),
    ("        return kept\n\n    return collect_wall_contacts",
     "        if wp.static(PROBE):\n            stage_clock[i, 9] = stage_clock[i, 9] - cycle_clock()\n"
     "        return kept\n\n    return collect_wall_contacts"),
    ("        summary: ContactSummary,\n        first_slot: int,\n    ):\n        i = first_slot + wp.tid()",
     "        summary: ContactSummary,\n        first_slot: int,\n        stage_clock: wp.array2d(dtype=wp.int64),\n"
     "    ):\n        i = first_slot + wp.tid()"),
    ("        if active[i] == 0:\n            count_out[i] = 0\n            return\n        xi = positions[i]\n",
     mark(0, "        ") + "        if active[i] == 0:\n            count_out[i] = 0\n            return\n"
     "        xi = positions[i]\n"),
    ("        kept = KeptContacts()\n        kept.count = 0\n",
     "        kept = KeptContacts()\n        kept.count = 0\n" + mark(1, "        ")),
    ("candidate_faces, i, row_first, row_last)",
     "candidate_faces, i, row_first, row_last, stage_clock)"),
    ("        count = kept.count\n        kept_w = kept.wall\n        kept_n = kept.normal\n        kept_o = kept.overlap\n"
     "        for k in range(count):\n            wall_out",
     mark(2, "        ") + "        count = kept.count\n        kept_w = kept.wall\n        kept_n = kept.normal\n"
     "        kept_o = kept.overlap\n        for k in range(count):\n            wall_out"),
    ("        count_out[i] = count\n\n", "        count_out[i] = count\n" + mark(3, "        ") + "\n"),
    ("        if wp.static(track_energy and not report):\n            # old contacts no new one continues",
     mark(4, "        ") + "        if wp.static(track_energy and not report):\n"
     "            # old contacts no new one continues"),
    ("        if wp.static(not report):\n            if wp.static(apart):",
     mark(5, "        ") + "        if wp.static(not report):\n            if wp.static(apart):"),
    ("                wp.atomic_min(alarms, ALARM_OVERLAP, i)\n\n    return mesh_contact_kernel",
     "                wp.atomic_min(alarms, ALARM_OVERLAP, i)\n" + mark(6, "        ")
     + "\n    return mesh_contact_kernel"),
]


def eval_mark(column: int, indent: str) -> str:
    return probed(f"eval_clock[i * lanes + lane, {column}] = cycle_clock()", indent)


EVAL_EDITS = [
    ("    alarms: wp.array(dtype=wp.int32),\n    first_slot: int,\n):\n    \"\"\"The candidate of each entry k",
     "    alarms: wp.array(dtype=wp.int32),\n    first_slot: int,\n    eval_clock: wp.array2d(dtype=wp.int64),\n):\n"
     "    \"\"\"The candidate of each entry k"),
    ("    slot, lane = wp.tid()\n    i = first_slot + slot\n",
     "    slot, lane = wp.tid()\n    i = first_slot + slot\n" + eval_mark(0, "    ")),
    ("    if together == 1:\n        lanes_barrier(lanes)\n",
     eval_mark(1, "    ") + "    if together == 1:\n        lanes_barrier(lanes)\n" + eval_mark(2, "    ")),
    ("    if count >= 0 and first == 0:\n        kept_count[i] = placed\n",
     eval_mark(3, "    ") + "    if count >= 0 and first == 0:\n        kept_count[i] = placed\n" + eval_mark(4, "    ")),
]
"""Stage clocks of the row candidates' launch (``evaluate_row_candidates``), a row a lane of each
particle (``PROBE_EVAL_CLOCKS``, (particle_count * lanes, 5)): at its start, after the candidates,
after the lanes' barrier, after rule 1 and the kept list, at the end."""

BUILD_EDITS = [
    ("    alarms: wp.array(dtype=wp.int32),\n    first_slot: int,\n):\n    \"\"\"Fill each particle's candidate row",
     "    alarms: wp.array(dtype=wp.int32),\n    first_slot: int,\n    build_clock: wp.array2d(dtype=wp.int64),\n):\n"
     "    \"\"\"Fill each particle's candidate row"),
    ("    i = first_slot + wp.tid()\n    if active[i] == 0:\n        row_count[i] = -1",
     "    i = first_slot + wp.tid()\n" + probed("build_clock[i, 0] = cycle_clock()", "    ")
     + "    if active[i] == 0:\n        row_count[i] = -1"),
    ("    head = RowBuildInts()  # the first ROW_BUILD_LOCAL entries, sorted in the thread's own memory\n",
     "    head = RowBuildInts()  # the first ROW_BUILD_LOCAL entries, sorted in the thread's own memory\n"
     + probed("t_walls = cycle_clock()", "    ")),
    ("                    closest = closest_point_on_triangle(xb, triangle_vertex(corners, g, 0),",
     probed("t_c = cycle_clock()", "                    ")
     + "                    closest = closest_point_on_triangle(xb, triangle_vertex(corners, g, 0),"),
    ("                    offset = closest.point - xb\n",
     "                    offset = closest.point - xb\n"
     + probed("build_clock[i, 2] = build_clock[i, 2] + (cycle_clock() - t_c)", "                    ")
     + probed("build_clock[i, 4] = build_clock[i, 4] + wp.int64(1)", "                    ")),
    ("    if count > capacity:\n        wp.atomic_max(alarms, ALARM_MESH_CANDIDATE_OVERFLOW, count)",
     probed("build_clock[i, 1] = cycle_clock() - t_walls", "    ")
     + "    if count > capacity:\n        wp.atomic_max(alarms, ALARM_MESH_CANDIDATE_OVERFLOW, count)"),
    ("    row_count[i] = count\n\n\n@wp.func_native",
     "    row_count[i] = count\n" + probed("build_clock[i, 3] = cycle_clock()", "    ") + "\n\n@wp.func_native"),
]
"""Stage clocks of the candidate rows' build (``build_mesh_candidate_rows``, ``PROBE_BUILD_CLOCKS``,
(particle_count, 5)): 0 its start, 3 its end, 1 the cycles of the loop over the walls (box tests, BVH
walks, the triangles' closest points and the row's insertion sort), 2 those of the closest points
alone, 4 how many triangles the BVH walks returned."""

NOINLINE_DECORATOR = "    @wp.func(inline=False if __import__('os').environ.get('WARPDEM_NOINLINE') == '1' else None)\n"
CONTACT_EDITS = [
    ("    @wp.func\n    def stored_energy(", NOINLINE_DECORATOR + "    def stored_energy("),
    ("    @wp.func\n    def contact_response(", NOINLINE_DECORATOR + "    def contact_response("),
]

SOLVER_EDITS = [
    ("            *report_rows, self._no_summary if summary is None else summary, first])\n",
     "            *report_rows, self._no_summary if summary is None else summary, first, probe_array(m)])\n"),
    ("            self.kept_entries, self.kept_count, alarms, first])",
     "            self.kept_entries, self.kept_count, alarms, first, eval_probe_array(m)])"),
    ("            w.lower, w.upper, w.origin, w.linear_velocity, w.angular_velocity, self.faces, self.count, alarms, first])",
     "            w.lower, w.upper, w.origin, w.linear_velocity, w.angular_velocity, self.faces, self.count, alarms, first,\n"
     "            build_probe_array(m)])"),
    ("@dataclass\nclass ContactReport:", '''def probe_clocks(name, rows, columns, device):
    """The probe copy's clock array ``name`` of this module, (rows, columns) int64, made again where
    its shape or device changed."""
    a = globals().get(name)
    if a is None or a.shape != (rows, columns) or a.device != device:
        a = globals()[name] = wp.zeros((rows, columns), dtype=wp.int64, device=device)
    return a


def build_probe_array(m):
    """Stage clocks of the candidate rows' build (probe copy only)."""
    return probe_clocks("PROBE_BUILD_CLOCKS", m.particle_count, 5, m.device)


def eval_probe_array(m):
    """Stage clocks of the row candidates' launch (probe copy only), a row a lane."""
    return probe_clocks("PROBE_EVAL_CLOCKS", m.particle_count * MESH_CANDIDATE_LANES, 5, m.device)


def probe_array(m):
    """Stage clocks of the mesh kernel (probe copy only)."""
    return probe_clocks("PROBE_CLOCKS", m.particle_count, 12, m.device)


@dataclass
class ContactReport:'''),
]


def edit(path: pathlib.Path, edits):
    text = path.read_text()
    for old, new in edits:
        if text.count(old) != 1:
            sys.exit(f"{path}: anchor found {text.count(old)} times, expected once:\n{old}")
        text = text.replace(old, new)
    path.write_text(text)


def main():
    dest = pathlib.Path(sys.argv[1]).resolve()
    root = pathlib.Path(__file__).resolve().parents[2]
    dest.mkdir(parents=True, exist_ok=True)
    for part in ("kernels", "warpdem", "scenes", "benchmarks"):
        shutil.copytree(root / part, dest / part, dirs_exist_ok=True,
                        ignore=shutil.ignore_patterns("__pycache__", ".bench_cache"))
    edit(dest / "kernels" / "mesh.py", MESH_EDITS + EVAL_EDITS + BUILD_EDITS)
    edit(dest / "kernels" / "contacts.py", CONTACT_EDITS)
    edit(dest / "warpdem" / "solver.py", SOLVER_EDITS)
    print(f"instrumented copy in {dest}")


if __name__ == "__main__":
    main()
