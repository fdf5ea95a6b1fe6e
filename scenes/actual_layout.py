"""The seed's "actual" layout: 3 conveyor belts and 3 transfer chutes in series.

    python scenes/actual_layout.py                       # 0.5 s at 200 particles/s, prints a summary
    python scenes/actual_layout.py --feed-rate 400 --duration 6
    warpdem run scenes/actual_layout.py --duration 8 --out results

Belt 1 feeds chute 1, which turns the stream through 90 degrees onto belt 2; chute 2 turns it onto
belt 3, and chute 3 drops it into a bin (a sink that counts the mass it receives). The three chutes
are the same CAD part (trial_chute.stl, millimetres), placed and turned with each belt's heading,
as a layout drawing would repeat one chute design. Rio Tinto's own chute geometry is not public;
this layout reproduces the arrangement the seed report describes.
"""

import argparse
import math
import os
import time

import warpdem as wd

# -- parameters (SI units unless stated) -------------------------------------------------------
BELT_SPEED = 2.0  # all belts [m/s]
FEED_RATE = 200.0  # [particles/s]
PARTICLE_RADIUS = 0.0125  # mean radius [m]
RADIUS_SPREAD = 0.1  # radii uniform in (1 -/+ spread) x mean [-]
BELT_WIDTH = 0.6  # [m]
TROUGH_ANGLE = 20.0  # [deg]
HEAD_PULLEY_RADIUS = 0.2  # [m]
BELT_LENGTHS = (2.0, 3.0, 3.0)  # tail to head pulley top of belts 1, 2, 3 [m]
BELT_INCLINES = (0.0, 8.0, 8.0)  # [deg]
FIRST_DISCHARGE_HEIGHT = 3.2  # head pulley top of belt 1 above the floor [m]
CHUTE_DROP = 1.15  # discharge point to the next belt's surface [m]
CHUTE_DUCT_CENTRE = 0.3  # the chute's outlet centre, ahead of the discharge point [m]
CHUTE_FILE = "trial_chute.stl"  # CAD chute, millimetres
CHUTE_SCALE = 0.001  # file units to metres
DURATION = 0.5  # default simulated time [s]
RAYLEIGH_FRACTION = 0.15  # [-]
CONTACT_MODEL = "hertz_mindlin"
SEED = 2

ROCK = dict(density=2500.0, shear_modulus=1.0e7, poisson_ratio=0.25, restitution=0.5, static_friction=0.55,
            rolling_friction=0.1)
STEEL = dict(density=7800.0, shear_modulus=7.0e10, poisson_ratio=0.3, restitution=0.5, static_friction=0.4,
             rolling_friction=0.05)
RUBBER = dict(density=1200.0, shear_modulus=1.0e7, poisson_ratio=0.45, restitution=0.6, static_friction=0.8,
              rolling_friction=0.1)

PARAMETERS = {
    "feed_rate": (FEED_RATE, "particles/s"),
    "belt_speed": (BELT_SPEED, "m/s"),
    "particle_radius": (PARTICLE_RADIUS, "m"),
}


def _turn(heading_deg: float, vector):
    """``vector`` (x, y, z) turned by ``heading_deg`` about the vertical."""
    c, s = math.cos(math.radians(heading_deg)), math.sin(math.radians(heading_deg))
    return (c * vector[0] - s * vector[1], s * vector[0] + c * vector[1], vector[2])


def build(*, device=None, feed_rate=FEED_RATE, belt_speed=BELT_SPEED, particle_radius=PARTICLE_RADIUS,
          duration_hint=10.0) -> wd.Simulation:
    rock = wd.Material(name="rock", **ROCK)
    steel = wd.Material(name="steel", **STEEL)
    rubber = wd.Material(name="rubber", **RUBBER)
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    scene.set_interaction(rock, rubber, static_friction=0.6, rolling_friction=0.1)
    scene.set_interaction(rock, steel, static_friction=0.4, rolling_friction=0.05)
    chute_file = os.path.join(os.path.dirname(os.path.abspath(__file__)), CHUTE_FILE)

    belts, chutes = [], []
    heading = 0.0  # belt 1 runs along +x; each chute turns the stream by +90 degrees
    length, incline = BELT_LENGTHS[0], BELT_INCLINES[0]
    run = length * math.cos(math.radians(incline))
    rise = length * math.sin(math.radians(incline))
    origin = (-run, 0.0, FIRST_DISCHARGE_HEIGHT - rise)
    lowest = FIRST_DISCHARGE_HEIGHT
    for k in range(3):
        belt = scene.add_conveyor(length=BELT_LENGTHS[k], width=BELT_WIDTH, speed=belt_speed,
                                  head_pulley_radius=HEAD_PULLEY_RADIUS, material=rubber, trough_angle=TROUGH_ANGLE,
                                  incline=BELT_INCLINES[k], skirts=wd.Skirts(length=1.2, height=0.12, spacing=0.45),
                                  origin=origin, heading=_turn(heading, (1.0, 0.0, 0.0)), name=f"belt{k + 1}")
        half = math.radians(heading) / 2.0
        chute = scene.add_mesh(chute_file, steel, scale=CHUTE_SCALE, rotation=(0.0, 0.0, math.sin(half), math.cos(half)),
                               offset=belt.discharge_point, name=f"chute{k + 1}")
        belts.append(belt)
        chutes.append(chute)
        outlet = [a + b for a, b in zip(belt.discharge_point, _turn(heading, (CHUTE_DUCT_CENTRE, 0.0, 0.0)))]
        heading += 90.0
        if k < 2:  # the next belt starts under this chute's outlet and runs at right angles
            length, incline = BELT_LENGTHS[k + 1], BELT_INCLINES[k + 1]
            back = _turn(heading, (-0.7, 0.0, 0.0))
            origin = (outlet[0] + back[0], outlet[1] + back[1], belt.discharge_point[2] - CHUTE_DROP
                      - 0.7 * math.tan(math.radians(incline)))
            lowest = min(lowest, origin[2])
    # the bin under the last chute
    bin_top = belts[-1].discharge_point[2] - CHUTE_DROP
    scene.add_sink((outlet[0] - 0.6, outlet[1] - 0.6, bin_top - 1.0), (outlet[0] + 0.6, outlet[1] + 0.6, bin_top),
                   name="bin")
    lowest = min(lowest, bin_top)

    region = belts[0].feed_region(0.15, 0.6, height=4.0 * particle_radius, clearance=0.5 * particle_radius)
    sizes = wd.Uniform((1.0 - RADIUS_SPREAD) * particle_radius, (1.0 + RADIUS_SPREAD) * particle_radius)
    scene.add_factory(region, rock, sizes, particles_per_second=feed_rate, velocity=belt_speed * belts[0].direction,
                      capacity=int(math.ceil(feed_rate * min(duration_hint, 12.0))) + 64, seed=SEED, name="feed")
    scene.set_domain((-6.0, -2.0, lowest - 1.2), (6.0, 8.0, FIRST_DISCHARGE_HEIGHT + 1.0))
    sim = wd.Simulation(scene, contact_model=CONTACT_MODEL, rayleigh_fraction=RAYLEIGH_FRACTION, device=device,
                        expected_impact_speed=math.hypot(belt_speed, math.sqrt(2.0 * 9.81 * CHUTE_DROP)))
    sim.belts = {b.name: b for b in belts}
    sim.surfaces = {s.name: s for b in belts for s in b.surfaces.values()}
    sim.surfaces.update({c.name: c for c in chutes})
    return sim


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--feed-rate", type=float, default=FEED_RATE, help="[particles/s]")
    parser.add_argument("--duration", type=float, default=DURATION, help="simulated time [s]")
    parser.add_argument("--device", default=None)
    args = parser.parse_args()
    sim = build(device=args.device, feed_rate=args.feed_rate, duration_hint=args.duration)
    print(f"actual layout on {sim.model.device}: 3 belts, 3 chutes, {sim.model.meshes.count} walls; "
          f"dt = {sim.dt:.3g} s ({sim.rayleigh_percent:.0f} % of Rayleigh)")
    started = time.time()
    frames = 5
    for _ in range(frames):
        sim.run(args.duration / frames)
        feed = sim.factories.factories[0]
        removed = sim.removed()
        print(f"t = {sim.time:.3f} s  inserted {feed.inserted}  in the model {int(sim.active().sum())}  "
              f"in the bin {removed['bin'][0]} ({removed['bin'][1]:.3f} kg)  spilled {removed['domain'][0]}")
    wall = time.time() - started
    print(f"{wall:.1f} s wall ({sim.step_count / wall:.0f} steps/s)")


if __name__ == "__main__":
    main()
