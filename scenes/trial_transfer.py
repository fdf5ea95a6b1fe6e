"""The seed's trial transfer: particles fed on a belt at 2 m/s fall through a transfer chute onto
a second belt at 2 m/s (feed 100, 200 or 400 particles/s, Table 1 of the seed report).

    python scenes/trial_transfer.py                      # 0.5 s at 200 particles/s, prints a summary
    python scenes/trial_transfer.py --feed-rate 400 --duration 2
    warpdem run scenes/trial_transfer.py --feed-rate 100 --duration 5 --out results

The feed belt (troughed, with skirts at the loading zone) carries the particles into the head
box of the chute; they leave the head pulley on a near-horizontal trajectory (v^2 / (g R) > 1),
strike the impact wall, fall down the duct and land on the receiving belt, which runs at right
angles and carries them to a sink at its head end, where their mass is counted. The chute is the
CAD file trial_chute.stl beside this script (millimetres; made by make_chute_stl.py), loaded
through the same mesh import a user's chute would take. The seed's rocks are 3-sphere clumps:
``--shape rock3`` feeds them (each rock has the volume, so the mass, of a sphere of the particle
radius, and a seeded random orientation); the default feeds spheres.

    python scenes/trial_transfer.py --shape rock3 --feed-rate 100 --duration 2
"""

import argparse
import math
import os
import time

import numpy as np
import warp as wp

import warpdem as wd
import warpdem.sensors  # noqa: F401  (wd.sensors)
from warpdem.solver import device_kind

# -- parameters (SI units unless stated) -------------------------------------------------------
BELT_SPEED = 2.0  # both belts [m/s]
FEED_RATE = 200.0  # [particles/s]: the seed's study uses 100, 200 and 400
PARTICLE_RADIUS = 0.0125  # mean radius [m]
RADIUS_SPREAD = 0.1  # radii uniform in (1 -/+ spread) x mean [-]
BELT_WIDTH = 0.6  # [m]
TROUGH_ANGLE = 20.0  # idler wing angle [deg]
HEAD_PULLEY_RADIUS = 0.2  # [m]
FEED_BELT_LENGTH = 2.0  # tail to head pulley top [m]
RECEIVING_BELT_LENGTH = 3.0  # [m]
DISCHARGE_HEIGHT = 1.5  # head pulley top above the floor [m]
DROP = 1.15  # discharge point to the receiving belt's surface [m]
CHUTE_OUTLET_DEPTH = 1.05  # the duct's outlet below the discharge point [m] (make_chute_stl.py OUTLET)
CHUTE_FILE = "trial_chute.stl"  # CAD chute, millimetres
CHUTE_SCALE = 0.001  # file units to metres
DURATION = 0.5  # default simulated time [s]
RAYLEIGH_FRACTION = 0.15  # time step as a fraction of the Rayleigh time [-]
CONTACT_MODEL = "hertz_mindlin"  # or "linear"
SEED = 1
SHAPE = "sphere"  # "sphere", or "rock3": the seed's 3-sphere rock (warpdem.shapes.rock3)
ROCK_SPACING = 1.2  # rock3: centre distance of its spheres in sphere radii [-] (overlapping)
NEIGHBOR_SKIN = {"cpu": 0.4, "cuda": 1.2}  # neighbour and mesh candidate rows kept across steps [R_min], by device
# kind (0: rebuilt every step); on an H100 the graph step at 400 particles took 70.0 us at 0.4, 64.1 at 0.8 and
# 59.5 at 1.2 (benchmarks/RESULTS.md, 2026-12-24); the CPU, bound by work, keeps the smaller rows

ROCK = dict(density=2500.0, shear_modulus=1.0e7, poisson_ratio=0.25, restitution=0.5, static_friction=0.55,
            rolling_friction=0.1)  # [kg/m^3], [Pa], [-] ...: soft for a practical time step, as EDEM users do
STEEL = dict(density=7800.0, shear_modulus=7.0e10, poisson_ratio=0.3, restitution=0.5, static_friction=0.4,
             rolling_friction=0.05)
RUBBER = dict(density=1200.0, shear_modulus=1.0e7, poisson_ratio=0.45, restitution=0.6, static_friction=0.8,
              rolling_friction=0.1)

# for `warpdem run` (warpdem.cli): options and their defaults
PARAMETERS = {
    "feed_rate": (FEED_RATE, "particles/s"),
    "belt_speed": (BELT_SPEED, "m/s"),
    "particle_radius": (PARTICLE_RADIUS, "m"),
    "shape": (SHAPE, "sphere or rock3 (the seed's 3-sphere rock)"),
    "contact_model": (CONTACT_MODEL, "hertz_mindlin or linear (k_n matched to Hertz at the impact speed)"),
    "rayleigh_fraction": (RAYLEIGH_FRACTION, "time step as a fraction of the Rayleigh time"),
    "grid_cell": (0.0, "hash-grid cell in R_min (0: the largest particle's diameter plus the skin)"),
    "seed": (SEED, "factory seed (positions, sizes, orientations)"),
    "feed_start": (0.1, "start of the feed zone along the feed belt, from its tail [m]"),
    "feed_length": (0.8, "length of the feed zone along the feed belt [m]"),
    "neighbor_skin": (None, "neighbour skin in R_min (a speed setting: results are the same); "
                            "default 0.4 on the CPU, 1.2 on CUDA"),
}


def rock_template(particle_radius: float) -> wd.ClumpTemplate:
    """The seed's 3-sphere rock with the volume of a sphere of ``particle_radius`` [m]."""
    unit = wd.shapes.rock3(1.0, spacing=ROCK_SPACING)
    sphere_radius = particle_radius * (4.0 / 3.0 * math.pi / unit.volume) ** (1.0 / 3.0)
    return wd.shapes.rock3(sphere_radius, spacing=ROCK_SPACING)

# the study of accuracy against cost (`warpdem sweep scenes/trial_transfer.py`): the seed report's
# Table 1 (warpdem.study.TABLE_1_AXES, 54 cases) with Hertz-Mindlin references at 5 % of the
# Rayleigh time; the small form feeds half the rates from nearer the head pulley, for less time
STUDY = {
    "seeds": [1, 2, 3],
    "duration": 3.0,
    "window": (1.5, 3.0),
    "sample_interval": 0.01,
    "small": {
        "axes": {"rayleigh_fraction": [0.75, 0.5, 0.25], "feed_rate": [50.0, 100.0, 200.0],
                 "grid_cell": [20.5, 30.5, 40.5], "contact_model": ["linear", "hertz_mindlin"]},
        "seeds": [1, 2, 3],
        "duration": 2.4,
        "window": (0.8, 2.4),
        "fixed": {"feed_start": 0.6, "feed_length": 1.3},
    },
}


def impact_speed(belt_speed: float = BELT_SPEED) -> float:
    """The scene's typical impact speed [m/s]: belt speed combined with the free fall of the drop."""
    return math.hypot(belt_speed, math.sqrt(2.0 * 9.81 * DROP))


def contact_model_for(name: str, belt_speed: float = BELT_SPEED):
    """The contact model called ``name``. The linear law's k_n is derived per contact so that its peak
    overlap at the scene's impact speed equals Hertz's (:class:`warpdem.LinearSpringDashpot` with
    ``reference_speed`` = :func:`impact_speed`): the two laws are then comparable where contacts
    matter most, at the chute's impact wall and on the receiving belt."""
    if name == "linear":
        return wd.LinearSpringDashpot(reference_speed=impact_speed(belt_speed))
    if name == "hertz_mindlin":
        return "hertz_mindlin"
    raise ValueError(f"trial_transfer.contact_model must be 'hertz_mindlin' or 'linear', got {name!r}")


def build(*, device=None, feed_rate=FEED_RATE, belt_speed=BELT_SPEED, particle_radius=PARTICLE_RADIUS,
          shape=SHAPE, contact_model=CONTACT_MODEL, rayleigh_fraction=RAYLEIGH_FRACTION, grid_cell=0.0, seed=SEED,
          feed_start=0.1, feed_length=0.8, neighbor_skin=None, duration_hint=10.0) -> wd.Simulation:
    """The trial transfer as a :class:`warpdem.Simulation` (not yet run).

    ``shape`` is "sphere" or "rock3" (rocks of the same volume as a sphere of ``particle_radius``,
    sizes spread as the spheres' are). ``contact_model`` is "hertz_mindlin" or "linear" (see
    :func:`contact_model_for`); ``rayleigh_fraction`` sets the step; ``grid_cell`` is the hash-grid
    cell in R_min (0 or None: the engine's default, the largest diameter plus the skin); ``seed`` seeds the factory;
    the feed zone runs along the feed belt from ``feed_start`` [m] (from the tail) for ``feed_length``
    [m], within the belt's 2 m (a later start brings the first particles to the chute sooner).
    ``neighbor_skin`` [R_min] keeps neighbour rows and the chute's and belts' candidate triangles
    across steps (see ``warpdem.Simulation``; the results are the same with 0, only slower); None
    takes the device's (``NEIGHBOR_SKIN``).
    ``duration_hint`` [s] sizes the particle slots (removed particles' slots are reused).
    """
    if neighbor_skin is None:
        neighbor_skin = NEIGHBOR_SKIN[device_kind(wp.get_device(device))]
    if shape not in ("sphere", "rock3"):
        raise ValueError(f"trial_transfer.shape must be 'sphere' or 'rock3', got {shape!r}")
    model = contact_model_for(contact_model, belt_speed)
    if not 0.0 <= feed_start < FEED_BELT_LENGTH:
        raise ValueError(f"trial_transfer.feed_start must be in [0, {FEED_BELT_LENGTH:g}) m, got {feed_start!r}")
    if not 0.0 < feed_length <= FEED_BELT_LENGTH - feed_start:
        raise ValueError(f"trial_transfer.feed_length must be in (0, {FEED_BELT_LENGTH:g} - feed_start] = "
                         f"(0, {FEED_BELT_LENGTH - feed_start:g}] m, got {feed_length!r}")
    rock = wd.Material(name="rock", **ROCK)
    steel = wd.Material(name="steel", **STEEL)
    rubber = wd.Material(name="rubber", **RUBBER)
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))

    top = DISCHARGE_HEIGHT
    feed = scene.add_conveyor(length=FEED_BELT_LENGTH, width=BELT_WIDTH, speed=belt_speed,
                              head_pulley_radius=HEAD_PULLEY_RADIUS, material=rubber, trough_angle=TROUGH_ANGLE,
                              skirts=wd.Skirts(length=0.9, height=0.15), origin=(-FEED_BELT_LENGTH, 0.0, top),
                              heading=(1.0, 0.0, 0.0), name="feed_belt")
    chute = scene.add_mesh(os.path.join(os.path.dirname(os.path.abspath(__file__)), CHUTE_FILE), steel,
                           scale=CHUTE_SCALE, offset=feed.discharge_point, name="chute")
    # the receiving belt runs along +y under the chute's outlet (duct x from 0.05 to 0.55 m)
    duct_centre_x = 0.3
    receiving = scene.add_conveyor(length=RECEIVING_BELT_LENGTH, width=BELT_WIDTH + 0.2, speed=belt_speed,
                                   head_pulley_radius=HEAD_PULLEY_RADIUS, material=rubber, trough_angle=TROUGH_ANGLE,
                                   skirts=wd.Skirts(length=1.3, height=0.1, spacing=0.6),
                                   origin=(duct_centre_x, -0.7, top - DROP), heading=(0.0, 1.0, 0.0),
                                   name="receiving_belt")
    scene.set_interaction(rock, rubber, static_friction=0.6, rolling_friction=0.1)
    scene.set_interaction(rock, steel, static_friction=0.4, rolling_friction=0.05)

    region = feed.feed_region(feed_start, feed_length, height=6.0 * particle_radius, clearance=0.5 * particle_radius)
    template = rock_template(particle_radius) if shape == "rock3" else None
    size = particle_radius if template is None else template.min_radius  # radius of a sphere, or of a rock's spheres
    sizes = wd.Uniform((1.0 - RADIUS_SPREAD) * size, (1.0 + RADIUS_SPREAD) * size)
    scene.add_factory(region, rock, sizes, particles_per_second=feed_rate, velocity=belt_speed * feed.direction,
                      capacity=int(math.ceil(feed_rate * min(duration_hint, 6.0))) + 64, seed=int(seed), name="feed",
                      template=template)
    head = receiving.discharge_point
    scene.add_sink((head[0] - 1.0, head[1] - 0.3, head[2] - 1.0), (head[0] + 1.0, head[1] + 1.0, head[2] + 1.0),
                   name="delivered")
    scene.set_domain((-FEED_BELT_LENGTH - 0.5, -1.5, top - DROP - 0.6), (1.5, RECEIVING_BELT_LENGTH + 1.0, top + 1.0))
    sim = wd.Simulation(scene, contact_model=model, rayleigh_fraction=rayleigh_fraction, device=device,
                        grid_cell=grid_cell or None, expected_impact_speed=impact_speed(belt_speed),
                        neighbor_skin=neighbor_skin)
    sim.surfaces = {**feed.surfaces, chute.name: chute, **receiving.surfaces}
    sim.belts = {"feed_belt": feed, "receiving_belt": receiving}
    return sim


def sensors(sim) -> list:
    """What the study of accuracy against cost compares (and `warpdem run` records): the mass flow
    out of the chute, the mean velocity in the last 0.2 m of the duct and on the receiving belt
    past the chute, and contact-force statistics."""
    exit_z = DISCHARGE_HEIGHT - CHUTE_OUTLET_DEPTH  # the chute's discharge point is the head pulley's top
    duct = ((0.05, -0.35), (0.55, 0.35))  # duct cross-section (x, y) [m], from make_chute_stl.py
    receiving = sim.belts["receiving_belt"]
    belt_z = receiving.origin[2]
    return [
        wd.sensors.MassFlowSensor((0.3, 0.0, exit_z + 0.1), (0.0, 0.0, -1.0),
                                  lower=(duct[0][0], duct[0][1], exit_z), upper=(duct[1][0], duct[1][1], exit_z + 0.2),
                                  name="chute_exit_flow"),
        wd.sensors.VelocityGridSensor((duct[0][0], duct[0][1], exit_z), (duct[1][0], duct[1][1], exit_z + 0.2),
                                      name="chute_exit_velocity"),
        wd.sensors.VelocityGridSensor((receiving.origin[0] - 0.5, 0.45, belt_z - 0.1),
                                      (receiving.origin[0] + 0.5, receiving.origin[1] + RECEIVING_BELT_LENGTH, belt_z + 0.3),
                                      name="receiving_belt_velocity"),
        wd.sensors.ContactForceSensor(name="contact_forces"),
    ]


def particle_centres(sim):
    """Centres [m] and velocities [m/s] of the particles in the model: free spheres, and rocks
    (clumps) at their centre of mass."""
    active = sim.active()
    if sim.model.bodies is not None:
        active &= sim.model.bodies.host["sphere_body"] < 0
    on = sim.clump_active()
    x = np.concatenate([sim.positions()[active], sim.clump_positions()[on]])
    v = np.concatenate([sim.velocities()[active], sim.clump_velocities()[on]])
    return x, v


def held_mass(sim) -> float:
    """Mass in the model [kg] (each rock counted once)."""
    free = sim.active()
    if sim.model.bodies is not None:
        free &= sim.model.bodies.host["sphere_body"] < 0
    return float(sim.model.particle_mass.numpy()[free].astype(float).sum() + sim.clump_masses()[sim.clump_active()].sum())


def summary(sim) -> dict:
    """Where the particles are [count] and what the sink took [kg]."""
    x, _ = particle_centres(sim)
    receiving = sim.belts["receiving_belt"]
    feed_factory = sim.factories.factories[0]
    delivered, delivered_mass = sim.removed().get("delivered", (0, 0.0))
    spilled, spilled_mass = sim.removed().get("domain", (0, 0.0))
    on_receiving = int(((x[:, 2] < receiving.origin[2] + 0.3) & (x[:, 1] > receiving.origin[1])).sum())
    return {"time": sim.time, "inserted": feed_factory.inserted, "inserted_mass": feed_factory.inserted_mass,
            "in_flight_or_on_belts": len(x), "on_receiving_belt": on_receiving,
            "delivered": delivered, "delivered_mass": delivered_mass, "spilled": spilled,
            "lowest": float(x[:, 2].min()) if len(x) else float("nan")}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--feed-rate", type=float, default=FEED_RATE, help="[particles/s] (seed: 100, 200, 400)")
    parser.add_argument("--duration", type=float, default=DURATION, help="simulated time [s]")
    parser.add_argument("--device", default=None, help='"cpu", "cuda", ... (default: Warp\'s default)')
    parser.add_argument("--shape", default=SHAPE, choices=["sphere", "rock3"],
                        help="particle shape: spheres, or the seed's 3-sphere rocks (default %(default)s)")
    args = parser.parse_args()
    sim = build(device=args.device, feed_rate=args.feed_rate, duration_hint=args.duration, shape=args.shape)
    print(f"trial transfer on {sim.model.device}: feed {args.feed_rate:g} {args.shape} particles/s at {BELT_SPEED:g} m/s, "
          f"dt = {sim.dt:.3g} s ({sim.rayleigh_percent:.0f} % of Rayleigh), "
          f"{sim.model.meshes.face_wall.shape[0]} mesh triangles")
    started = time.time()
    frames = 5
    for _ in range(frames):
        sim.run(args.duration / frames)
        s = summary(sim)
        print(f"t = {s['time']:.3f} s  inserted {s['inserted']}  in the model {s['in_flight_or_on_belts']}  "
              f"on the receiving belt {s['on_receiving_belt']}  delivered {s['delivered']}  spilled {s['spilled']}")
    wall = time.time() - started
    s = summary(sim)
    print(f"fed {s['inserted_mass']:.3f} kg in {s['time']:.2f} s; delivered {s['delivered_mass']:.3f} kg; "
          f"{wall:.1f} s wall ({sim.step_count / wall:.0f} steps/s)")


if __name__ == "__main__":
    main()
