"""Wall time of a captured graph's replays (CUDA, or Warp's CPU graphs), for the benchmarks that
time a graph shape rather than a simulation."""

from __future__ import annotations

import statistics
import time

import warp as wp


def seconds_per_replay(device, record, replays: int, repeats: int) -> float:
    """Median wall time [s] of one replay of the graph that ``record()`` captures (its launches),
    over ``repeats`` runs of ``replays`` replays each, after one replay to warm up; the device is
    synchronised around each run."""
    with wp.ScopedCapture(device=device) as capture:
        record()
    graph = capture.graph
    wp.capture_launch(graph)  # warm-up
    samples = []
    for _ in range(repeats):
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        for _ in range(replays):
            wp.capture_launch(graph)
        wp.synchronize_device(device)
        samples.append((time.perf_counter() - t0) / replays)
    return statistics.median(samples)
