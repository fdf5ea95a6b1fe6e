"""The CPU step on two host threads (``warpdem.solver.CPU_MESH_LANE``): the mesh contacts of part
of the slots beside the particle contacts. The results are the same to the bit as on one thread,
and an alarm raised on the second thread stops the run as one raised on the first does."""

import os
import signal
import warnings

import numpy as np
import pytest
import warp as wp

import warpdem as wd
import warpdem.solver as solver_settings
from warpdem.cli import load_scene
from warpdem.lanes import HostLane, host_lane
from warpdem.solver import MeshCandidateRows

from test_mesh import RADIUS, rock, tessellated_square

HERE = os.path.dirname(os.path.abspath(__file__))
STATE = ("positions", "position_residuals", "velocities", "angular_velocities", "forces", "torques",
         "dissipated", "wall_work")
MESH_ROWS = ("mesh_count", "mesh_wall", "mesh_normal", "mesh_spring", "mesh_overlap")


@pytest.fixture(autouse=True)
def lanes_possible(monkeypatch):
    """The CPU's own choices that the lanes need (``WARPDEM_CUDA_CHOICES=1`` takes CUDA's): the mesh
    stage into rows of its own, the row candidates in the mesh kernel."""
    monkeypatch.setitem(solver_settings.MESH_BESIDE_PAIRS, "cpu", True)
    monkeypatch.setitem(solver_settings.ROW_CANDIDATES_FIRST, "cpu", False)


def test_two_host_threads_step_the_trial_transfer_to_the_bit(monkeypatch):
    """The trial transfer (belts, CAD chute, factory) for 0.6 s, from two lanes at 64 slots of
    launch span, against the same scene on one thread: every state array, the mesh contact rows,
    the neighbour and mesh candidate rows (rebuilt on both lanes), the alarms and the energy books
    are equal after each 0.15 s, and the lanes did step and rebuild."""
    monkeypatch.setattr(solver_settings, "CPU_MESH_LANE_MIN_SPAN", 64)
    scene = load_scene(os.path.join(HERE, "..", "scenes", "trial_transfer.py"))
    runs = []
    for lanes in (False, True):
        monkeypatch.setattr(solver_settings, "CPU_MESH_LANE", lanes)
        runs.append(scene.build(device="cpu", feed_rate=400.0, duration_hint=0.6))
    one, two = runs
    assert not one.solver.mesh_lane and two.solver.mesh_lane
    assert one.solver.mesh_apart and two.solver.mesh_apart
    for _ in range(4):
        for sim in runs:
            sim.run(0.15)
        arrays = [{**{name: getattr(sim.state, name).numpy() for name in STATE},
                   **{name: getattr(sim.contacts_history, name).numpy() for name in MESH_ROWS},
                   "alarms": sim.solver.read_alarms(), "rebuilds": sim.solver.search.rebuild_count,
                   "neighbor_count": sim.solver.search.row_counts(),
                   "neighbors": sim.solver.search.neighbors.numpy(),
                   "mesh_candidate_count": sim.solver.mesh_rows.count.numpy(),
                   "mesh_candidates": sim.solver.mesh_rows.faces.numpy()} for sim in runs]
        for name, value in arrays[0].items():
            np.testing.assert_array_equal(value, arrays[1][name], err_msg=name)
    assert "lanes" in two._graphs and "lanes" not in one._graphs
    assert two._graphs["lanes"].rebuild_second is not None and two.solver.search.rebuild_count > 20
    assert int(two.active().sum()) > 150 and int(two.contacts_history.mesh_count.numpy().sum()) > 20
    assert one.energy() == two.energy()


def impact_scene(impact: bool = True):
    """Sphere 0 of a soft rock hitting a tessellated floor at 10 m/s (it sinks beyond the overlap
    limit), spheres 1 to 9 falling from above the floor farther on (slot 0 is in the second lane's share
    of the slots); ``impact`` False: the falling spheres only."""
    soft = wd.Material(density=2500.0, shear_modulus=1e5, poisson_ratio=0.25, restitution=0.5)
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    floor, faces = tessellated_square(8, half=0.1, jitter=0.2, seed=4)
    scene.add_mesh((floor, faces), soft, name="floor")
    if impact:
        scene.add_sphere((0.003, 0.002, 1.05 * RADIUS), RADIUS, soft, velocity=(0.0, 0.0, -10.0))
    for k in range(1, 10):
        scene.add_sphere((-0.09 + 2.5 * RADIUS * k, 0.05, 0.05), RADIUS, soft)
    return scene


def test_candidate_rows_that_overflow_on_the_second_thread_grow_as_on_one(monkeypatch):
    """Spheres falling onto a tessellated floor with candidate rows of 2 triangles: the rebuilds on
    two threads (the second builds these slots' rows, and raises the overflow in alarms of its
    own) widen the rows with the same warning, and the run is the same to the bit as on one
    thread."""
    monkeypatch.setattr(solver_settings, "CPU_MESH_LANE_MIN_SPAN", 0)
    monkeypatch.setattr(MeshCandidateRows, "default_capacity", staticmethod(lambda model, skin: 2))
    pairs_of_lanes = []  # each call's second-lane graph: a step's contacts, or a rebuild
    on_two_lanes = wd.Simulation._on_two_lanes
    monkeypatch.setattr(wd.Simulation, "_on_two_lanes",
                        staticmethod(lambda lane, main, second: (pairs_of_lanes.append(second),
                                                                 on_two_lanes(lane, main, second))))
    runs = []
    for lanes in (False, True):
        monkeypatch.setattr(solver_settings, "CPU_MESH_LANE", lanes)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sim = wd.Simulation(impact_scene(impact=False), device="cpu", neighbor_skin=0.4,
                                expected_impact_speed=1.0)
        assert sim.solver.mesh_lane == lanes and sim.solver.mesh_rows.capacity == 2
        # the second thread builds the rows of slots 0 to 7 of 9
        assert solver_settings.lane_split(solver_settings.CPU_REBUILD_LANE_SHARE, sim.solver.search.span) == 8
        with pytest.warns(UserWarning, match=r"mesh candidate rows grew from 2 to \d+ triangles"):
            sim.run(0.3)
        runs.append(sim)
    one, two = runs
    assert two.solver.mesh_rows.capacity == one.solver.mesh_rows.capacity > 2
    assert len(pairs_of_lanes) > two.step_count + 5, "rebuilds ran on two threads"
    assert int(two.contacts_history.mesh_count.numpy().sum()) > 0, "they landed"
    for name in STATE:
        np.testing.assert_array_equal(getattr(one.state, name).numpy(), getattr(two.state, name).numpy(), err_msg=name)
    np.testing.assert_array_equal(one.solver.mesh_rows.count.numpy(), two.solver.mesh_rows.count.numpy())


@pytest.mark.parametrize("lanes", [False, True])
def test_an_overlap_on_the_second_thread_stops_the_run_and_names_the_particle(lanes, monkeypatch):
    """The overlap alarm of a mesh contact that the second thread evaluates reaches the
    watchdog (the lanes keep alarms of their own, merged when read): the run stops naming
    particle 0, as on one thread."""
    monkeypatch.setattr(solver_settings, "CPU_MESH_LANE", lanes)
    monkeypatch.setattr(solver_settings, "CPU_MESH_LANE_MIN_SPAN", 0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = wd.Simulation(impact_scene(), device="cpu", neighbor_skin=0.4, expected_impact_speed=0.1,
                            overlap_limit=0.2)
    assert sim.solver.mesh_lane == lanes
    assert int(round(solver_settings.CPU_MESH_LANE_SHARE * sim.solver.search.span)) > 0
    with pytest.raises(wd.SimulationUnstableError, match=r"particle 0\b"):
        sim.step(20000)
    if lanes:
        assert "lanes" in sim._graphs


def test_a_replay_that_raises_on_the_worker_raises_in_join():
    """HostLane hands an exception of its replay to the caller's join, and can be used again."""
    lane = HostLane()
    lane.start(object())  # not a graph: capture_launch raises on the worker thread
    with pytest.raises(Exception):
        lane.join()
    with wp.ScopedCapture(device="cpu") as capture:
        wp.zeros(4, dtype=float, device="cpu").fill_(1.0)
    lane.start(capture.graph)
    lane.join()
    with pytest.raises(RuntimeError, match="not joined"):
        lane.start(capture.graph)
        lane.start(capture.graph)
    lane.join()


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_a_forked_process_gets_a_worker_thread_of_its_own():
    """A child forked after the lane's thread started (a process pool) has no copy of that thread:
    host_lane() makes it a new one, whose replays finish."""
    parent = host_lane()
    with wp.ScopedCapture(device="cpu") as capture:
        wp.zeros(4, dtype=float, device="cpu").fill_(1.0)
    pid = os.fork()
    if pid == 0:  # the child: exit 0 only if a replay on its lane finishes (SIGALRM ends a hang)
        code = 1
        signal.alarm(20)
        try:
            lane = host_lane()
            if lane is not parent:
                lane.start(capture.graph)
                lane.join()
                code = 0
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    assert os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0
    assert host_lane() is parent
