"""Property-based: mesh walls, conveyors and factories with any parameters give only warpdem's own
errors (ValueError, SimulationUnstableError, CapacityError)."""

import warnings

import numpy as np
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import warpdem as wd

OUR_ERRORS = (ValueError, wd.SimulationUnstableError, wd.CapacityError)
ROCK = dict(density=2500.0, shear_modulus=1e8, poisson_ratio=0.25, restitution=0.5, static_friction=0.5)
ODD = [0.0, -1.0, float("nan"), float("inf"), 1e300, -1e300, "x", None, [1.0, 2.0]]

coordinate = st.floats(-0.2, 0.2)
params = st.fixed_dictionaries({
    "vertices": st.lists(st.tuples(coordinate, coordinate, coordinate), min_size=3, max_size=6),
    "faces": st.one_of(st.just([[0, 1, 2]]), st.lists(st.tuples(*[st.integers(0, 2)] * 3), min_size=1, max_size=3)),
    "scale": st.floats(0.5, 2.0), "wall_velocity": st.tuples(*[st.floats(-2.0, 2.0)] * 3),
    "length": st.floats(0.2, 3.0), "width": st.floats(0.1, 1.0), "speed": st.floats(-5.0, 5.0),
    "pulley": st.floats(0.02, 0.5), "incline": st.floats(-45.0, 45.0), "trough": st.floats(0.0, 60.0),
    "rate": st.floats(1.0, 2000.0), "radius": st.floats(0.002, 0.03),
    "lower": st.tuples(*[st.floats(-0.1, -0.04)] * 3), "upper": st.tuples(*[st.floats(0.04, 0.1)] * 3),
})
corruption = st.one_of(st.none(), st.tuples(st.sampled_from(sorted(
    ["vertices", "faces", "scale", "wall_velocity", "length", "width", "speed", "pulley", "incline", "trough",
     "rate", "radius", "lower", "upper"])), st.sampled_from(ODD)))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(p=params, mesh=st.booleans(), belt=st.booleans(), factory=st.booleans(), corrupt=corruption,
       steps=st.integers(1, 30))
def test_walls_and_factories_give_only_our_errors(p, mesh, belt, factory, corrupt, steps):
    """At most one parameter per example is replaced by an odd value (half the examples are clean)."""
    if corrupt is not None:
        p[corrupt[0]] = corrupt[1]
    rock = wd.Material(**ROCK)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            scene = wd.Scene()
            scene.add_plane((0.0, 0.0, -0.5), (0.0, 0.0, 1.0), rock)
            scene.add_sphere((0.0, 0.0, 0.1), 0.01, rock)
            if mesh:
                scene.add_mesh((p["vertices"], p["faces"]), rock, scale=p["scale"], linear_velocity=p["wall_velocity"])
            if belt:
                scene.add_conveyor(length=p["length"], width=p["width"], speed=p["speed"],
                                   head_pulley_radius=p["pulley"], material=rock, incline=p["incline"],
                                   trough_angle=p["trough"], origin=(0.0, 0.0, -0.3))
            if factory:
                region = wd.Region.box(p["lower"], p["upper"])
                scene.add_factory(region, rock, wd.Fixed(p["radius"]), particles_per_second=p["rate"], stop=0.05)
            sim = wd.Simulation(scene, device="cpu", rayleigh_fraction=0.5)
            sim.step(steps)
            sim.contacts()
            assert np.isfinite(sim.energy().total)
        except OUR_ERRORS as err:
            event(type(err).__name__)
            assert str(err)
        else:
            event("ran")
