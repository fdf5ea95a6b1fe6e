"""Where one mesh-kernel thread's time goes, from the stage clocks of an instrumented copy
(see make_probe_copy.py; run inside the copy with WARPDEM_PROBE=1).

Fills the trial transfer scene for 1 s (bench_mesh_kernel.build, cached in /tmp/mesh_cache),
then launches the mesh kernel three times with only the particle with the most mesh contacts
active, and three times with all active, printing cycles per stage (one thread; or median and
maximum over the threads). DEV=cpu runs it on the CPU (the clocks then read the host's cycle counter).
"""
import os, sys, statistics
import numpy as np
import warp as wp
HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, HERE)
import bench_mesh_kernel as bmk
import warpdem.solver as solver_module

class A: pass
args = A(); args.device = os.environ.get("DEV", "cuda:0"); args.feed_rate = 400.0; args.fill = 1.0; args.cache = os.environ.get("CACHE", "/tmp/mesh_cache")
args.neighbor_skin = float(os.environ["SKIN"]) if "SKIN" in os.environ else None  # None: the scene's default
wp.init()
sim = bmk.build(args)
kernel = sim.solver._mesh_kernel
out = bmk.first_launch_outputs(sim)
saved = sim.model.particle_active.numpy().copy()
one = int(np.argmax(out["mesh_count"]))
names = ["rows in", "walls (collect)", "rows out", "forces", "books", "end"]
def stages(idx):
    c = solver_module.PROBE_CLOCKS.numpy()[idx]
    d = np.diff(c[:, :7], axis=1)
    return d, -c[:, 8], -c[:, 9]
def run_once():
    solver_module.PROBE_CLOCKS.zero_()
    bmk.launch(sim, kernel); wp.synchronize_device(sim.model.device)
for label, mask in (("only particle %d" % one, "one"), ("all active", "all")):
    if mask == "one":
        sim.model.particle_active.zero_()
        wp.copy(sim.model.particle_active, wp.array(saved[one:one + 1], dtype=wp.int32, device=sim.model.device), one, 0, 1)
        idx = np.array([one])
    else:
        sim.model.particle_active.assign(saved); idx = np.nonzero(saved)[0]
    for rep in range(3):
        run_once()
        d, p1, p2 = stages(idx)
        tot = d.sum(axis=1)
        if mask == "one":
            print(f"{label} launch {rep}: total {tot[0]} cycles; " + ", ".join(f"{n} {v}" for n, v in zip(names, d[0])) + f"; pass1 {p1[0]} pass2 {p2[0]}")
        else:
            print(f"{label} launch {rep}: total median {np.median(tot):.0f} max {tot.max()} cycles; per stage median/max: " + ", ".join(f"{n} {np.median(d[:, k]):.0f}/{d[:, k].max()}" for k, n in enumerate(names)) + f"; pass1 {np.median(p1):.0f}/{p1.max()} pass2 {np.median(p2):.0f}/{p2.max()}")
sim.model.particle_active.assign(saved)
