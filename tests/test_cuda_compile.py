"""On a machine without a GPU the CUDA kernels still compile (NVRTC, PTX for sm_90, the H100's
architecture): a CUDA-only code-generation error then shows on any machine, not first on the
GPU. The mesh-wall kernel's local memory per thread is bounded too: on an H100 its time grew with
the threads per block while its per-thread lists were 2.4 KB (benchmarks/RESULTS.md)."""

import importlib
import os
import pkgutil
import re
import sys
import warnings

import pytest
import warp as wp

import warpdem as wd

from test_scenes import load

pytestmark = pytest.mark.skipif(wp.get_cuda_device_count() > 0,
                                reason="a GPU is present: the CUDA parametrisations run the kernels themselves")

MESH_LOCAL_BYTES_LIMIT = 1536
"""Local memory of one mesh-kernel thread [bytes] (measured: 1088 after the hit lists were cut to
face, feature and gap; 2432 before)."""


def kernels_of(value, seen=None):
    """Every wp.Kernel reachable from ``value``'s attributes (a solver and its parts)."""
    seen = set() if seen is None else seen
    if id(value) in seen:
        return []
    seen.add(id(value))
    found = []
    for item in getattr(value, "__dict__", {}).values():
        if isinstance(item, wp.Kernel):
            found.append(item)
        elif type(item).__module__.startswith("warpdem"):
            found += kernels_of(item, seen)
    return found


def module_level_kernels():
    """The kernels defined at module level in warpdem.kernels.*."""
    found = []
    package = importlib.import_module("warpdem.kernels")
    for info in pkgutil.iter_modules(package.__path__):
        module = importlib.import_module(f"warpdem.kernels.{info.name}")
        found += [k for k in vars(module).values() if isinstance(k, wp.Kernel)]
    return found


def compile_ptx(module, folder) -> str:
    try:
        paths = wp.compile_aot_module(module, arch=90, module_dir=str(folder), use_ptx=True)
    except RuntimeError as error:
        if "nvrtc" in str(error).lower():
            pytest.skip(f"no NVRTC in this Warp build: {error}")
        raise
    return "".join(p.read_text() for p in paths)


def local_bytes(ptx: str) -> int:
    return max([int(b) for b in re.findall(r"__local_depot\d+\[(\d+)\]", ptx)], default=0)


def test_cuda_kernels_of_the_shipped_scenes_compile(tmp_path):
    """The trial transfer (mesh walls, belts, factory, EPSD rolling; with mesh candidate rows and
    without), the same with rocks (clumps) and the dense settling block's kernels (planes, with the energy ledger and without), plus
    every module-level kernel, compile to PTX; the mesh kernel stays within its local memory."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trial = load("trial_transfer")
        # a neighbour skin keeps mesh candidate rows (their kernel, the mesh kernel reading them);
        # without one the mesh kernel walks the BVHs alone
        sims = [trial.build(device="cpu", feed_rate=100.0, duration_hint=0.5, neighbor_skin=0.4),
                trial.build(device="cpu", feed_rate=100.0, duration_hint=0.5, neighbor_skin=0.0),
                trial.build(device="cpu", feed_rate=100.0, shape="rock3", duration_hint=0.5)]
        assert sims[0].solver.mesh_rows is not None and sims[1].solver.mesh_rows is None
        rock = wd.Material(density=2500.0, shear_modulus=1e8, poisson_ratio=0.25, restitution=0.5,
                           static_friction=0.5, rolling_friction=0.05)
        for track_energy in (True, False):
            scene = wd.Scene()
            scene.add_box((0.0, 0.0, 0.0), (0.1, 0.1, 0.3), rock)
            scene.add_spheres([(0.02, 0.02, 0.02), (0.05, 0.05, 0.05)], 0.01, rock)
            sims.append(wd.Simulation(scene, device="cpu", neighbor_skin=0.4, track_energy=track_energy))
    modules = {}
    for kernel in module_level_kernels() + [k for sim in sims for k in kernels_of(sim.solver)]:
        modules[kernel.module.name] = kernel.module
    assert len(modules) >= 8
    mesh_local = []
    entries = ""
    for k, (name, module) in enumerate(sorted(modules.items())):
        ptx = compile_ptx(module, tmp_path / str(k))
        assert ".entry" in ptx, f"{name}: no kernel in the PTX"
        entries += "".join(re.findall(r"\.entry\s+(\w+)", ptx))
        if "mesh_contact_kernel" in name:
            mesh_local.append(local_bytes(ptx))
    assert len(mesh_local) >= 3, "the mesh-wall kernels (rows, no rows, report) among the compiled modules"
    assert "build_mesh_candidate_rows" in entries
    assert max(mesh_local) <= MESH_LOCAL_BYTES_LIMIT, f"mesh kernel local memory {mesh_local} B per thread"


def test_dense_contact_kernel_registers_leave_room_for_warps():
    """The contact kernel CUDA builds for the dense block (full rows, the plane loop at run time)
    compiles for sm_90 with its defaults (EPSD rolling, the ledger) in at most 168 registers, and
    without the ledger in 128: two 256-thread blocks an SM (25 % occupancy). With the plane loop
    unrolled, as on the CPU, and the ended contacts booked after the pair loop, the default build
    took 255 registers and 160 B of spills, and Nsight Compute measured 11.5 % occupancy on an
    H100 (benchmarks/RESULTS.md)."""
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
    import cuda_resources

    default = cuda_resources.compile_resources(cuda_resources.dense_contact_kernel(rolling_model="epsd"))
    # 224 B of the frame are the EPSD row copies; 168 registers let three 128-thread blocks share an SM
    assert default["registers"] <= 168 and default["frame"] <= 256, default
    assert cuda_resources.occupancy(default["registers"], 128) >= 0.1875
    lean = cuda_resources.compile_resources(
        cuda_resources.dense_contact_kernel(rolling_model="constant", track_energy=False))
    assert lean["registers"] <= 128 and lean["frame"] <= 128, lean
    assert cuda_resources.occupancy(lean["registers"], 256) == 0.25
