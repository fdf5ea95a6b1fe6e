"""The e = 1 box of tests/test_stability.py (4 rock spheres, R = 10 mm, mu = 0, a 0.1 x 0.1 x 0.2 m
box of planes, gravity) as a standalone Warp kernel, one thread per seed, to measure the energy
error over many seeds at once (warpdem steps one scene at a time: 256 seeds x 1e6 steps would take
hours on a CPU, this takes about 30 s).

It repeats warpdem's step for this scene: velocity Verlet (kick, drift, forces, kick), float32
velocities, float32 positions with Fast2Sum residuals (kernels/integrate.py compensated_drift),
separations with the residuals added, the Hertz force of kernels/normal.py (no damping at e = 1,
no tangential force at mu = 0), energies summed in float64. It is checked against
warpdem.Simulation: seeds 1-8 after 2.5e5 steps and seed 1 after 1e6 steps give the same energy
errors to the printed digits (+1.03e-2 for seed 1). Energy is also booked between contact-free
instants by the kind of event in between (pair, plane, two planes at once, ...).

This is a measuring tool, not the engine: it imports Warp, not warpdem's kernels, so that it stays
an independent check (the choice departs from ``benchmarks/`` using the public API only).

    python benchmarks/elastic_box_reference.py --seeds 256 --steps 1000000 --fraction 0.2
"""
import argparse
import math

import numpy as np
import warp as wp
wp.config.quiet = True
NAMES = {1: "pair", 2: "plane", 3: "pair, plane (apart)", 6: "two planes", 7: "two planes, pair",
         11: "pair on a sphere at a wall", 15: "all"}

def make(comp_pos: bool, v64: bool):
    V = wp.vec3
    VV = wp.vec3d if v64 else wp.vec3

    @wp.func
    def hertz(delta: float, rs: float, es: float) -> float:
        sqrt_rd = wp.sqrt(rs * delta)
        kn = 2.0 * es * sqrt_rd
        return (2.0 / 3.0) * kn * delta

    @wp.func
    def forces(x: wp.array2d(dtype=V), xr: wp.array2d(dtype=V), t: int, f: wp.array2d(dtype=V), r: float, es: float,
               pp: wp.array(dtype=V), pr: wp.array(dtype=V), pn: wp.array(dtype=V)) -> wp.vec3d:
        e = wp.float64(0.0)
        bits = int(0)
        ncontact = int(0)
        for i in range(4):
            fi = V(0.0)
            xi = x[t, i]
            xl = xr[t, i]
            nplanes = int(0)
            for p in range(6):
                n = pn[p]
                gap = wp.dot(xi - pp[p], n) + wp.dot(xl - pr[p], n)
                d = r - gap
                if d > 0.0:
                    F = hertz(d, r, es)
                    fi = fi + n * F
                    e += wp.float64(0.4 * F * d)
                    nplanes += 1
                    ncontact += 1
                    bits = bits | 2
            if nplanes > 1:
                bits = bits | 4
            for j in range(4):
                if j != i:
                    dv = (x[t, j] - xi) + (xr[t, j] - xl)
                    dist = wp.length(dv)
                    d = 2.0 * r - dist
                    if d > 0.0:
                        n = dv / dist
                        F = hertz(d, 0.5 * r, es)
                        fi = fi - n * F
                        if j > i:
                            e += wp.float64(0.4 * F * d)
                            ncontact += 1
                            bits = bits | 1
                            if nplanes > 0:
                                bits = bits | 8
            f[t, i] = fi
        return wp.vec3d(e, wp.float64(bits), wp.float64(ncontact))

    @wp.func
    def drift(x: wp.array2d(dtype=V), xr: wp.array2d(dtype=V), t: int, i: int, disp: V):
        if wp.static(comp_pos):
            xx = x[t, i]
            y = xr[t, i] + disp
            s = xx + y
            xr[t, i] = y - (s - xx)
            x[t, i] = s
        else:
            x[t, i] = x[t, i] + disp

    @wp.kernel
    def run(x: wp.array2d(dtype=V), xr: wp.array2d(dtype=V), v: wp.array2d(dtype=VV), f: wp.array2d(dtype=V), dts: wp.array(dtype=float),
            steps: int, sample: int, r: float, m: float, inv_m: float, es: float, g: V,
            pp: wp.array(dtype=V), pr: wp.array(dtype=V), pn: wp.array(dtype=V), g64: wp.vec3d,
            energies: wp.array2d(dtype=wp.float64), cls_sum: wp.array2d(dtype=wp.float64),
            cls_sq: wp.array2d(dtype=wp.float64), cls_n: wp.array2d(dtype=wp.int32)):
        t = wp.tid()
        dt = dts[t]
        res = forces(x, xr, t, f, r, es, pp, pr, pn)
        e_free = wp.float64(-1.0)
        bits_acc = int(0)
        for s in range(steps):
            for i in range(4):
                a = f[t, i] * inv_m + g
                if wp.static(v64):
                    vi = v[t, i] + wp.float64(0.5) * wp.float64(dt) * wp.vec3d(a)
                    v[t, i] = vi
                    drift(x, xr, t, i, V(wp.float64(dt) * vi))
                else:
                    vi = v[t, i] + (0.5 * dt) * a
                    v[t, i] = vi
                    drift(x, xr, t, i, dt * vi)
            res = forces(x, xr, t, f, r, es, pp, pr, pn)
            for i in range(4):
                a = f[t, i] * inv_m + g
                if wp.static(v64):
                    v[t, i] = v[t, i] + wp.float64(0.5) * wp.float64(dt) * wp.vec3d(a)
                else:
                    v[t, i] = v[t, i] + (0.5 * dt) * a
            bits_acc = bits_acc | int(res[1])
            if (s + 1) % sample == 0 or res[2] == wp.float64(0.0):
                ke = wp.float64(0.0)
                pe = wp.float64(0.0)
                for i in range(4):
                    vd = wp.vec3d(v[t, i])
                    xd = wp.vec3d(x[t, i]) + wp.vec3d(xr[t, i])
                    ke += wp.float64(0.5) * wp.float64(m) * wp.dot(vd, vd)
                    pe -= wp.float64(m) * wp.dot(xd, g64)
                etot = ke + pe + res[0]
                if (s + 1) % sample == 0:
                    energies[t, (s + 1) / sample] = etot
                if res[2] == wp.float64(0.0):
                    if bits_acc != 0 and e_free != wp.float64(-1.0):
                        de = etot - e_free
                        cls_sum[t, bits_acc] += de
                        cls_sq[t, bits_acc] += de * de
                        cls_n[t, bits_acc] += 1
                    e_free = etot
                    bits_acc = 0
    return run

def setup(seeds, fraction, steps=250_000, nsample=40, comp_pos=True, v64=False, gz=-9.81, g_energy=None):
    run = make(comp_pos, v64)
    VV = wp.vec3d if v64 else wp.vec3
    r, rho, G, nu = 0.01, 2500.0, 1e8, 0.25
    E = 2 * G * (1 + nu)
    es = E / (2 * (1 - nu * nu))
    m = float(np.float32(4 / 3 * math.pi * r**3 * rho))
    tr = math.pi * r * math.sqrt(rho / G) / (0.1631 * nu + 0.8766)
    n = len(seeds)
    x0 = np.array([(0.03, 0.03, 0.05), (0.07, 0.03, 0.08), (0.03, 0.07, 0.11), (0.07, 0.07, 0.14)])
    X = np.repeat(x0[None], n, 0).astype(np.float32)
    XR = (np.repeat(x0[None], n, 0) - X.astype(np.float64)).astype(np.float32) if comp_pos else np.zeros_like(X)
    Vv = np.stack([np.random.default_rng(s).normal(0.0, 0.5, (4, 3)) for s in seeds])
    Vv = Vv.astype(np.float64 if v64 else np.float32)
    dts = tr * np.broadcast_to(np.asarray(fraction, dtype=float), (n,))
    lo, hi = np.zeros(3), np.array([0.1, 0.1, 0.2])
    pts, nrm = [], []
    for ax in range(3):
        for side in range(2):
            p = lo.copy() if side == 0 else hi.copy()
            nn = np.zeros(3); nn[ax] = 1.0 if side == 0 else -1.0
            pts.append(p); nrm.append(nn)
    pts = np.array(pts); p32 = pts.astype(np.float32); pres = (pts - p32).astype(np.float32) if comp_pos else np.zeros_like(p32)
    sample = steps // nsample
    gE = gz if g_energy is None else g_energy
    a = dict(x=wp.array(X, dtype=wp.vec3), xr=wp.array(XR, dtype=wp.vec3), v=wp.array(Vv, dtype=VV), f=wp.zeros((n, 4), dtype=wp.vec3),
             energies=wp.zeros((n, nsample + 1), dtype=wp.float64), cs=wp.zeros((n, 16), dtype=wp.float64),
             cq=wp.zeros((n, 16), dtype=wp.float64), cn=wp.zeros((n, 16), dtype=wp.int32))
    wp.launch(run, dim=n, inputs=[a['x'], a['xr'], a['v'], a['f'], wp.array(dts.astype(np.float32), dtype=float), steps, sample, r, m,
                                  float(np.float32(1.0) / np.float32(m)), es, wp.vec3(0.0, 0.0, gz),
                                  wp.array(p32, dtype=wp.vec3), wp.array(pres, dtype=wp.vec3), wp.array(nrm, dtype=wp.vec3),
                                  wp.vec3d(0.0, 0.0, gE), a['energies'], a['cs'], a['cq'], a['cn']], device="cpu")
    en = a['energies'].numpy()
    xd = X.astype(np.float64) + XR
    e0 = 0.5 * m * (Vv.astype(np.float64)**2).sum((-1, -2)) - m * (xd[..., 2] * gE).sum(-1)
    en[:, 0] = e0
    scale = e0 - 4 * m * 9.81 * r
    return dict(energies=en, e0=e0, scale=scale, cls_sum=a['cs'].numpy(), cls_sq=a['cq'].numpy(), cls_n=a['cn'].numpy())

def summary(out, label, classes=True):
    d = (out['energies'][:, -1] - out['e0']) / out['scale']
    print(f"{label}: end drift/scale mean {d.mean():+.3e} +- {d.std()/np.sqrt(len(d)):.1e}  std {d.std():.2e}  frac>0 {np.mean(d>0):.2f}", flush=True)
    if classes:
        cs, cq, cn = out['cls_sum'].sum(0), out['cls_sq'].sum(0), out['cls_n'].sum(0)
        sc = out['scale'].mean()
        for k in range(16):
            if cn[k]:
                mean = cs[k] / cn[k]; sd = np.sqrt(max(cq[k] / cn[k] - mean**2, 0))
                print(f"   class {k:2d} {NAMES.get(k, str(k)):22s} n {cn[k]:8d}  sum/scale per run {cs[k]/sc/len(d):+.3e}  mean/event/scale {mean/sc:+.2e} +- {sd/np.sqrt(cn[k])/sc:.1e}", flush=True)
    return d

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=256)
    parser.add_argument("--steps", type=int, default=250_000)
    parser.add_argument("--fraction", type=float, default=0.2, help="dt / Rayleigh time")
    args = parser.parse_args()
    out = setup(list(range(1, args.seeds + 1)), args.fraction, steps=args.steps)
    d = summary(out, f"{args.seeds} seeds, {args.steps} steps, {args.fraction:g} of Rayleigh")
    print("seeds 1-8:", " ".join(f"{x:+.3e}" for x in d[:8]))
