"""A small scene for the study tests: a factory drops spheres onto a 30-degree slide that ends
over a sink. Sensors: the mass flow off the slide's end and the mean velocity on its lower half."""

import math
import warnings

import warpdem as wd
import warpdem.sensors  # noqa: F401

PARAMETERS = {"rayleigh_fraction": (0.2, ""), "contact_model": ("hertz_mindlin", ""), "seed": (1, ""),
              "overlap_limit": (0.3, "")}
SLOPE = math.radians(30.0)
STUDY = {"axes": {"rayleigh_fraction": [0.4, 0.2], "contact_model": ["linear", "hertz_mindlin"]},
         "reference": {"rayleigh_fraction": 0.1, "contact_model": "hertz_mindlin"},
         "seeds": [1, 2], "duration": 0.3, "window": (0.12, 0.3), "sample_interval": 0.01}


def build(*, device=None, rayleigh_fraction=0.2, contact_model="hertz_mindlin", seed=1, overlap_limit=0.3,
          duration_hint=1.0):
    rock = wd.Material(density=2500.0, shear_modulus=1.0e6, poisson_ratio=0.25, restitution=0.4,
                       static_friction=0.5, rolling_friction=0.05)
    scene = wd.Scene()
    scene.add_plane((0.0, 0.0, 0.0), (math.sin(SLOPE), 0.0, math.cos(SLOPE)), rock)  # slide, falling to +x
    scene.add_factory(wd.Region.box((-0.1, -0.05, 0.12), (0.0, 0.05, 0.2)), rock, wd.Uniform(0.009, 0.011),
                      particles_per_second=300.0, velocity=(0.0, 0.0, -0.5), seed=int(seed),
                      capacity=int(300 * duration_hint) + 16, name="feed")
    scene.add_sink((0.25, -1.0, -1.0), (1.0, 1.0, 1.0), name="end")
    scene.set_domain((-0.5, -0.5, -0.5), (1.0, 0.5, 0.5))
    model = wd.LinearSpringDashpot(reference_speed=2.0) if contact_model == "linear" else contact_model
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return wd.Simulation(scene, contact_model=model, rayleigh_fraction=rayleigh_fraction, device=device,
                             overlap_limit=overlap_limit, expected_impact_speed=2.0)


def sensors(sim):
    return [wd.sensors.MassFlowSensor((0.05, 0.0, 0.0), (1.0, 0.0, 0.0), name="slide_end_flow"),
            wd.sensors.VelocityGridSensor((-0.05, -0.2, -0.2), (0.15, 0.2, 0.1), name="slide_velocity")]
