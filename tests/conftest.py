"""Shared fixtures: every physics test runs on the CPU and, where CUDA exists, on CUDA too."""

import pytest
import warp as wp

wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
wp.init()

DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() > 0 else [])


def pytest_generate_tests(metafunc):
    if "device" in metafunc.fixturenames:
        metafunc.parametrize("device", DEVICES)


# Mesh-wall contacts drop some sphere-triangle contacts on CUDA (found on H100 and H200, not yet
# fixed); Simulation refuses such scenes on CUDA, so their CUDA parametrisations are skipped
# unless WARPDEM_CUDA_MESHES=1 asks to run them (to work on the bug).
MESH_TEST_FILES = ("test_mesh.py", "test_belt.py", "test_scenes.py", "test_clump_factory_scenes.py")


def pytest_collection_modifyitems(config, items):
    import os

    if os.environ.get("WARPDEM_CUDA_MESHES", "") == "1":
        return
    skip = pytest.mark.skip(reason="mesh walls on CUDA: known bug (dropped contacts), see docs/walls_belts_factories.md")
    for item in items:
        if "cuda" in item.name and item.fspath.basename in MESH_TEST_FILES:
            callspec = getattr(item, "callspec", None)
            if callspec is not None and str(callspec.params.get("device", "")).startswith("cuda"):
                item.add_marker(skip)
