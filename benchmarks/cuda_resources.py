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


def kernel_resources(cubin: str) -> list[dict]:
    """[{"registers": n, "frame": bytes}] of each kernel of a cubin (ELF64), from the records of its
    ``.nv.info`` section (EIATTR_REGCOUNT and EIATTR_FRAME_SIZE, keyed by the kernel's symbol)."""
    data = open(cubin, "rb").read()
    (section_offset,) = struct.unpack_from("<Q", data, 0x28)
    entry_size, entries, names_index = struct.unpack_from("<HHH", data, 0x3A)
    sections = [struct.unpack_from("<IIQQQQIIQQ", data, section_offset + k * entry_size) for k in range(entries)]
    names_offset = sections[names_index][4]

    def name(offset):
        end = data.index(b"\0", names_offset + offset)
        return data[names_offset + offset:end].decode()

    found: dict[int, dict] = {}
    for section in sections:
        if name(section[0]) != ".nv.info":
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
                found.setdefault(symbol, {})["registers" if attribute == EIATTR_REGCOUNT else "frame"] = value
            p += 4 + size
    return [value for value in found.values() if "registers" in value]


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
    found = [r for path in paths for r in kernel_resources(str(path))]
    if len(found) != 1:
        raise RuntimeError(f"expected one kernel in {paths}, found {found}")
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

    saved = solver_module.HALF_PAIRS_ON_CPU, dict(solver_module.UNROLL_PLANES)
    solver_module.HALF_PAIRS_ON_CPU = False
    solver_module.UNROLL_PLANES["cpu"] = unroll_planes
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        solver_module.HALF_PAIRS_ON_CPU = saved[0]
        solver_module.UNROLL_PLANES.update(saved[1])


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
    args = parser.parse_args(argv)
    wp.config.quiet = True
    wp.init()
    print(f"NVRTC, sm_90, warp {wp.__version__}; plane loop {'unrolled' if args.unroll_planes else 'at run time'}")
    print(f"{'kernel':<40} {'registers':>9} {'frame B':>8} | occupancy at 256 / 128 / 64 threads a block")
    rows = [(f"dense contacts, {label}", dense_contact_kernel(unroll_planes=args.unroll_planes, **options))
            for label, options in CONFIGURATIONS.items()]
    if args.trial:
        import bench_mesh_kernel

        with cuda_choices(args.unroll_planes):
            trial = bench_mesh_kernel.build(argparse.Namespace(neighbor_skin=None, device="cpu", feed_rate=400.0,
                                                               fill=0.05, cache=tempfile.mkdtemp()))
        rows.append(("trial mesh contacts", trial.solver._mesh_kernel))
        rows.append(("trial particle contacts", trial.solver._contact_kernel))
    for label, kernel in rows:
        r = compile_resources(kernel)
        print(f"{label:<40} {r['registers']:>9} {r.get('frame', 0):>8} | "
              + " / ".join(f"{occupancy(r['registers'], b) * 100:.1f} %" for b in (256, 128, 64)), flush=True)


if __name__ == "__main__":
    main()
