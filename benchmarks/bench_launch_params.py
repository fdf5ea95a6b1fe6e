"""Benchmark: what one launch of a trivial kernel costs in a CUDA graph, against how many array
parameters the kernel takes (the step's kernels take 20 to 65) and the threads per block.

At a few hundred particles the step is latency-bound: each of its kernels costs at least its
launch inside the graph. This measures that floor, so that a kernel's time at small N can be read
against it (e.g. the mesh kernel with no particle active, in ``bench_mesh_kernel.py``).

    python benchmarks/bench_launch_params.py --device cuda:0
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import tempfile
import time

import warp as wp


def trivial_kernel(arrays: int):
    """A kernel of ``arrays`` int32 array parameters whose threads write their index into the first."""
    params = ", ".join(f"a{k}: wp.array(dtype=wp.int32)" for k in range(arrays))
    source = (f"import warp as wp\n\n\n@wp.kernel(enable_backward=False, module='unique')\n"
              f"def trivial({params}):\n    i = wp.tid()\n    a0[i] = i\n")
    path = os.path.join(tempfile.mkdtemp(prefix="warpdem_params_"), f"trivial_{arrays}.py")
    with open(path, "w") as f:
        f.write(source)
    spec = importlib.util.spec_from_file_location(f"trivial_{arrays}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.trivial


def seconds_per_launch(kernel, arrays, threads: int, block: int, launches: int, device) -> float:
    """Best of 5 replays of a graph of ``launches`` launches, per launch."""
    wp.launch(kernel, dim=threads, inputs=arrays, device=device, block_dim=block)
    wp.synchronize_device(device)
    with wp.ScopedCapture(device=device) as capture:
        for _ in range(launches):
            wp.launch(kernel, dim=threads, inputs=arrays, device=device, block_dim=block)
    best = float("inf")
    for _ in range(5):
        wp.synchronize_device(device)
        started = time.perf_counter()
        wp.capture_launch(capture.graph)
        wp.synchronize_device(device)
        best = min(best, (time.perf_counter() - started) / launches)
    return best


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--threads", type=int, default=864, help="threads a launch (the trial scene's slots)")
    parser.add_argument("--arrays", type=int, nargs="+", default=[1, 8, 32, 64])
    parser.add_argument("--blocks", type=int, nargs="+", default=[256, 64])
    parser.add_argument("--launches", type=int, default=200)
    args = parser.parse_args(argv)
    wp.init()
    device = wp.get_device(args.device)
    if not device.is_cuda:
        raise SystemExit(f"--device must be a CUDA device (graph launches), got {args.device}")
    print(f"device {device.name}, {args.threads} threads a launch, graph of {args.launches} launches")
    print(f"{'arrays':>7} {'block':>6} {'us/launch':>10}")
    for count in args.arrays:
        kernel = trivial_kernel(count)
        arrays = [wp.zeros(args.threads, dtype=wp.int32, device=device) for _ in range(count)]
        for block in args.blocks:
            t = seconds_per_launch(kernel, arrays, args.threads, block, args.launches, device)
            print(f"{count:>7} {block:>6} {t * 1e6:>10.2f}", flush=True)


if __name__ == "__main__":
    main()
