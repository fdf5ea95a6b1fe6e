"""The ``warpdem`` command: run a scene file, summarise a run, plot a run.

    warpdem run SCENE.py [--device cpu] [--duration 2.0] [--out DIR] [--<parameter> VALUE ...]
    warpdem info RUN.h5
    warpdem plot RUN.h5 [--out DIR]
    warpdem sweep SCENE.py [--small] [--out DIR] [--scheduler ADDRESS] [--gpus K] [--axis NAME=V1,V2 ...]

A scene file is a Python script that defines (see docs/results.md, "Scene files"):

    PARAMETERS = {"belt_speed": (2.0, "m/s"), "feed_rate": (200.0, "particles/s")}
    DURATION = 2.0          # [s], optional default for --duration
    FRAME_RATE = 100.0      # [1/s], optional default for --frame-rate
    def build(*, device=None, **parameters) -> warpdem.Simulation: ...
    def sensors(sim) -> list: ...   # optional: warpdem.sensors objects to record

    if __name__ == "__main__":
        warpdem.cli.scene_main()    # `python SCENE.py --feed-rate 400` == `warpdem run SCENE.py ...`

Errors (bad scene path, a scene that raises, an unwritable output folder, bad parameters) print
one line ``warpdem: error: ...`` to stderr and exit with a non-zero status; a run that stops
early leaves ``<name>.partial.h5`` (status "failed: ..." or "running"), never ``<name>.h5``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import sys
import time
import traceback

EXIT_USAGE = 2
EXIT_FAILED = 1


class CLIError(Exception):
    """A failure the command reports as one line."""


# -- scene files -------------------------------------------------------------------------------
def load_scene(path: str):
    """Import a scene file as a module (not as ``__main__``) and check its protocol."""
    if not os.path.isfile(path):
        raise CLIError(f"scene file {path} not found")
    name = "warpdem_scene_" + "".join(ch if ch.isalnum() else "_" for ch in os.path.splitext(os.path.basename(path))[0])
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise CLIError(f"scene file {path} is not a Python file")
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except Exception as error:  # a scene with a bug: report where
        raise CLIError(f"scene {path} failed to load: {_where(error, path)}") from None
    check_scene_module(module, path)
    return module


def check_scene_module(module, path: str):
    if not callable(getattr(module, "build", None)):
        raise CLIError(f"scene {path} defines no build(**parameters) function")
    params = getattr(module, "PARAMETERS", {})
    if not isinstance(params, dict):
        raise CLIError(f"scene {path}: PARAMETERS must be a dict of name -> default or (default, unit)")
    for key in params:
        if not isinstance(key, str) or not key.isidentifier():
            raise CLIError(f"scene {path}: parameter name {key!r} is not a Python identifier")


def scene_parameters(module) -> dict[str, tuple[object, str]]:
    """{name: (default, unit or help)} from the scene's PARAMETERS."""
    out = {}
    for key, value in getattr(module, "PARAMETERS", {}).items():
        if isinstance(value, tuple) and len(value) == 2 and isinstance(value[1], str):
            out[key] = value
        else:
            out[key] = (value, "")
    return out


def _where(error: BaseException, path: str) -> str:
    line = ""
    for frame in reversed(traceback.extract_tb(error.__traceback__)):
        if os.path.abspath(frame.filename) == os.path.abspath(path):
            line = f" (line {frame.lineno})"
            break
    if isinstance(error, SyntaxError) and error.lineno:
        line = f" (line {error.lineno})"
    message = str(error).splitlines()[0] if str(error) else ""
    return f"{type(error).__name__}: {message}{line}"


def _parse_bool(text: str) -> bool:
    lowered = text.strip().lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def _type_of(default):
    if isinstance(default, bool):
        return _parse_bool
    if isinstance(default, int):
        return int
    if isinstance(default, float):
        return float
    if isinstance(default, str):
        return str
    return json.loads


# -- run ---------------------------------------------------------------------------------------
def _run_parser(scene_params: dict | None, prog: str) -> argparse.ArgumentParser:
    p = _Parser(prog=prog, description="Run a warpdem scene file and write its results.")
    p.add_argument("scene", help="scene file (Python) defining build(**parameters)")
    p.add_argument("--device", default=None, help='"cpu", "cuda", "cuda:N" (default: Warp\'s default)')
    p.add_argument("--duration", type=float, default=None, help="simulated time [s] (default: the scene's DURATION)")
    p.add_argument("--out", default="results", help="output folder (created if missing; default: results)")
    p.add_argument("--name", default="run", help="file name stem of the outputs (default: run)")
    p.add_argument("--frame-rate", type=float, default=None, help="output frames per simulated second")
    p.add_argument("--contacts", action="store_true", help="store every contact of every frame")
    p.add_argument("--samples-per-frame", type=int, default=4, metavar="N",
                   help="sensor and energy samples per frame (default 4)")
    p.add_argument("--usd", action="store_true", help="also write <name>.usdc (needs usd-core)")
    p.add_argument("--checkpoint-every", type=float, default=None, metavar="SECONDS",
                   help="write <name>.ckpt.h5 every this much simulated time (always at the end)")
    p.add_argument("--restart", default=None, metavar="CHECKPOINT", help="continue from a checkpoint")
    p.add_argument("--sort-every", type=int, default=None, metavar="STEPS",
                   help="sort the particles' slots by cell every STEPS steps (keeps neighbours in nearby memory "
                        "as the flow mixes them; default: the scene's setting, off unless it sets one)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    if scene_params:
        group = p.add_argument_group("scene parameters")
        for key, (default, unit) in scene_params.items():
            flag = "--" + key.replace("_", "-")
            group.add_argument(flag, dest=f"param_{key}", type=_type_of(default), default=default, metavar="VALUE",
                               help=f"{unit + ', ' if unit else ''}default {default!r}")
    return p


class _ArgumentError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise _ArgumentError(message)


def _progress_printer(stream):
    state = {"last": 0.0}

    def show(p):
        now = time.time()
        if now - state["last"] < 0.25 and p.time < p.end_time:
            return
        state["last"] = now
        fraction = p.time / p.end_time if p.end_time > 0 else 1.0
        width = 24
        filled = int(round(width * min(1.0, fraction)))
        eta = "--:--" if not math.isfinite(p.eta_seconds) else time.strftime("%H:%M:%S", time.gmtime(p.eta_seconds))
        line = (f"\r[{'#' * filled}{'.' * (width - filled)}] t = {p.time:.4f} / {p.end_time:.4f} s | "
                f"{p.particle_count} particles | {p.steps_per_second:,.0f} steps/s | ETA {eta}")
        stream.write(line)
        stream.flush()

    return show


def _check_writable(folder: str):
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as error:
        raise CLIError(f"cannot create output folder {folder}: {error.strerror}") from None
    if not os.path.isdir(folder):
        raise CLIError(f"output folder {folder} is not a folder")
    probe = os.path.join(folder, f".warpdem-write-test-{os.getpid()}")
    try:
        with open(probe, "w") as f:
            f.write("ok")
        os.remove(probe)
    except OSError as error:
        raise CLIError(f"output folder {folder} is not writable: {error.strerror}") from None


def run_command(argv: list[str], prog: str = "warpdem run", module=None) -> int:
    # first pass: the scene path; then the scene's own parameters become options
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("scene", nargs="?")
    known, _ = pre.parse_known_args(argv)
    if module is None:
        if known.scene is None:
            raise CLIError("give a scene file: warpdem run SCENE.py")
        module = load_scene(known.scene)
        scene_path = known.scene
    else:
        scene_path = module.__file__
    params = scene_parameters(module)
    parser = _run_parser(params, prog)
    try:
        args = parser.parse_args(argv)
    except _ArgumentError as error:
        raise CLIError(str(error)) from None
    duration = args.duration if args.duration is not None else getattr(module, "DURATION", None)
    if duration is None:
        raise CLIError("give --duration SECONDS (the scene sets no DURATION)")
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise CLIError(f"--duration must be > 0 [s], got {duration!r}")
    frame_rate = args.frame_rate if args.frame_rate is not None else getattr(module, "FRAME_RATE", 100.0)
    if not (math.isfinite(frame_rate) and frame_rate > 0):
        raise CLIError(f"--frame-rate must be > 0 [1/s], got {frame_rate!r}")
    if args.samples_per_frame < 1:
        raise CLIError(f"--samples-per-frame must be >= 1, got {args.samples_per_frame}")
    if args.checkpoint_every is not None and not args.checkpoint_every > 0:
        raise CLIError(f"--checkpoint-every must be > 0 [s], got {args.checkpoint_every!r}")
    values = {key: getattr(args, f"param_{key}") for key in params}
    out = os.path.abspath(args.out)
    _check_writable(out)
    stem = os.path.join(out, args.name)

    import warpdem

    extra = {}
    try:
        import inspect

        if "duration" in inspect.signature(module.build).parameters and "duration" not in values:
            extra["duration"] = float(duration)  # lets a scene size factory slots for the run
    except (TypeError, ValueError):
        pass
    try:
        sim = module.build(device=args.device, **values, **extra)
    except Exception as error:
        raise CLIError(f"scene {scene_path} failed in build(): {_where(error, scene_path)}") from None
    if not isinstance(sim, warpdem.Simulation):
        raise CLIError(f"scene {scene_path}: build() must return a warpdem.Simulation, got {type(sim).__name__}")
    if args.sort_every is not None:
        try:
            sim.set_sort_interval(args.sort_every, "--sort-every")
        except ValueError as error:
            raise CLIError(str(error)) from None
    sensors = []
    if callable(getattr(module, "sensors", None)):
        try:
            sensors = list(module.sensors(sim))
        except Exception as error:
            raise CLIError(f"scene {scene_path} failed in sensors(): {_where(error, scene_path)}") from None

    from .output import Recorder

    progress = None if args.quiet else _progress_printer(sys.stderr)
    recorder = Recorder(sim, frame_interval=1.0 / frame_rate, hdf5=stem + ".h5",
                        usd=stem + ".usdc" if args.usd else None, fps=frame_rate, sensors=sensors,
                        contacts=args.contacts, samples_per_frame=args.samples_per_frame,
                        checkpoint=stem + ".ckpt.h5",
                        checkpoint_interval=args.checkpoint_every, parameters=values, scene_file=scene_path,
                        progress=progress)
    if args.restart is not None:
        try:
            recorder.restore(args.restart)
        except ValueError as error:
            raise CLIError(str(error)) from None
    remaining = max(0.0, duration - sim.time)
    started = time.time()
    try:
        with recorder:
            recorder.run(remaining)
    except KeyboardInterrupt:
        if progress:
            sys.stderr.write("\n")
        raise CLIError(f"interrupted at t = {sim.time:.6g} s; partial results in {stem}.partial.h5") from None
    except Exception as error:
        if progress:
            sys.stderr.write("\n")
        raise CLIError(f"run failed at t = {sim.time:.6g} s: {type(error).__name__}: "
                       f"{str(error).splitlines()[0] if str(error) else ''} (partial results in "
                       f"{stem}.partial.h5)") from None
    if progress:
        sys.stderr.write("\n")
    wall = time.time() - started
    print(f"wrote {stem}.h5 ({recorder.frame_count} frames, t = {sim.time:.4g} s, {sim.model.particle_count} "
          f"particle slots, {wall:.1f} s wall)")
    return 0


# -- info --------------------------------------------------------------------------------------
def info_command(argv: list[str]) -> int:
    p = _Parser(prog="warpdem info", description="Summarise a warpdem run file.")
    p.add_argument("run", help="RUN.h5 (or RUN.partial.h5 of an unfinished run)")
    try:
        args = p.parse_args(argv)
    except _ArgumentError as error:
        raise CLIError(str(error)) from None
    print(summarise(args.run))
    return 0


def summarise(path: str) -> str:
    from .output import RunFile

    try:
        run = RunFile(path)
    except ValueError as error:
        raise CLIError(str(error)) from None
    with run:
        a = run.attrs
        n = run.frame_count
        lines = [f"{path}", f"  status         {a.get('status')}"]
        lines.append(f"  scene          {a.get('scene_file') or '-'}")
        params = run.parameters
        if params:
            lines.append("  parameters     " + ", ".join(f"{k}={v}" for k, v in params.items()))
        lines.append(f"  warpdem {a.get('warpdem_version')}, warp {a.get('warp_version')}, device {a.get('device')} "
                     f"({a.get('device_name')})")
        lines.append(f"  contact model  {a.get('contact_model')}; dt = {a.get('dt'):.4g} s "
                     f"({a.get('rayleigh_percent'):.1f} % of Rayleigh); grid cell {a.get('grid_cell_rmin'):.3g} R_min"
                     + (f", skin {a['neighbor_skin_rmin']:.3g} R_min" if "neighbor_skin_rmin" in a else ""))
        if n:
            times = run.times
            counts = run.file["frames/particle_count"][:n]
            wall = a.get("wall_time_s")
            if wall is None or not math.isfinite(wall):
                wall = float(run.file["frames/wall_time"][n - 1])
            lines.append(f"  frames         {n}, t = {times[0]:.4g} ... {times[-1]:.4g} s "
                         f"(every {a.get('frame_interval', float('nan')):.4g} s); wall time {wall:.1f} s")
            lines.append(f"  particles      {int(counts[-1])} in the last frame (max {int(counts.max())})")
            energy = run.energy()
            if energy:
                k = n - 1
                lines.append(f"  energy [J]     kinetic {energy['kinetic_translational'][k] + energy['kinetic_rotational'][k]:.4g}, "
                             f"potential {energy['potential'][k]:.4g}, elastic {energy['elastic'][k]:.4g}, dissipated "
                             f"{energy['dissipated_normal'][k] + energy['dissipated_sliding'][k] + energy['dissipated_rolling'][k]:.4g}, "
                             f"external work {energy['work_external'][k]:.4g}")
                worst = float(abs(energy["residual_percent"]).max())
                lines.append(f"  balance        residual {energy['residual_percent'][k]:+.3f} % of energy in "
                             f"(worst frame {worst:.3f} %)")
            for name, fields in run.sensors().items():
                scalars = [(field, values) for field, values in fields.items() if values.ndim == 1
                           and not field.endswith(("_max", "_total_mean", "_total_p95"))]
                summary = ", ".join(f"{field} {values[-1]:.4g}" for field, values in scalars[:8])
                shape = [f"{field} {values.shape[1:]}" for field, values in fields.items() if values.ndim > 1]
                lines.append(f"  sensor {name}: {summary or ', '.join(shape)}")
        else:
            lines.append("  frames         0")
        return "\n".join(lines)


# -- plot --------------------------------------------------------------------------------------
def plot_command(argv: list[str]) -> int:
    p = _Parser(prog="warpdem plot", description="PNG plots of a warpdem run: energies, mass flow, velocities.")
    p.add_argument("run", help="RUN.h5")
    p.add_argument("--out", default=None, help="folder for the PNG files (default: beside RUN.h5)")
    try:
        args = p.parse_args(argv)
    except _ArgumentError as error:
        raise CLIError(str(error)) from None
    for path in plot_run(args.run, args.out):
        print(f"wrote {path}")
    return 0


def plot_run(path: str, out: str | None = None) -> list[str]:
    """Write energies.png, and mass_flow.png / velocity_<sensor>.png / contact_forces.png when
    the run has those sensors. Returns the paths. Needs matplotlib (``pip install warpdem[plot]``)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise CLIError("warpdem plot needs matplotlib: pip install 'warpdem[plot]'") from None
    from .output import RunFile

    try:
        run = RunFile(path)
    except ValueError as error:
        raise CLIError(str(error)) from None
    out = out or os.path.dirname(os.path.abspath(path))
    _check_writable(out)
    stem = os.path.join(out, os.path.basename(path).removesuffix(".h5").removesuffix(".partial"))
    written = []
    with run:
        t = run.times
        energy = run.energy()
        sensors = run.sensors()
    if energy and len(t):
        fig, (ax, ax2) = plt.subplots(2, 1, figsize=(8, 7), sharex=True, gridspec_kw={"height_ratios": [3, 1]})
        base = energy["potential"] - energy["potential"][0]
        curves = {
            "kinetic (translational)": energy["kinetic_translational"],
            "kinetic (rotational)": energy["kinetic_rotational"],
            "gravitational - initial": base,
            "elastic": energy["elastic"],
            "dissipated: normal damping": energy["dissipated_normal"],
            "dissipated: sliding": energy["dissipated_sliding"],
            "dissipated: rolling": energy["dissipated_rolling"],
            "work by belts and walls": energy["work_external"],
        }
        for label, values in curves.items():
            ax.plot(t, values, label=label)
        ax.set_ylabel("energy [J]")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        ax2.plot(t, energy["residual_percent"], color="k")
        ax2.set_ylabel("residual [% of in]")
        ax2.set_xlabel("time [s]")
        ax2.grid(alpha=0.3)
        fig.tight_layout()
        written.append(_save(fig, stem + "_energies.png", plt))
    flows = {name: f for name, f in sensors.items() if "mass_flow_kg_s" in f}
    if flows and len(t):
        fig, ax = plt.subplots(figsize=(8, 4))
        for name, f in flows.items():
            ax.step(t, f["mass_flow_t_h"], where="pre", label=name)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("mass flow [t/h]")
        ax.legend()
        ax.grid(alpha=0.3)
        fig.tight_layout()
        written.append(_save(fig, stem + "_mass_flow.png", plt))
    for name, f in sensors.items():
        if "velocity" in f and f["velocity"].ndim == 5 and len(t):
            import numpy as np

            speed = f["speed"]  # (F, nx, ny, nz)
            with np.errstate(all="ignore"):
                profile = np.nanmean(speed[len(t) // 2:], axis=0)  # second half of the run
            fig, ax = plt.subplots(figsize=(7, 5))
            image = ax.imshow(np.nanmean(profile, axis=1).T, origin="lower", aspect="auto", cmap="viridis")
            fig.colorbar(image, ax=ax, label="mean speed [m/s]")
            ax.set_xlabel("box index along x")
            ax.set_ylabel("box index along z")
            ax.set_title(f"{name}: speed averaged over y and the second half of the run")
            fig.tight_layout()
            written.append(_save(fig, f"{stem}_velocity_{name}.png", plt))
        if "particle_particle_normal_mean" in f and len(t):
            fig, ax = plt.subplots(figsize=(8, 4))
            for group in ("particle_particle", "particle_geometry"):
                ax.plot(t, f[f"{group}_normal_mean"], label=f"{group.replace('_', '-')} mean")
                ax.plot(t, f[f"{group}_normal_p95"], "--", label=f"{group.replace('_', '-')} 95th percentile")
            ax.set_xlabel("time [s]")
            ax.set_ylabel("normal contact force [N]")
            ax.legend(fontsize=8)
            ax.grid(alpha=0.3)
            fig.tight_layout()
            written.append(_save(fig, f"{stem}_contact_forces_{name}.png", plt))
    if not written:
        raise CLIError(f"{path} has no frames to plot")
    return written


def _save(fig, path, plt):
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
    return path


# -- sweep -------------------------------------------------------------------------------------
def _axis_value(text: str):
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def _assignment(text: str, *, many: bool):
    name, sep, values = text.partition("=")
    if not sep or not name.isidentifier() or not values:
        raise CLIError(f"expected NAME={'V1,V2,...' if many else 'VALUE'}, got {text!r}")
    parsed = [_axis_value(v.strip()) for v in values.split(",")]
    if not many and len(parsed) != 1:
        raise CLIError(f"expected one value in {text!r}")
    return name, parsed if many else parsed[0]


def sweep_command(argv: list[str]) -> int:
    p = _Parser(prog="warpdem sweep", description=(
        "Run a study of accuracy against cost over a scene (default: the seed report's Table 1, 54 cases, "
        "plus reference runs) through Dask, then write report.md and plots to --out. Finished runs are "
        "kept in OUT/runs/: running the same command again resumes."))
    p.add_argument("scene", help="scene file (its STUDY dict sets the default axes)")
    p.add_argument("--out", default="study", help="output folder (default: study)")
    p.add_argument("--small", action="store_true", help="the scene's quick form (STUDY['small'])")
    p.add_argument("--axis", action="append", default=[], metavar="NAME=V1,V2,...",
                   help="replace or add an axis (repeatable), e.g. --axis grid_cell=1.5,3,5")
    p.add_argument("--reference", action="append", default=[], metavar="NAME=VALUE",
                   help="reference setting of an axis (repeatable), e.g. --reference rayleigh_fraction=0.05")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="fixed scene parameter")
    p.add_argument("--seeds", type=int, default=None, metavar="N", help="seeds 1..N per configuration")
    p.add_argument("--duration", type=float, default=None, help="simulated time per run [s]")
    p.add_argument("--window", type=float, nargs=2, default=None, metavar=("START", "END"),
                   help="measurement window [s]")
    p.add_argument("--sample-interval", type=float, default=None, help="simulated time between samples [s]")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS", help="send the runs to this Dask scheduler")
    p.add_argument("--workers", type=int, default=None, help="local CPU worker processes (default: one per core)")
    p.add_argument("--gpus", type=int, default=None, metavar="K", help="local workers pinned to GPUs 0..K-1")
    p.add_argument("--workers-per-gpu", type=int, default=1, metavar="W", help="workers per GPU (default 1)")
    p.add_argument("--device", default=None, help='device of every run (default: "cpu", or "cuda:0" with --gpus)')
    p.add_argument("--report-only", action="store_true", help="write the report from the finished runs")
    p.add_argument("--title", default=None, help="report title")
    p.add_argument("--quiet", action="store_true", help="no line per finished run")
    try:
        args = p.parse_args(argv)
    except _ArgumentError as error:
        raise CLIError(str(error)) from None
    from . import study

    module = load_scene(args.scene)
    try:
        spec = study.study_from_scene(module, args.scene, small=args.small)
        axes = dict(spec.axes)
        for text in args.axis:
            name, values = _assignment(text, many=True)
            axes[name] = values
        reference = {k: v for k, v in spec.reference.items() if k in axes}
        reference.update(dict(_assignment(t, many=False) for t in args.reference))
        fixed = {**spec.fixed, **dict(_assignment(t, many=False) for t in args.set)}
        for name in axes:
            fixed.pop(name, None)
        spec = study.StudySpec(
            scene=args.scene, axes=axes, reference=reference, fixed=fixed,
            seeds=list(range(1, args.seeds + 1)) if args.seeds else spec.seeds,
            duration=args.duration or spec.duration,
            window=tuple(args.window) if args.window else spec.window,
            sample_interval=args.sample_interval or spec.sample_interval)
    except ValueError as error:
        raise CLIError(str(error)) from None
    for option in ("workers", "gpus"):
        value = getattr(args, option)
        if value is not None and value < 1:
            raise CLIError(f"--{option} must be >= 1, got {value}")
    if args.workers_per_gpu < 1:
        raise CLIError(f"--workers-per-gpu must be >= 1, got {args.workers_per_gpu}")
    _check_writable(args.out)
    if not args.report_only:
        try:
            import dask.distributed  # noqa: F401
        except ImportError:
            raise CLIError("the sweep runs through Dask: pip install 'dask[distributed]'") from None
        cases = spec.cases()
        print(f"warpdem sweep: {len(cases)} runs ({len(spec.configurations())} configurations + "
              f"{len(spec.reference_configurations())} references, x {len(spec.seeds)} seeds) -> {args.out}",
              file=sys.stderr)
        progress = (lambda *a: None) if args.quiet else None
        study.run_study(spec, args.out, scheduler=args.scheduler, workers=args.workers, gpus=args.gpus,
                        workers_per_gpu=args.workers_per_gpu, device=args.device, progress=progress)
    try:
        path = study.write_report(args.out, title=args.title)
    except ValueError as error:
        raise CLIError(str(error)) from None
    print(path)
    return 0


# -- entry points ------------------------------------------------------------------------------
COMMANDS = {"run": run_command, "info": info_command, "plot": plot_command, "sweep": sweep_command}


def _quiet_warp():
    """Keep Warp's start-up and module-load messages out of the command's output."""
    import warp as wp

    if hasattr(wp, "LOG_WARNING") and wp.config.log_level < wp.LOG_WARNING:
        wp.config.log_level = wp.LOG_WARNING


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    _quiet_warp()
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.split("\n\n")[1] if __doc__ else "")
        print("commands: run, info, plot, sweep (warpdem COMMAND --help)")
        return 0 if argv else EXIT_USAGE
    if argv[0] == "--version":
        from . import __version__

        print(f"warpdem {__version__}")
        return 0
    command = COMMANDS.get(argv[0])
    if command is None:
        print(f"warpdem: error: unknown command {argv[0]!r} (run, info, plot, sweep)", file=sys.stderr)
        return EXIT_USAGE
    try:
        return command(argv[1:])
    except CLIError as error:
        print(f"warpdem: error: {error}", file=sys.stderr)
        return EXIT_FAILED


def scene_main(module=None, argv: list[str] | None = None) -> int:
    """Run the calling scene file as ``warpdem run`` would (for ``python SCENE.py [options]``)."""
    if module is None:
        module = sys.modules["__main__"]
    argv = list(sys.argv[1:] if argv is None else argv)
    _quiet_warp()
    path = getattr(module, "__file__", None)
    if path is None:
        print("warpdem: error: scene_main() needs a scene file", file=sys.stderr)
        sys.exit(EXIT_USAGE)
    try:
        check_scene_module(module, path)
        code = run_command([path, *argv], prog=f"python {os.path.basename(path)}", module=module)
    except CLIError as error:
        print(f"warpdem: error: {error}", file=sys.stderr)
        code = EXIT_FAILED
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
