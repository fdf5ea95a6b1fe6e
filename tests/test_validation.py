"""Bad input is refused clearly: each public entry point raises ValueError naming the field and
its allowed range, and (property-based) nothing but warpdem's own errors comes out of any
combination of scene, material and simulation parameters."""

import math
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import warpdem as wd

OUR_ERRORS = (ValueError, wd.SimulationUnstableError, wd.CapacityError)


def rock(**kw):
    return wd.Material(**{**dict(density=2500.0, shear_modulus=1e8, poisson_ratio=0.25), **kw})


# -- named fields and ranges ---------------------------------------------------------------
@pytest.mark.parametrize("kwargs, message", [
    (dict(density=0.0), r"Material.density must be > 0 \[kg/m\^3\]"),
    (dict(density=float("nan")), r"Material.density must be finite"),
    (dict(density="heavy"), r"Material.density must be a real number"),
    (dict(poisson_ratio=0.5), r"Material.poisson_ratio must be in \(-1, 0.5\)"),
    (dict(shear_modulus=-1.0), r"Material.shear_modulus must be > 0 \[Pa\]"),
    (dict(restitution=0.0), r"Material.restitution must be in \(0, 1\]"),
    (dict(restitution=1.2), r"Material.restitution must be in \(0, 1\]"),
    (dict(static_friction=-0.1), r"Material.static_friction must be >= 0"),
    (dict(rolling_friction=float("inf")), r"Material.rolling_friction must be finite"),
    (dict(youngs_modulus=1e9), r"exactly one of youngs_modulus or shear_modulus"),
    (dict(density=1e40), r"Material.density must be <= "),
    (dict(shear_modulus=1e40), r"Material.shear_modulus must be <= "),
])
def test_material_errors_name_the_field_and_range(kwargs, message):
    with pytest.raises(ValueError, match=message):
        rock(**kwargs)


def test_scene_errors_name_the_field_and_range():
    scene = wd.Scene()
    m = rock()
    with pytest.raises(ValueError, match=r"add_spheres.radii\[1\] must be > 0 \[m\]"):
        scene.add_spheres([(0, 0, 0), (1, 0, 0)], [0.1, -0.1], m)
    with pytest.raises(ValueError, match=r"add_spheres.centers must have shape \(n, 3\)"):
        scene.add_spheres([(0, 0)], 0.1, m)
    with pytest.raises(ValueError, match=r"add_spheres.radii must have one value or 2"):
        scene.add_spheres([(0, 0, 0), (1, 0, 0)], [0.1, 0.1, 0.1], m)
    with pytest.raises(ValueError, match=r"add_sphere.center must be finite"):
        scene.add_sphere((0, float("nan"), 0), 0.1, m)
    with pytest.raises(ValueError, match=r"add_sphere.center must have 3 components"):
        scene.add_sphere((0, 0), 0.1, m)
    with pytest.raises(ValueError, match=r"add_spheres.velocities\[0\] is not finite"):
        scene.add_spheres([(0, 0, 0)], 0.1, m, velocities=[(float("inf"), 0, 0)])
    with pytest.raises(ValueError, match=r"add_plane.normal must be a non-zero vector"):
        scene.add_plane((0, 0, 0), (0, 0, 0), m)
    with pytest.raises(ValueError, match=r"add_box.upper must exceed add_box.lower"):
        scene.add_box((0, 0, 0), (1, -1, 1), m)
    with pytest.raises(ValueError, match=r"add_spheres.material must be a warpdem.Material"):
        scene.add_spheres([(0, 0, 0)], 0.1, "rock")
    with pytest.raises(ValueError, match=r"Scene.gravity must have 3 components"):
        wd.Scene(gravity=9.81)
    with pytest.raises(ValueError, match=r"set_interaction.restitution must be in \(0, 1\]"):
        scene.set_interaction(m, m, restitution=2.0)
    with pytest.raises(ValueError, match=r"Scene has no particles"):
        wd.Simulation(wd.Scene(), device="cpu")
    with pytest.raises(ValueError, match=r"add_spheres.radii\[0\] must be <= "):
        scene.add_spheres([(0, 0, 0)], 1e30, m)
    with pytest.raises(ValueError, match=r"add_spheres.centers\[0\] must be within"):
        scene.add_spheres([(1e12, 0, 0)], 0.1, m)


def simple_scene():
    scene = wd.Scene()
    m = rock()
    scene.add_plane((0, 0, 0), (0, 0, 1), m)
    scene.add_sphere((0, 0, 0.02), 0.01, m)
    return scene


@pytest.mark.parametrize("kwargs, message", [
    (dict(dt=0.0), r"dt must be > 0 \[s\]"),
    (dict(dt=-1e-5), r"dt must be > 0 \[s\]"),
    (dict(rayleigh_fraction=1.5), r"rayleigh_fraction must be in \(0, 1\]"),
    (dict(grid_cell=0.0), r"grid_cell must be > 0"),
    (dict(max_contacts_per_particle=0), r"max_contacts_per_particle must be an integer >= 1"),
    (dict(max_contacts_per_particle=2.5), r"max_contacts_per_particle must be an integer >= 1"),
    (dict(expected_impact_speed=-1.0), r"expected_impact_speed \[m/s\] must be in \(0, 10000\]"),
    (dict(expected_impact_speed=1e300), r"expected_impact_speed \[m/s\] must be in \(0, 10000\]"),
    (dict(overlap_limit=0.0), r"overlap_limit must be in \(0, 1\]"),
    (dict(speed_limit=float("nan")), r"speed_limit must be finite"),
    (dict(watchdog_interval=0), r"watchdog_interval must be an integer >= 1"),
    (dict(initial_overlap_speed=0.0), r"initial_overlap_speed must be > 0"),
    (dict(failure_checkpoint=3), r"failure_checkpoint must be a path or None"),
    (dict(track_energy="yes"), r"track_energy must be True or False"),
    (dict(contact_model="hooke"), r"contact_model must be one of"),
    (dict(device="gpu7"), r"device must be"),
])
def test_simulation_errors_name_the_setting_and_range(kwargs, message):
    with pytest.raises(ValueError, match=message):
        wd.Simulation(simple_scene(), **{"device": "cpu", **kwargs})


def test_an_initial_speed_faster_than_sound_in_rock_is_refused_by_name():
    """Impacts the scene's own velocities imply (no expected_impact_speed given) beyond 1e4 m/s
    stop with an error that names the cause and the setting, not an overflow in the step check."""
    scene = wd.Scene()
    scene.add_sphere((0.0, 0.0, 0.1), 0.01, wd.Material(density=2500.0, shear_modulus=1e8, poisson_ratio=0.25,
                                                          restitution=0.5, static_friction=0.5),
                     velocity=(2.0e4, 0.0, 0.0))
    with pytest.raises(ValueError, match=r"impacts at 2e\+04 m/s.*expected_impact_speed in \(0, 10000\]"):
        wd.Simulation(scene, device="cpu")


def test_step_and_run_arguments_are_checked():
    sim = wd.Simulation(simple_scene(), device="cpu")
    with pytest.raises(ValueError, match=r"step\(count\) must be an integer >= 1"):
        sim.step(-3)
    with pytest.raises(ValueError, match=r"step\(count\) must be an integer >= 1"):
        sim.step(2.5)
    with pytest.raises(ValueError, match=r"run\(duration\) must be >= 0 \[s\]"):
        sim.run(-1.0)
    with pytest.raises(ValueError, match=r"run\(duration\) must be finite"):
        sim.run(float("inf"))


# -- property-based: only our errors --------------------------------------------------------
ODD = [0.0, -1.0, float("nan"), float("inf"), -float("inf"), 1e300, -1e300, 1e-300, "x", None, True, [1.0, 2.0]]

materials = st.fixed_dictionaries({
    "density": st.floats(100.0, 2e4), "shear_modulus": st.floats(1e5, 1e11), "poisson_ratio": st.floats(-0.9, 0.49),
    "restitution": st.floats(0.01, 1.0), "static_friction": st.floats(0.0, 2.0), "rolling_friction": st.floats(0.0, 1.0),
})
sphere = st.fixed_dictionaries({
    "center": st.tuples(*[st.floats(-0.05, 0.05)] * 3), "radius": st.floats(0.002, 0.02),
    "velocity": st.tuples(*[st.floats(-5.0, 5.0)] * 3),
})
settings_ = st.fixed_dictionaries({}, optional={
    "dt": st.floats(1e-7, 1e-3), "rayleigh_fraction": st.floats(0.01, 1.0), "grid_cell": st.floats(0.5, 8.0),
    "max_contacts_per_particle": st.integers(1, 32), "overlap_limit": st.floats(0.01, 1.0),
    "speed_limit": st.floats(0.1, 1e3), "expected_impact_speed": st.floats(0.01, 50.0),
    "contact_model": st.sampled_from(["hertz_mindlin", "linear"]), "watchdog_interval": st.integers(1, 50),
    "initial_overlap_speed": st.floats(0.01, 1.0),
})
# at most one field per example is replaced by an odd value (half the examples are clean)
corruption = st.one_of(st.none(), st.tuples(
    st.sampled_from(["material.density", "material.shear_modulus", "material.poisson_ratio", "material.restitution",
                     "material.static_friction", "material.rolling_friction", "sphere.center", "sphere.radius",
                     "sphere.velocity", "gravity", "steps", "option.dt", "option.rayleigh_fraction",
                     "option.grid_cell", "option.max_contacts_per_particle", "option.overlap_limit",
                     "option.speed_limit", "option.expected_impact_speed", "option.contact_model",
                     "option.watchdog_interval", "option.initial_overlap_speed"]),
    st.sampled_from(ODD)))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(material=materials, spheres=st.lists(sphere, min_size=0, max_size=6), planes=st.booleans(),
       gravity=st.tuples(*[st.floats(-20.0, 20.0)] * 3), options=settings_, steps=st.integers(1, 40),
       corrupt=corruption)
def test_any_input_gives_only_our_errors(material, spheres, planes, gravity, options, steps, corrupt):
    """Whatever the inputs, warpdem either runs or raises ValueError, SimulationUnstableError or
    CapacityError (never a TypeError, ZeroDivisionError, IndexError, a Warp error or a hang)."""
    if corrupt is not None:
        where, value = corrupt
        group, name = where.split(".") if "." in where else (where, None)
        if group == "material":
            material[name] = value
        elif group == "sphere" and spheres:
            spheres[0][name] = value
        elif group == "option":
            options[name] = value
        elif group == "gravity":
            gravity = value
        elif group == "steps":
            steps = value
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            m = wd.Material(**material)
            scene = wd.Scene(gravity=gravity)
            if planes:
                scene.add_box((-0.1, -0.1, -0.1), (0.1, 0.1, 0.1), m)
            for s in spheres:
                scene.add_sphere(s["center"], s["radius"], m, velocity=s["velocity"])
            sim = wd.Simulation(scene, device="cpu", **options)
            sim.step(steps)
            e = sim.energy()
            assert math.isfinite(e.total)
            sim.contacts()
        except OUR_ERRORS as err:
            event(type(err).__name__)
            assert str(err)  # every error says something
        else:
            event("ran")
