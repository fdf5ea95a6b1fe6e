"""One study run: build the scene with a case's settings, run it, and measure, over the case's
window, what the seed report compares, together with what the run cost.

Metrics (each one number per run; statistics pooled over the window's samples):

- contact forces, particle-particle (``pp``) and particle-geometry (``pg``: planes, meshes,
  belts): mean and 95th percentile of the normal and of the tangential force magnitude [N];
- kinetic energy (translational + rotational) and gravitational potential energy [J], window
  means;
- the mean speed [m/s] in each single-box :class:`~warpdem.sensors.VelocityGridSensor` and the
  mass flow [kg/s] through each :class:`~warpdem.sensors.MassFlowSensor` that the scene's
  ``sensors(sim)`` returns (named after the sensor);
- the peak overlap, as a fraction of the smaller radius of the contact (sampled);
- the energy-balance residual of :class:`~warpdem.ledger.EnergyLedger`, worst sample in the
  window [% of the energy that entered].

Cost: wall time of the steps alone and of the whole run [s], steps, particle-steps and
particle-steps per second, and the device.
"""

from __future__ import annotations

import math
import platform
import time
import traceback
import warnings

import numpy as np

from .cases import Case

LEDGER_EVERY = 5
"""Samples between energy-balance samples (each one costs a second contact report)."""

FORCE_GROUPS = ("pp", "pg")
"""Particle-particle, particle-geometry."""


def load_scene_module(path: str):
    from ..cli import CLIError, load_scene

    try:
        return load_scene(path)
    except CLIError as error:
        raise ValueError(str(error)) from None


class _Pool:
    """Values pooled over samples."""

    def __init__(self):
        self.parts: list[np.ndarray] = []

    def add(self, values):
        self.parts.append(np.asarray(values, dtype=np.float64).ravel())

    def values(self) -> np.ndarray:
        return np.concatenate(self.parts) if self.parts else np.zeros(0)


def _stats(values: np.ndarray) -> tuple[float, float]:
    if values.size == 0:
        return math.nan, math.nan
    return float(values.mean()), float(np.percentile(values, 95.0))


class WindowMeasurement:
    """Samples a simulation over a window and turns the samples into the study's metrics."""

    def __init__(self, sim, sensors):
        from ..sensors import MassFlowSensor, VelocityGridSensor

        self.sim = sim
        self.flows = [s for s in sensors if isinstance(s, MassFlowSensor)]
        self.velocity_boxes = [s for s in sensors if isinstance(s, VelocityGridSensor)]
        self.forces = {f"{g}_{q}": _Pool() for g in FORCE_GROUPS for q in ("normal", "tangential")}
        self.kinetic: list[float] = []
        self.potential: list[float] = []
        self.peak_overlap = 0.0
        self.residual = 0.0
        self.particles: list[int] = []
        self.samples = 0
        from ..ledger import EnergyLedger

        self.ledger = EnergyLedger(sim)
        self.ledger.sample()

    def follow(self):
        """Every sample, in the window or not: sensors that need each crossing see it."""
        for flow in self.flows:
            flow.update(self.sim)
        self.ledger.track()

    def open_window(self):
        for flow in self.flows:
            flow.record(self.sim)  # drops what flowed before the window
        for box in self.velocity_boxes:
            box._reset()

    def sample(self):
        from ..energy import mechanical_energy

        sim = self.sim
        report = sim.contacts()
        kinds = np.asarray(report.kind)
        if len(kinds):
            fn = np.linalg.norm(report.normal_force, axis=1)
            ft = np.linalg.norm(report.tangential_force, axis=1)
            for group, mask in (("pp", kinds == "particle"), ("pg", kinds != "particle")):
                self.forces[f"{group}_normal"].add(fn[mask])
                self.forces[f"{group}_tangential"].add(ft[mask])
            radius = sim.model.particle_radius.numpy().astype(np.float64)
            smaller = radius[report.first]
            pp = kinds == "particle"
            smaller[pp] = np.minimum(smaller[pp], radius[report.second[pp]])
            self.peak_overlap = max(self.peak_overlap, float(np.max(report.overlap / smaller)))
        kin_t, kin_r, potential = mechanical_energy(sim.model, sim.state)
        self.kinetic.append(kin_t + kin_r)
        self.potential.append(potential)
        for box in self.velocity_boxes:
            box.update(sim)
        self.samples += 1
        if self.samples % LEDGER_EVERY == 1:
            self.sample_ledger()
        self.particles.append(int(sim.active().sum()))

    def sample_ledger(self):
        """The worst energy-balance residual so far (its terms accumulate on the device, so
        sampling it every few samples misses nothing but the instants in between)."""
        entry = self.ledger.sample()
        if math.isfinite(entry.residual_percent):
            self.residual = max(self.residual, abs(entry.residual_percent))

    def metrics(self) -> dict[str, float]:
        self.sample_ledger()
        out = {}
        for name, pool in self.forces.items():
            mean, p95 = _stats(pool.values())
            out[f"{name}_force_mean"] = mean
            out[f"{name}_force_p95"] = p95
        out["kinetic_energy"] = float(np.mean(self.kinetic)) if self.kinetic else math.nan
        out["potential_energy"] = float(np.mean(self.potential)) if self.potential else math.nan
        for box in self.velocity_boxes:
            speed = np.asarray(box.record(self.sim)["speed"], dtype=np.float64)
            out[f"{box.name}_speed"] = float(np.nanmean(speed)) if np.any(np.isfinite(speed)) else math.nan
        for flow in self.flows:
            out[f"{flow.name}_kg_s"] = float(flow.record(self.sim)["mass_flow_kg_s"])
        out["peak_overlap"] = self.peak_overlap
        out["particles_mean"] = float(np.mean(self.particles)) if self.particles else 0.0
        return out


def run_case(case: Case | dict, device: str | None = None) -> dict:
    """Run one case and return its record (JSON-ready): the case, status, cost and metrics.

    A run the watchdog stops is recorded with status "unstable" and its message; any other error
    with status "failed"; neither raises, so one bad case does not stop a study.
    """
    if isinstance(case, dict):
        case = Case.from_dict(case)
    started = time.perf_counter()
    record = {"key": case.key, "config_key": case.config_key, "case": case.as_dict(), "status": "ok", "message": "",
              "host": platform.node(), "warnings": []}
    step_wall = 0.0
    steps = 0
    particle_steps = 0.0
    sim = None
    try:
        import warp as wp

        from ..errors import SimulationUnstableError

        module = load_scene_module(case.scene)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            sim = module.build(device=device, seed=case.seed, duration_hint=case.duration, **case.settings)
            sensors = list(module.sensors(sim)) if callable(getattr(module, "sensors", None)) else []
        record["warnings"] = sorted({str(w.message) for w in caught})
        device_obj = sim.model.device
        record["device"] = device_obj.name if device_obj.is_cuda else f"CPU ({platform.processor() or platform.machine()})"
        record["dt"] = sim.dt
        record["host_threads"] = 2 if sim.solver.mesh_lane else 1  # CPU steps on one or two threads
        record["rayleigh_percent"] = sim.rayleigh_percent
        record["steps_per_contact"] = sim.contact_time / sim.dt  # at the expected impact speed
        measurement = WindowMeasurement(sim, sensors)
        per_sample = max(1, int(round(case.sample_interval / sim.dt)))
        total = int(round(case.duration / sim.dt))
        start, end = case.window
        opened = False
        count = int(sim.active().sum())
        try:
            while steps < total:
                chunk = min(per_sample, total - steps)
                wp.synchronize_device(device_obj)
                t0 = time.perf_counter()
                sim.step(chunk)
                wp.synchronize_device(device_obj)
                step_wall += time.perf_counter() - t0
                steps += chunk
                count_after = int(sim.active().sum())
                particle_steps += 0.5 * (count + count_after) * chunk
                count = count_after
                measurement.follow()
                if not opened and sim.time >= start - 0.5 * sim.dt:
                    measurement.open_window()
                    opened = True
                elif opened and sim.time <= end + 0.5 * sim.dt:
                    measurement.sample()
        except SimulationUnstableError as error:
            record["status"] = "unstable"
            record["message"] = str(error)
        record["metrics"] = measurement.metrics() if record["status"] == "ok" else {}
        record["samples"] = measurement.samples
        record["energy_residual_percent"] = measurement.residual
    except Exception as error:  # recorded, so the study goes on; the report lists it
        record["status"] = "failed"
        record["message"] = f"{type(error).__name__}: {error}"
        record["traceback"] = traceback.format_exc(limit=6)
        record.setdefault("metrics", {})
    record["steps"] = steps
    record["simulated_s"] = steps * sim.dt if sim is not None else 0.0
    record["step_wall_s"] = step_wall
    record["wall_s"] = time.perf_counter() - started
    record["particle_steps"] = particle_steps
    record["particle_steps_per_s"] = particle_steps / step_wall if step_wall > 0.0 else 0.0
    return record
