"""The CUDA resources of the step's heaviest kernels, without a GPU: registers a thread and local
frame (stack: thread-local arrays and spills) as NVRTC compiles them for sm_90 (the H100), read
from the cubin's ``.nv.info`` records, and the occupancy they allow at 256, 128 and 64 threads a
block (65,536 registers and 64 warps an SM).

Nsight Compute on an H100 found the dense block's contact kernel at 255 registers and 11.5 %
achieved occupancy (benchmarks/RESULTS.md); this shows the same figures on any machine, for each
effect the scene compiles in, so a change to a kernel can be checked before device time is spent.

    python benchmarks/cuda_resources.py                 # the dense block's contact kernel, 6 configurations
    python benchmarks/cuda_resources.py --unroll-planes # with the plane loop unrolled as on the CPU
    python benchmarks/cuda_resources.py --trial         # also the trial scene's mesh contact kernel
"""

from __future__ import annotations

import argparse
import contextlib
import os
import struct
import sys
import tempfile
import warnings

import warp as wp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

EIATTR_REGCOUNT = 0x2F
EIATTR_FRAME_SIZE = 0x11
EIFMT_SVAL = 0x04


def kernel_resources(cubin: str) -> dict[str, dict]:
    """{kernel symbol: {"registers": n, "frame": bytes, "code": bytes}} of a cubin (ELF64), from the
    records of its ``.nv.info`` section (EIATTR_REGCOUNT and EIATTR_FRAME_SIZE, keyed by the
    kernel's symbol) and the size of the kernel's ``.text.<symbol>`` section (its machine code)."""
    data = open(cubin, "rb").read()
    (section_offset,) = struct.unpack_from("<Q", data, 0x28)
    entry_size, entries, names_index = struct.unpack_from("<HHH", data, 0x3A)
    sections = [struct.unpack_from("<IIQQQQIIQQ", data, section_offset + k * entry_size) for k in range(entries)]

    def string(table: int, offset: int) -> str:
        start = sections[table][4] + offset
        return data[start:data.index(b"\0", start)].decode()

    section_names = [string(names_index, section[0]) for section in sections]
    symtab = section_names.index(".symtab")
    symbol_count = sections[symtab][5] // 24
    symbol_names = [string(sections[symtab][6], struct.unpack_from("<I", data, sections[symtab][4] + 24 * k)[0])
                    for k in range(symbol_count)]
    code = {section_name[len(".text."):]: section[5] for section_name, section in zip(section_names, sections)
            if section_name.startswith(".text.")}
    found: dict[str, dict] = {}
    for section_name, section in zip(section_names, sections):
        if section_name != ".nv.info":
            continue
        p, end = section[4], section[4] + section[5]
        while p < end:
            fmt, attribute = data[p], data[p + 1]
            if fmt != EIFMT_SVAL:
                p += 4
                continue
            (size,) = struct.unpack_from("<H", data, p + 2)
            if attribute in (EIATTR_REGCOUNT, EIATTR_FRAME_SIZE) and size == 8:
                symbol, value = struct.unpack_from("<II", data, p + 4)
                found.setdefault(symbol_names[symbol], {})[
                    "registers" if attribute == EIATTR_REGCOUNT else "frame"] = value
            p += 4 + size
    return {symbol: dict(value, code=code.get(symbol, 0)) for symbol, value in found.items() if "registers" in value}


def occupancy(registers: int, block_dim: int) -> float:
    """Theoretical occupancy of an sm_90 SM (warps resident / 64) at ``registers`` a thread."""
    warp_registers = -(-max(registers, 1) // 8) * 8 * 32
    warps_by_registers = 65536 // warp_registers
    warps_per_block = block_dim // 32
    blocks = min(warps_by_registers // warps_per_block, 32, 64 // warps_per_block)
    return blocks * warps_per_block / 64.0


def compile_resources(kernel: wp.Kernel) -> dict:
    """The resources of ``kernel`` compiled alone for sm_90 (its module, to a cubin)."""
    folder = tempfile.mkdtemp(prefix="warpdem_cubin_")
    paths = wp.compile_aot_module(kernel.module, arch=90, module_dir=folder, use_ptx=False)
    found = [r for path in paths for symbol, r in kernel_resources(str(path)).items()
             if symbol.startswith(kernel.get_mangled_name())]
    if len(found) != 1:
        raise RuntimeError(f"expected one kernel {kernel.get_mangled_name()} in {paths}, found {found}")
    return found[0]


CONFIGURATIONS = {
    "default (EPSD + ledger)": {"rolling_model": "epsd", "track_energy": True},
    "EPSD": {"rolling_model": "epsd", "track_energy": False},
    "constant + ledger": {"rolling_model": "constant", "track_energy": True},
    "constant": {"rolling_model": "constant", "track_energy": False},
    "no rolling + ledger": {"rolling_friction": 0.0, "track_energy": True},
    "bare": {"rolling_friction": 0.0, "track_energy": False},
}
"""The dense block's effects, as bench_effects.py switches them."""


@contextlib.contextmanager
def cuda_choices(unroll_planes: bool = False):
    """Build on the CPU as CUDA builds: full rows, the plane loop as ``unroll_planes``."""
    import warpdem.solver as solver_module

    choices = (solver_module.UNROLL_PLANES, solver_module.KICK_EMPTIES_CELLS, solver_module.ROW_CANDIDATES_FIRST,
               solver_module.MESH_BESIDE_PAIRS, solver_module.SCREEN_PARTNERS)
    saved = solver_module.HALF_PAIRS_ON_CPU, [dict(choice) for choice in choices]
    solver_module.make_cuda_choices_on_the_cpu()
    solver_module.UNROLL_PLANES["cpu"] = unroll_planes
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        solver_module.HALF_PAIRS_ON_CPU = saved[0]
        for choice, before in zip(choices, saved[1]):
            choice.update(before)


def dense_contact_kernel(*, unroll_planes: bool = False, **options) -> wp.Kernel:
    """The contact kernel CUDA builds for the dense block in its box (bench_settling.build, skin 0.4)."""
    import bench_settling

    with cuda_choices(unroll_planes):
        sim = bench_settling.build(1000, "cpu", 0.4, **options)
    return sim.solver._contact_kernel


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--unroll-planes", action="store_true", help="the plane loop unrolled, as on the CPU")
    parser.add_argument("--trial", action="store_true", help="also the trial scene's mesh contact kernel")
    parser.add_argument("--screen-partners", choices=("always", "rolling", "never"), default=None,
                        help="the contact kernel's partner screen (default: CUDA's choice, SCREEN_PARTNERS)")
    args = parser.parse_args(argv)
    import warpdem.solver as solver_module

    if args.screen_partners is not None:
        solver_module.SCREEN_PARTNERS["cuda"] = args.screen_partners
    wp.config.quiet = True
    wp.init()
    print(f"NVRTC, sm_90, warp {wp.__version__}; plane loop {'unrolled' if args.unroll_planes else 'at run time'}")
    print(f"{'kernel':<40} {'registers':>9} {'frame B':>8} {'code KB':>8} | occupancy at 256 / 128 / 64 threads a block")
    rows = [(f"dense contacts, {label}", dense_contact_kernel(unroll_planes=args.unroll_planes, **options))
            for label, options in CONFIGURATIONS.items()]
    if args.trial:
        import bench_mesh_kernel

        from warpdem.kernels.mesh import evaluate_row_candidates

        with cuda_choices(args.unroll_planes):
            trial = bench_mesh_kernel.build(argparse.Namespace(neighbor_skin=None, device="cpu", feed_rate=400.0,
                                                               fill=0.05, cache=tempfile.mkdtemp()))
        rows.append(("trial mesh contacts", trial.solver._mesh_kernel))
        if trial.solver.mesh_rows.evaluated_first:
            rows.append(("trial mesh row candidates", evaluate_row_candidates))
        rows.append(("trial particle contacts", trial.solver._contact_kernel))
    for label, kernel in rows:
        r = compile_resources(kernel)
        print(f"{label:<40} {r['registers']:>9} {r.get('frame', 0):>8} {r['code'] / 1024:>8.1f} | "
              + " / ".join(f"{occupancy(r['registers'], b) * 100:.1f} %" for b in (256, 128, 64)), flush=True)


if __name__ == "__main__":
    main()
