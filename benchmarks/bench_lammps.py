"""warpdem against LAMMPS's GRANULAR package on this machine's CPU, one core each, same run.

The dense case of bench_settling.py (slightly compressed simple-cubic block in a box, Hertz with
Mindlin tangential history, same particles, same material, same time step, same neighbour skin),
run by warpdem on Warp's CPU device (one thread) and by LAMMPS (serial, OMP_NUM_THREADS=1,
``pair_style granular`` hertz/material + mindlin + tsuji damping, ``fix wall/gran`` planes,
``nve/sphere``). LAMMPS runs in its own Python (the wheel needs an MPI library on the path):

    python3 -m venv /tmp/lmp && /tmp/lmp/bin/pip install "lammps[mpi]"
    LD_LIBRARY_PATH=/tmp/lmp/lib python benchmarks/bench_lammps.py --lammps-python /tmp/lmp/bin/python

Both settle the block for ``--settle-steps``, run ``--warm-runs`` untimed runs of ``--steps`` (so
that neither's first-call costs of a run length enter the timing), then the timed run. Prints
particle-steps per second of each and their ratio, and the mean overlap of both after the same
simulated time (a physics cross-check: the same block should compress the same way).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
import warnings

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_settling import RADIUS, build  # noqa: E402

LAMMPS_SCRIPT = textwrap.dedent('''
    import json, sys, time
    import lammps
    cfg = json.loads(sys.argv[1])
    lmp = lammps.lammps(cmdargs=["-log", "none", "-screen", "none"])
    E, e, nu, mu = cfg["youngs"], cfg["restitution"], cfg["poisson"], cfg["friction"]
    law = f"hertz/material {E} {e} {nu} tangential mindlin NULL 1.0 {mu} damping tsuji"
    if cfg["rolling_friction"] > 0.0:
        # spring-dashpot-slider rolling resistance, the counterpart of warpdem's EPSD law (same
        # coefficient; stiffness and damping of the same order, so the cost compares like for like)
        law += f" rolling sds {cfg['rolling_stiffness']} {cfg['rolling_damping']} {cfg['rolling_friction']}"
    W, H = cfg["width"], cfg["height"]
    for line in [
        "units si", "atom_style sphere", "atom_modify map array", "boundary f f f", "newton off",
        "comm_modify vel yes", f"region box block 0 {W} 0 {W} 0 {H} units box",
        f"read_data {cfg['data']}", "pair_style granular", f"pair_coeff * * {law}",
        f"fix wx all wall/gran granular {law} xplane 0 {W}",
        f"fix wy all wall/gran granular {law} yplane 0 {W}",
        f"fix wz all wall/gran granular {law} zplane 0 {H}",
        "fix integrate all nve/sphere", "fix g all gravity 9.81 vector 0 0 -1",
        f"timestep {cfg['dt']}", f"neighbor {cfg['skin']} bin", "neigh_modify delay 0 every 1 check yes",
        "thermo 0",
    ]:
        lmp.command(line)
    lmp.command(f"run {cfg['settle_steps']}")
    for _ in range(cfg["warm_runs"]):
        lmp.command(f"run {cfg['steps']}")
    t0 = time.perf_counter()
    lmp.command(f"run {cfg['steps']}")
    seconds = time.perf_counter() - t0
    x = lmp.numpy.extract_atom("x").copy()
    print(json.dumps({"seconds": seconds, "z_mean": float(x[:, 2].mean())}))
''')


ROLLING_STIFFNESS = 250.0
"""LAMMPS ``rolling sds`` spring [N/m] (about 2.25 k_n mu_r^2 at this block's overlap and mu_r = 0.05, as warpdem's k_r / R^2)."""
ROLLING_DAMPING = 0.1
"""LAMMPS ``rolling sds`` damping [N s/m]."""


def write_data(path, x, radius, density, width, height):
    with open(path, "w") as f:
        f.write(f"warpdem block\n\n{len(x)} atoms\n1 atom types\n\n0 {width} xlo xhi\n0 {width} ylo yhi\n"
                f"0 {height} zlo zhi\n\nAtoms # sphere\n\n")
        for k, p in enumerate(x):
            f.write(f"{k + 1} 1 {2 * radius[k]} {density} {p[0]} {p[1]} {p[2]}\n")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--lammps-python", default="/tmp/lmp/bin/python")
    parser.add_argument("--sizes", type=int, nargs="+", default=[3000])
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--settle-steps", type=int, default=50)
    parser.add_argument("--warm-runs", type=int, default=1,
                        help="untimed runs of --steps steps after the settle, in both codes, before the timed one "
                             "(warpdem's first call of a new length captures its step graphs: 0.16 s at 3,000 spheres)")
    parser.add_argument("--skin", type=float, default=0.4, help="neighbour skin [R_min], both codes")
    parser.add_argument("--rolling-friction", type=float, default=0.0,
                        help="mu_r of both codes (0: no rolling resistance in either; > 0: warpdem's EPSD law "
                             "against LAMMPS's rolling sds)")
    parser.add_argument("--track-energy", action="store_true",
                        help="keep warpdem's loss ledger on (LAMMPS books no dissipated energy)")
    parser.add_argument("--json")
    args = parser.parse_args(argv)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    rows = []
    for count in args.sizes:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sim = build(count, "cpu", args.skin, rolling_friction=args.rolling_friction,
                        track_energy=args.track_energy)
        mat = sim.model.materials[0]
        props = sim.model.pair_properties_host[0][0]
        x0 = sim.positions()
        planes = sim.model.host["plane_point"]
        width, height = float(planes[:, 0].max()), float(planes[:, 2].max())
        # warpdem
        sim.step(args.settle_steps)
        for _ in range(args.warm_runs):  # warpdem captures its step graphs for a new call length in the first
            sim.step(args.steps)
        t0 = time.perf_counter()
        sim.step(args.steps)
        warp_seconds = time.perf_counter() - t0
        warp_z = float(sim.positions()[:, 2].mean())
        # LAMMPS
        with tempfile.TemporaryDirectory() as tmp:
            data = os.path.join(tmp, "block.data")
            write_data(data, x0, sim.model.host["radius"], mat.density, width, height)
            cfg = {"youngs": mat.youngs_modulus, "poisson": mat.poisson_ratio, "restitution": mat.restitution,
                   "friction": props["static_friction"], "width": width, "height": height, "data": data,
                   "dt": sim.dt, "skin": args.skin * RADIUS,
                   "rolling_friction": args.rolling_friction, "rolling_stiffness": ROLLING_STIFFNESS,
                   "rolling_damping": ROLLING_DAMPING, "steps": args.steps, "settle_steps": args.settle_steps,
                   "warm_runs": args.warm_runs}
            out = subprocess.run([args.lammps_python, "-c", LAMMPS_SCRIPT, json.dumps(cfg)], capture_output=True,
                                 text=True, env=env)
            if out.returncode != 0:
                raise SystemExit(f"LAMMPS failed: {out.stderr.strip().splitlines()[-1] if out.stderr else out.returncode}")
            lmp = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append({"N": count, "rolling_friction": args.rolling_friction, "track_energy": args.track_energy,
                     "steps": args.steps, "warm_runs": args.warm_runs, "dt": sim.dt,
                     "warpdem_particle_steps_per_s": count * args.steps / warp_seconds,
                     "lammps_particle_steps_per_s": count * args.steps / lmp["seconds"],
                     "warpdem_z_mean": warp_z, "lammps_z_mean": lmp["z_mean"]})
    print(f"{'N':>7} {'steps':>6} {'warpdem p-steps/s':>18} {'LAMMPS p-steps/s':>17} {'ratio':>6} "
          f"{'z_mean warpdem':>15} {'z_mean LAMMPS':>14}")
    for r in rows:
        print(f"{r['N']:>7} {r['steps']:>6} {r['warpdem_particle_steps_per_s']:>18.3g} "
              f"{r['lammps_particle_steps_per_s']:>17.3g} "
              f"{r['warpdem_particle_steps_per_s'] / r['lammps_particle_steps_per_s']:>6.2f} "
              f"{r['warpdem_z_mean']:>15.6f} {r['lammps_z_mean']:>14.6f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
