"""Run a study's cases through Dask: a local cluster on this machine by default, a running
cluster given by its scheduler address, or one worker per GPU (each worker sees one device).

Each finished run is written at once to ``<out>/runs/<key>.json`` (written to a temporary file
and renamed, so an interrupted study never leaves half a record); cases whose record exists are
not run again, so a study that stopped resumes where it stopped.
"""

from __future__ import annotations

import json
import os
import sys
import time

from .cases import Case, StudySpec
from .measure import run_case

RUNS = "runs"
SPEC_FILE = "study.json"


def _write_json(path: str, data) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1, default=float)
    os.replace(tmp, path)


def finished_keys(out: str) -> set[str]:
    folder = os.path.join(out, RUNS)
    if not os.path.isdir(folder):
        return set()
    return {name[:-5] for name in os.listdir(folder) if name.endswith(".json")}


def load_records(out: str) -> list[dict]:
    folder = os.path.join(out, RUNS)
    records = []
    for name in sorted(os.listdir(folder)) if os.path.isdir(folder) else []:
        if name.endswith(".json"):
            with open(os.path.join(folder, name)) as f:
                records.append(json.load(f))
    return records


def _gpu_count() -> int:
    import warp as wp

    wp.init()
    return wp.get_cuda_device_count()


def make_client(*, scheduler: str | None = None, workers: int | None = None, gpus: int | None = None,
                workers_per_gpu: int = 1):
    """A Dask client and the device name the tasks use.

    ``scheduler``: address of a running scheduler (its workers decide their devices: tasks pass
    no device, so Warp's default applies). ``gpus``: a local cluster of ``workers_per_gpu``
    workers per GPU, each with ``CUDA_VISIBLE_DEVICES`` set to its GPU, tasks on "cuda:0".
    Otherwise: ``workers`` single-threaded CPU worker processes (default: one per core, each
    stepping on its one thread: ``WARPDEM_CPU_LANES=0``), tasks on "cpu".
    """
    from dask.distributed import Client, LocalCluster, Nanny, Scheduler, SpecCluster

    if scheduler:
        return Client(scheduler), None
    if gpus:
        if workers_per_gpu < 1:
            raise ValueError(f"workers_per_gpu must be >= 1, got {workers_per_gpu}")
        specs = gpu_worker_specs(gpus, workers_per_gpu, Nanny)
        cluster = SpecCluster(workers=specs, scheduler={"cls": Scheduler, "options": {"dashboard_address": None}},
                              silence_logs=40)
        return Client(cluster), "cuda:0"
    workers = workers or os.cpu_count() or 1
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    # one worker a core: a case's step keeps to its worker's thread (no second host thread, see
    # warpdem.solver.CPU_MESH_LANE), so cases do not crowd each other's cores and their times compare
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                           silence_logs=40, env={"WARPDEM_CPU_LANES": "0"})
    return Client(cluster), "cpu"


def gpu_worker_specs(gpus: int, workers_per_gpu: int, worker_class) -> dict:
    """Dask worker specs: ``workers_per_gpu`` single-threaded workers pinned to each of ``gpus`` GPUs."""
    if gpus < 1:
        raise ValueError(f"gpus must be >= 1, got {gpus}")
    specs = {}
    for gpu in range(gpus):
        for k in range(workers_per_gpu):
            specs[f"gpu{gpu}-{k}"] = {"cls": worker_class,
                                      "options": {"nthreads": 1, "env": {"CUDA_VISIBLE_DEVICES": str(gpu)}}}
    return specs


def _order(cases: list[Case]) -> list[Case]:
    """Seed by seed, and within a seed the longest first (small steps, references): a study cut
    short holds whole seeds, and the last runs to finish are short ones."""
    seeds = {seed: k for k, seed in enumerate(dict.fromkeys(c.seed for c in cases))}

    def cost(case: Case) -> float:
        settings = case.settings
        return case.duration / float(settings.get("rayleigh_fraction", 1.0) or 1.0) * (2.0 if case.role == "reference" else 1.0)

    return sorted(cases, key=lambda c: (seeds[c.seed], -cost(c)))


def run_study(spec: StudySpec, out: str, *, client=None, device: str | None = None, progress=None,
              **cluster_options) -> list[dict]:
    """Run every case of ``spec`` not yet in ``out`` through Dask; return all records in ``out``.

    ``client``: an existing Dask client (``device`` then names the tasks' device); otherwise one
    is made from ``cluster_options`` (see :func:`make_client`) and closed at the end.
    ``progress(done, total, record)`` is called as each run finishes (default: a line on stderr).
    """
    os.makedirs(os.path.join(out, RUNS), exist_ok=True)
    _write_json(os.path.join(out, SPEC_FILE), spec.as_dict())
    cases = spec.cases()
    done = finished_keys(out)
    todo = _order([c for c in cases if c.key not in done])
    total = len(cases)
    report = progress or _print_progress(total)
    if not todo:
        return load_records(out)
    own = client is None
    if own:
        client, default_device = make_client(**cluster_options)
        device = device or default_device
    from dask.distributed import as_completed

    finished = total - len(todo)
    try:
        futures = [client.submit(run_case, case.as_dict(), device, key=f"warpdem-case-{case.key}", pure=False)
                   for case in todo]
        for future in as_completed(futures):
            record = future.result()
            _write_json(os.path.join(out, RUNS, f"{record['key']}.json"), record)
            finished += 1
            report(finished, total, record)
    finally:
        if own:
            cluster = getattr(client, "cluster", None)
            client.close()
            if cluster is not None:
                cluster.close()
    return load_records(out)


def _print_progress(total: int):
    started = time.time()

    def show(done: int, total_: int, record: dict):
        settings = ", ".join(f"{k}={v}" for k, v in record["case"]["parameters"].items())
        elapsed = time.time() - started
        print(f"[{done:>4}/{total_}] {record['status']:>8} {record['wall_s']:7.1f} s  seed {record['case']['seed']}  "
              f"{settings}  ({elapsed:.0f} s elapsed)", file=sys.stderr, flush=True)

    return show
