"""Recorder: runs a Simulation frame by frame and hands each frame to its writers.

    sim = warpdem.Simulation(scene, ...)
    flow = warpdem.sensors.MassFlowSensor((0, 0, 0.5), (0, 0, -1))
    with Recorder(sim, frame_interval=0.01, hdf5="out/run.h5", usd="out/run.usdc",
                  sensors=[flow], checkpoint="out/run.ckpt.h5", checkpoint_interval=0.5) as rec:
        rec.run(2.0)

Between frames the simulation steps in ``samples_per_frame`` chunks; sensors update after each
chunk and record at the frame. Frame k is written at step k * steps_per_frame (aligned to the
step count, so a restarted run writes frames at the same times as the uninterrupted one).
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass

from ..checkpoint import load_checkpoint, save_checkpoint
from ..ledger import EnergyLedger
from .fields import contact_frame, particle_frame
from .hdf5 import Frame, HDF5Writer, run_metadata


@dataclass
class Progress:
    """What a progress callback receives after each frame."""

    time: float
    """Simulated time [s]."""
    end_time: float
    particle_count: int
    """Active particles."""
    steps_per_second: float
    eta_seconds: float
    frame: int


class Recorder:
    """Drive ``sim`` and write frames (see the module docstring).

    Args:
        sim: the :class:`warpdem.Simulation`.
        frame_interval: simulated time between frames [s] (rounded to whole steps, >= 1 step).
        hdf5: path of the run file (``.h5``), or None.
        usd: path of a USD file (``.usda``/``.usdc``/``.usd``), or None (needs usd-core).
        fps: USD frames per second; default 1 / frame_interval.
        sensors: :class:`warpdem.sensors.Sensor` objects.
        ledger: keep the energy ledger (stored in the run file).
        contacts: store every contact of each frame in the run file.
        samples_per_frame: sensor updates per frame (>= 1).
        checkpoint: path of the checkpoint file (rewritten each time), or None.
        checkpoint_interval: simulated time between checkpoints [s]; None: only at the end.
        metadata: extra run attributes (e.g. ``{"parameters_json": ...}``); merged into
            :func:`warpdem.output.hdf5.run_metadata`.
        parameters, scene_file: the scene's parameters and file, stored in the run's metadata.
        progress: callable receiving a :class:`Progress` after each frame.
        flush_interval: wall-clock seconds [s] between flushes of the run file (see
            :class:`warpdem.output.hdf5.HDF5Writer`; 0: after every frame).
    """

    def __init__(self, sim, *, frame_interval: float, hdf5=None, usd=None, fps: float | None = None, sensors=(),
                 ledger: bool = True, contacts: bool = False, samples_per_frame: int = 4, checkpoint=None,
                 checkpoint_interval: float | None = None, parameters: dict | None = None,
                 scene_file: str | None = None, metadata: dict | None = None, progress=None,
                 flush_interval: float = 1.0):
        from .. import _validate as check

        self.sim = sim
        frame_interval = check.positive("Recorder.frame_interval", frame_interval, "s")
        self.steps_per_frame = max(1, int(round(frame_interval / sim.dt)))
        self.frame_interval = self.steps_per_frame * sim.dt
        self.samples_per_frame = min(check.positive_int("Recorder.samples_per_frame", samples_per_frame),
                                     self.steps_per_frame)
        self.sensors = list(sensors)
        names = [s.name for s in self.sensors]
        if len(set(names)) != len(names):
            raise ValueError(f"sensor names must be unique, got {names}")
        self.ledger = EnergyLedger(sim) if ledger else None
        for component in self.sensors + ([self.ledger] if self.ledger is not None else []):
            sim.follow_slots(component)  # their per-slot state follows sorts of the slots
        self.contacts = bool(contacts)
        self.checkpoint_path = None if checkpoint is None else os.fspath(checkpoint)
        self.checkpoint_steps = None
        if checkpoint_interval is not None:
            if self.checkpoint_path is None:
                raise ValueError("Recorder.checkpoint_interval needs a checkpoint path")
            interval = check.positive("Recorder.checkpoint_interval", checkpoint_interval, "s")
            self.checkpoint_steps = max(1, int(round(interval / sim.dt)))
        self.progress = progress
        info = run_metadata(sim, parameters=parameters, scene_file=scene_file)
        info["frame_interval"] = self.frame_interval
        info["samples_per_frame"] = self.samples_per_frame
        info.update(metadata or {})
        self.metadata = info
        self.writers = []
        if hdf5 is not None:
            self.writers.append(HDF5Writer(hdf5, sim, sensors=self.sensors, ledger=ledger, contacts=contacts,
                                           metadata=info, flush_interval=flush_interval))
        if usd is not None:
            from .usd import USDWriter

            self.writers.append(USDWriter(usd, sim, fps=fps if fps is not None else 1.0 / self.frame_interval))
        self._opened = False
        self._closed = False
        self._started = time.time()
        self.frame_count = 0
        self.last_frame: Frame | None = None
        self._last_checkpoint_step = sim.step_count

    # -- components of a checkpoint ----------------------------------------------------------
    def checkpoint_components(self) -> dict:
        extra = {f"sensor.{s.name}": s for s in self.sensors}
        if self.ledger is not None:
            extra["ledger"] = self.ledger
        return extra

    def save_checkpoint(self, path=None) -> str:
        path = path if path is not None else self.checkpoint_path
        if path is None:
            raise ValueError("no checkpoint path: pass Recorder(checkpoint=...) or a path")
        for writer in self.writers:  # the run file holds every frame up to the checkpoint
            if hasattr(writer, "flush"):
                writer.flush()
        return save_checkpoint(self.sim, path, extra=self.checkpoint_components(),
                               metadata={"parameters_json": self.metadata.get("parameters_json", "{}")})

    def restore(self, path) -> dict:
        """Continue from a checkpoint (before :meth:`run`); the first frame is the restored state."""
        if self._opened:
            raise RuntimeError("Recorder.restore must come before the first run()")
        attrs = load_checkpoint(self.sim, path, extra=self.checkpoint_components())
        self._last_checkpoint_step = self.sim.step_count
        self.metadata["restarted_from"] = os.path.abspath(os.fspath(path))
        for writer in self.writers:
            if hasattr(writer, "metadata"):
                writer.metadata["restarted_from"] = self.metadata["restarted_from"]
        return attrs

    # -- frames ------------------------------------------------------------------------------
    def _open(self):
        for writer in self.writers:
            writer.open()
        self._opened = True
        self._write_frame()

    def _write_frame(self):
        with self.sim.reading():  # the contacts evaluated once for the report, sensors and ledger
            return self._read_frame()

    def _read_frame(self):
        sim = self.sim
        frame = Frame(time=float(sim.time), step=int(sim.step_count), wall_time=time.time() - self._started,
                      particles=particle_frame(sim.model, sim.state))
        if self.contacts:
            frame.contacts = contact_frame(sim.contacts())
        if self.ledger is not None:
            frame.energy = self.ledger.sample()
        for sensor in self.sensors:
            frame.sensors[sensor.name] = sensor.record(sim)
        for writer in self.writers:
            writer.write_frame(frame)
        self.frame_count += 1
        self.last_frame = frame
        return frame

    def run(self, duration: float):
        """Advance by ``duration`` [s], writing a frame every ``frame_interval`` (and one at the start)."""
        from .. import _validate as check

        if self._closed:
            raise RuntimeError("Recorder is closed")
        duration = check.non_negative("Recorder.run(duration)", duration, "s")
        sim = self.sim
        end_step = sim.step_count + int(round(duration / sim.dt))
        end_time = end_step * sim.dt
        try:
            if not self._opened:
                for sensor in self.sensors:
                    sensor.update(sim)
                self._open()
            loop_start = time.time()
            first_step = sim.step_count
            while sim.step_count < end_step:
                next_frame = (sim.step_count // self.steps_per_frame + 1) * self.steps_per_frame
                target = min(next_frame, end_step)
                for k in range(1, self.samples_per_frame + 1):
                    stop = sim.step_count + math.ceil((target - sim.step_count) / (self.samples_per_frame - k + 1))
                    if stop > sim.step_count:
                        sim.step(stop - sim.step_count)
                        with sim.reading():
                            for sensor in self.sensors:
                                sensor.update(sim)
                            if self.ledger is not None:
                                self.ledger.track()
                if sim.step_count % self.steps_per_frame == 0 or sim.step_count == end_step:
                    self._write_frame()
                if (self.checkpoint_steps is not None
                        and sim.step_count - self._last_checkpoint_step >= self.checkpoint_steps):
                    self.save_checkpoint()
                    self._last_checkpoint_step = sim.step_count
                if self.progress is not None:
                    elapsed = time.time() - loop_start
                    done = sim.step_count - first_step
                    rate = done / elapsed if elapsed > 0 else 0.0
                    remaining = end_step - sim.step_count
                    self.progress(Progress(time=float(sim.time), end_time=end_time,
                                           particle_count=_particle_count(sim),
                                           steps_per_second=rate,
                                           eta_seconds=remaining / rate if rate > 0 else math.inf,
                                           frame=self.frame_count))
        except BaseException as error:
            self._fail(error)
            raise
        return self

    def _fail(self, error):
        message = f"failed: {type(error).__name__}: {error}"
        for writer in self.writers:
            try:
                writer.close(status=message[:2000])
            except Exception:  # the original error matters more than a failure to close
                pass
        self._closed = True

    def close(self):
        """Finish: last checkpoint (if a path was given), writers closed and renamed complete."""
        if self._closed:
            return
        if not self._opened:
            self._open()
        if self.checkpoint_path is not None:
            self.save_checkpoint()
        for writer in self.writers:
            writer.close(status="complete")
        self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        elif not self._closed:
            self._fail(exc)
        return False


def _particle_count(sim) -> int:
    """Particles in the simulation now: free spheres, and clumps once each."""
    from ..sensors import sphere_shares

    active = sim.model.particle_active.numpy() != 0
    return int(round(float(sphere_shares(sim)[1][active].sum())))
