"""Shared fixtures: every physics test runs on the CPU and, where CUDA exists, on CUDA too."""

import pytest
import warp as wp

wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
wp.init()

DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() > 0 else [])


def pytest_generate_tests(metafunc):
    if "device" in metafunc.fixturenames:
        metafunc.parametrize("device", DEVICES)


