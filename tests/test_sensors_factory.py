"""A mass-flow sensor measures a factory's set rate (issue 5: within 2 % in steady state)."""

import numpy as np
import pytest

import warpdem as wd
from warpdem.output import Recorder, RunFile
from warpdem.sensors import MassFlowSensor

RATE = 0.5  # [kg/s]


def test_mass_flow_sensor_measures_the_factory_rate(tmp_path):
    rock = wd.Material(density=2500.0, shear_modulus=1.0e6, poisson_ratio=0.25, restitution=0.5)
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    scene.add_factory(wd.Region.box((-0.1, -0.1, 0.5), (0.1, 0.1, 0.6)), rock, wd.Fixed(0.005),
                      kg_per_second=RATE, velocity=(0.0, 0.0, -1.0), stop=2.0, interval=0.01, seed=4)
    scene.set_domain((-1.0, -1.0, 0.2), (1.0, 1.0, 1.0))
    sim = wd.Simulation(scene, device="cpu", rayleigh_fraction=0.2)
    flow = MassFlowSensor((0.0, 0.0, 0.45), (0.0, 0.0, -1.0), name="flow")
    with Recorder(sim, frame_interval=0.05, hdf5=tmp_path / "run.h5", sensors=[flow], samples_per_frame=10) as rec:
        rec.run(1.5)
    with RunFile(tmp_path / "run.h5") as run:
        t = run.times
        rate = run.sensors()["flow"]["mass_flow_kg_s"]
        total = run.sensors()["flow"]["mass_total_kg"]
    # steady state: from 0.2 s (the first particles cross at ~0.1 s) to the end
    k0 = int(np.argmax(t >= 0.2 - 1e-9))
    measured = (total[-1] - total[k0]) / (t[-1] - t[k0])
    print(t, rate)
    assert measured == pytest.approx(RATE, rel=0.02)
    assert np.mean(rate[k0 + 1:]) * 3.6 == pytest.approx(RATE * 3.6, rel=0.02)  # [t/h]
    assert total[-1] > 0.2
