"""Energies of a simulation: the report type and the one place that sums kinetic and
gravitational energy (free spheres, and clumps once each at their centre of mass)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class EnergyReport:
    """Energies of the system [J]. ``total`` stays constant up to integration error."""

    kinetic_translational: float
    kinetic_rotational: float
    potential: float
    """Gravitational, -sum m g.x."""
    elastic: float
    """Held in contact springs (normal and tangential)."""
    dissipated_normal: float
    """Lost to normal damping (and to the clipping of the normal force) so far."""
    dissipated_sliding: float
    """Lost to tangential damping and Coulomb sliding so far."""
    dissipated_rolling: float
    """Lost to rolling friction so far."""

    @property
    def kinetic(self) -> float:
        return self.kinetic_translational + self.kinetic_rotational

    @property
    def dissipated(self) -> float:
        return self.dissipated_normal + self.dissipated_sliding + self.dissipated_rolling

    @property
    def mechanical(self) -> float:
        """Kinetic + gravitational + elastic [J]."""
        return self.kinetic + self.potential + self.elastic

    @property
    def total(self) -> float:
        return self.mechanical + self.dissipated


def mechanical_energy(model, state) -> tuple[float, float, float]:
    """(translational kinetic, rotational kinetic, gravitational potential) [J] of the active
    particles: free spheres, plus clumps counted once each at their centre of mass."""
    host = model.host
    active = model.particle_active.numpy() != 0
    g = np.asarray(model.gravity, dtype=np.float64)
    free = active if model.bodies is None else active & (model.bodies.host["sphere_body"] < 0)
    x = state.positions.numpy().astype(np.float64)[free]
    if state.position_residuals is not None:
        x += state.position_residuals.numpy()[free]
    v = state.velocities.numpy().astype(np.float64)[free]
    w = state.angular_velocities.numpy().astype(np.float64)[free]
    mass, inertia = host["mass"][free], host["inertia"][free]
    kinetic_t = 0.5 * np.sum(mass * np.sum(v * v, axis=1))
    kinetic_r = 0.5 * np.sum(inertia * np.sum(w * w, axis=1))
    potential = -np.sum(mass * (x @ g))
    if model.bodies is not None:
        b, bs = model.bodies, state.bodies
        on = b.active.numpy() != 0  # factory slots not yet filled and removed clumps are left out
        m = b.host["mass"][on]
        xb = (bs.positions.numpy().astype(np.float64) + bs.position_residuals.numpy())[on]
        vb = bs.velocities.numpy().astype(np.float64)[on]
        wb = bs.angular_velocities.numpy().astype(np.float64)[on]
        q = bs.orientations.numpy().astype(np.float64)[on]
        w_body = _rotate_inverse(q, wb)
        kinetic_t += 0.5 * np.sum(m * np.sum(vb * vb, axis=1))
        kinetic_r += 0.5 * np.sum(b.host["inertia"][on] * w_body * w_body)
        potential += -np.sum(m * (xb @ g))
    return float(kinetic_t), float(kinetic_r), float(potential)


def _rotate_inverse(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """R(q)^T v for quaternions (x, y, z, w), row-wise."""
    u, s = -q[:, :3], q[:, 3:4]
    t = 2.0 * np.cross(u, v)
    return v + s * t + np.cross(u, t)
