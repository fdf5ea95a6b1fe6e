"""Mesh candidate rows (kept with the neighbour skin) change no result: runs with a skin equal the
runs that walk the walls' BVHs every step (skin 0) bit for bit; between rebuilds the contact
kernel reads the rows, not the static walls' BVHs."""

import math
import os
import warnings

import numpy as np
import pytest

import warpdem as wd
from warpdem.checkpoint import load_checkpoint, save_checkpoint
from warpdem.cli import load_scene
from warpdem.errors import CapacityError
from warpdem.kernels.alarms import ALARM_MESH_CANDIDATE_OVERFLOW
from warpdem.solver import MeshCandidateRows

from test_mesh import RADIUS, resting_overlap, rock, tessellated_square

HERE = os.path.dirname(os.path.abspath(__file__))
STATE = ("positions", "position_residuals", "velocities", "angular_velocities", "orientations", "forces",
         "torques", "dissipated")
MESH_ROWS = ("mesh_wall", "mesh_normal", "mesh_spring", "mesh_overlap", "mesh_rolling")


def mesh_rows(sim):
    """The mesh contact rows, entries past each row's count zeroed (they are left over)."""
    h = sim.contacts_history
    count = h.mesh_count.numpy()
    out = [count]
    for name in MESH_ROWS:
        value = getattr(h, name).numpy()
        if value.size:
            mask = np.arange(value.shape[1])[None, :] < count[:, None]
            out.append(np.where(mask.reshape(mask.shape + (1,) * (value.ndim - 2)), value, 0))
    return out


def assert_identical(a, b):
    for name in STATE:
        np.testing.assert_array_equal(getattr(a.state, name).numpy(), getattr(b.state, name).numpy(), err_msg=name)
    for got, want in zip(mesh_rows(a), mesh_rows(b)):
        np.testing.assert_array_equal(got, want)


def trial_scene():
    return load_scene(os.path.join(HERE, "..", "scenes", "trial_transfer.py"))


def test_trial_transfer_with_a_skin_equals_the_search_every_step(device):
    """The trial transfer (belts, CAD chute, factory) for 6000 steps, the feed starting late on the
    belt: state and mesh contact rows with a skin of 0.4 R_min and of 1.2 (the scene's on the CPU
    and on CUDA) equal those of skin 0 every 500 steps, and the rows were kept across many steps.
    On CUDA too, whose BVH walk returns a box's triangles in another order than the CPU's (on an
    H100, 1096 triangles came out of the order a smaller box's walk gave them, over 400 boxes per
    trial wall; the kernel sorts a wall's hits by face, so the order does not matter)."""
    scene = trial_scene()
    runs = [scene.build(device=device, feed_rate=400.0, feed_start=0.6, duration_hint=0.5, neighbor_skin=skin)
            for skin in (0.0, 0.4, 1.2)]
    assert runs[0].solver.mesh_rows is None and all(sim.solver.mesh_rows is not None for sim in runs[1:])
    contacts = 0
    for _ in range(12):
        for sim in runs:
            sim.step(500)
        for sim in runs[1:]:
            assert_identical(runs[0], sim)
        contacts = max(contacts, int(runs[1].contacts_history.mesh_count.numpy().sum()))
    assert contacts > 20, "too few mesh contacts to compare"
    assert runs[2].solver.search.rebuild_count < runs[1].solver.search.rebuild_count < runs[1].step_count / 10


def runs_off_and_on(choice: dict, device, scene_name, monkeypatch, *, moving_plate=False):
    """Two runs of a scene, the solver's per-device ``choice`` off then on for ``device``: the
    trial transfer (on ``device``, feed from the start, 0.4 R_min skin), or on the CPU the fast
    impacts on thin walls (``"impacts"``, optionally with a moving plate) or spheres resting on
    mesh floors (``"resting"``)."""
    if scene_name != "trial" and device != "cpu":
        pytest.skip("the scene is built on the CPU")
    kind = "cuda" if device != "cpu" else "cpu"
    runs = []
    for on in (False, True):
        monkeypatch.setitem(choice, kind, on)
        if scene_name == "trial":
            runs.append(trial_scene().build(device=device, feed_rate=400.0, feed_start=0.0, duration_hint=0.5,
                                            neighbor_skin=0.4))
        elif scene_name == "impacts":
            runs.append(impact_scene(20.0, skin=0.5, moving_plate=moving_plate))
        else:
            runs.append(resting_scene())
    return runs


@pytest.mark.parametrize("scene_name", ["trial", "impacts"])
def test_row_candidates_evaluated_first_change_no_contact(device, scene_name, monkeypatch):
    """Each row entry's candidate, and rule 1 over them, computed first, in a launch of its own
    (CUDA's choice, ``ROW_CANDIDATES_FIRST``), against the contact kernel computing them itself:
    state and mesh contact rows bit-identical over 3000 steps (the trial transfer with its
    factory, belts and chute; the fast impacts on thin walls, whose remembered sides and swept
    crossings are in the candidates too), on the CPU and, where present, on CUDA; rule 1 dropped
    some of the evaluated hits (a sphere near a shared edge or vertex touches several triangles)."""
    from warpdem import solver
    runs = runs_off_and_on(solver.ROW_CANDIDATES_FIRST, device, scene_name, monkeypatch)
    assert [sim.solver.mesh_rows.evaluated_first for sim in runs] == [False, True]
    touched = np.zeros(runs[1].model.particle_count, dtype=bool)
    dropped = 0
    every = 250 if scene_name == "trial" else 25  # the impacts are brief
    for _ in range(3000 // every):
        for sim in runs:
            sim.step(every)
        assert_identical(*runs)
        touched |= runs[1].contacts_history.mesh_count.numpy() > 0
        rows = runs[1].solver.mesh_rows
        entries = np.arange(rows.capacity)[None, :] < rows.count.numpy()[:, None]
        hits = np.sum(entries & (rows.candidate_feature.numpy() >= 0), axis=1)
        dropped += int(np.sum(np.where(rows.count.numpy() >= 0, hits - rows.kept_count.numpy(), 0)))
    assert dropped > 0, "rule 1 dropped no evaluated hit: nothing to compare"
    assert touched.sum() >= (20 if scene_name == "trial" else 6), "too few mesh contacts to compare"


@pytest.mark.parametrize("scene_name", ["trial", "impacts", "resting"])
def test_mesh_stage_beside_the_pair_contacts_changes_no_force(device, scene_name, monkeypatch):
    """The mesh stage writing rows of its own, which the second half kick adds
    (``MESH_BESIDE_PAIRS``: on CUDA it then runs on a stream of its own beside the particle
    contacts), against the mesh kernel adding its forces in place: positions, velocities, spins,
    orientations, forces, torques, wall work and mesh contact rows bit-identical over 3000 steps;
    the dissipated energy within 1e-6 (its loss terms are summed in another order). The trial
    transfer (belts, factory); the impacts with a moving plate; spheres that start resting on
    mesh floors (the first evaluation's forces, added without a kick)."""
    from warpdem import solver
    runs = runs_off_and_on(solver.MESH_BESIDE_PAIRS, device, scene_name, monkeypatch, moving_plate=True)
    assert [sim.solver.mesh_apart for sim in runs] == [False, True]
    every = 250 if scene_name == "trial" else 25
    touched = np.zeros(runs[1].model.particle_count, dtype=bool)
    for _ in range(3000 // every):
        for sim in runs:
            sim.step(every)
        for name in STATE + ("wall_work",):
            a, b = (getattr(sim.state, name).numpy() for sim in runs)
            if name == "dissipated":
                np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-12, err_msg=name)
            else:
                np.testing.assert_array_equal(b, a, err_msg=name)
        for got, want in zip(mesh_rows(runs[1]), mesh_rows(runs[0])):
            np.testing.assert_array_equal(got, want)
        touched |= runs[1].contacts_history.mesh_count.numpy() > 0
    assert touched.sum() >= {"trial": 20, "impacts": 6, "resting": 2}[scene_name], "too few mesh contacts"
    assert np.abs(runs[1].state.dissipated.numpy()).sum() > 0.0


def impact_scene(speed, *, skin, capacity=None, moving_plate=False):
    """Spheres thrown at 0.5 ... 20 m/s at a thin jittered tessellated wall, one sphere resting on a
    tessellated floor, one sliding on it into the corner with a side wall (a mesh of its own),
    (optionally) a plate moving at 1 m/s towards another sphere."""
    mat = rock(shear_modulus=1.0e9, restitution=0.5, friction=0.5)
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    vertices, faces = tessellated_square(6, half=0.1, jitter=0.3, seed=2)
    wall = vertices[:, [2, 0, 1]]  # the square in the plane x = 0
    scene.add_mesh((wall, faces), mat, name="thin_wall")
    floor, floor_faces = tessellated_square(8, half=0.1, jitter=0.2, seed=3)
    scene.add_mesh((floor + [0.3, 0.0, -0.1], floor_faces), mat, name="floor")
    side, side_faces = tessellated_square(4, half=0.1, jitter=0.2, seed=5)
    scene.add_mesh((side[:, [2, 0, 1]] + [0.4, 0.0, 0.0], side_faces), mat, name="side")
    if moving_plate:
        plate = np.array([[0.0, -0.05, -0.05], [0.0, 0.05, -0.05], [0.0, 0.05, 0.05], [0.0, -0.05, 0.05]])
        scene.add_mesh((plate + [0.5, 0.0, 0.0], [(0, 1, 2), (0, 2, 3)]), mat, linear_velocity=(1.0, 0.0, 0.0),
                       name="plate")
        scene.add_sphere((0.5 + RADIUS + 0.005, 0.0, 0.0), RADIUS, mat)
    ys = np.linspace(-0.06, 0.06, 4)
    speeds = np.array([0.5, 3.0, 10.0, speed])
    for y, v in zip(ys, speeds):
        scene.add_sphere((-RADIUS - 0.0005 * v, y, 0.02 * y), RADIUS, mat, velocity=(v, 0.0, 0.0))
    scene.add_sphere((0.3, 0.0, -0.1 + RADIUS), RADIUS, mat)
    scene.add_sphere((0.4 - RADIUS - 0.0005, 0.05, -0.1 + RADIUS), RADIUS, mat, velocity=(0.5, 0.0, 0.0))
    return wd.Simulation(scene, device="cpu", neighbor_skin=skin, mesh_candidate_capacity=capacity,
                         expected_impact_speed=speed)


@pytest.mark.parametrize("moving_plate", [False, True])
def test_impacts_on_thin_walls_with_a_skin_equal_the_search_every_step(moving_plate):
    """Fast impacts on a thin wall, a resting sphere, a moving wall (always searched): 3000 steps
    bit-identical to skin 0, every 25 steps."""
    runs = [impact_scene(20.0, skin=s, moving_plate=moving_plate) for s in (0.0, 0.5)]
    assert runs[1].solver.mesh_rows is not None
    touched = np.zeros(runs[0].model.particle_count, dtype=bool)
    corner_contacts = 0
    for _ in range(120):
        for sim in runs:
            sim.step(25)
        assert_identical(*runs)
        touched |= runs[1].contacts_history.mesh_count.numpy() > 0
        corner_contacts = max(corner_contacts, int(runs[1].contacts_history.mesh_count.numpy()[-1]))
    assert touched.sum() >= 6 + moving_plate, "too few mesh contacts to compare"
    assert corner_contacts >= 2, "the corner sphere touches the floor and the side wall at once"
    thrown = slice(1, 5) if moving_plate else slice(0, 4)
    assert np.all(runs[1].velocities()[thrown, 0] < 0.0), "every thrown sphere bounced back"


def test_a_sphere_far_from_its_rows_build_still_bounces_at_20_m_s():
    """A skin of 4 R: a sphere at 20 m/s meets the thin wall more than 1 R from where its rows
    were built, and still meets the wall's triangles (no triangle missed): it rebounds with the
    restitution, on its side, as with skin 0, bit for bit."""
    speed = 20.0
    runs = [impact_scene(speed, skin=s) for s in (0.0, 4.0)]
    sim = runs[1]
    start = sim.solver.search.rebuild_count
    x_max, away = -1.0, 0.0
    for _ in range(300):
        for run in runs:
            run.step(1)
        x_max = max(x_max, float(sim.positions()[3, 0]))
        built_at = sim.solver.search.reference_positions.numpy()[3]
        away = max(away, float(np.linalg.norm(sim.state.positions.numpy()[3] - built_at)))
    travelled = speed * 300 * sim.dt
    assert travelled > 4.0 * RADIUS  # the test needs several rows' worth of travel
    rebuilds = sim.solver.search.rebuild_count - start
    assert rebuilds <= travelled / (2.0 * RADIUS) + 1, "the rows were rebuilt more often than the skin asks"
    assert RADIUS < away <= 2.0 * RADIUS
    assert x_max < 0.0, "the centre never crosses the wall"
    assert sim.velocities()[3, 0] == pytest.approx(-0.5 * speed, rel=0.05)
    assert_identical(*runs)


def test_a_step_that_jumps_a_thin_wall_is_caught_though_the_rows_end_behind_it():
    """One step carries the centre 3 cm, from 1 mm in front of a thin wall to 1.9 R behind it,
    beyond the box of the rows built there: the step's swept box reaches back past the rows, so
    that particle walks the BVH (its centre one step ago is far from the rows' build), finds the
    crossing and is pushed back, as with skin 0, bit for bit."""
    wall = np.array([[0.0, -0.2, -0.2], [0.0, 0.2, -0.2], [0.0, 0.2, 0.2], [0.0, -0.2, 0.2]])
    mat = rock(shear_modulus=1.0e7, restitution=0.5, friction=0.0)

    def build(skin):
        scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
        scene.add_mesh((wall, [(0, 1, 2), (0, 2, 3)]), mat)
        scene.add_sphere((-RADIUS - 0.001, 0.0, 0.0), RADIUS, mat, velocity=(30.0, 0.0, 0.0))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # deliberately far too coarse
            return wd.Simulation(scene, device="cpu", dt=1.0e-3, overlap_limit=1.0, expected_impact_speed=30.0,
                                 neighbor_skin=skin)

    runs = [build(0.0), build(0.4)]
    for sim in runs:  # the solver's own steps: the watchdog would stop an overlap beyond r
        sim.solver.step(sim.state, sim.contacts_history, sim.dt)
    x = float(runs[1].state.positions.numpy()[0, 0])
    assert x > RADIUS + runs[1].solver.search.skin  # behind the wall, out of the rows' reach
    for _ in range(5):
        for sim in runs:
            sim.solver.step(sim.state, sim.contacts_history, sim.dt)
    assert_identical(*runs)
    assert float(runs[1].state.velocities.numpy()[0, 0]) < 0.0


def test_a_row_triangle_outside_the_steps_box_is_left_out():
    """A sphere 1.5 R behind a thin wall whose contact of the last step (made up here) remembers
    the front side: the wall's triangles are in its rows (a 4 R skin) but outside the step's box,
    so the BVH does not return them and the rows' box test must drop them too; else the
    remembered side would push the sphere back through the wall, which skin 0 does not. (A fin
    far off, 0.1 m behind, makes the wall's box reach the sphere's.)"""
    wall = np.array([[0.0, -0.2, -0.2], [0.0, 0.2, -0.2], [0.0, 0.2, 0.2], [0.0, -0.2, 0.2],
                     [0.0, 0.3, 0.0], [0.1, 0.3, 0.0], [0.0, 0.35, 0.05]])
    mat = rock(shear_modulus=1.0e7, restitution=0.5, friction=0.0)

    def build(skin):
        scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
        scene.add_mesh((wall, [(0, 1, 2), (0, 2, 3), (4, 5, 6)]), mat)
        scene.add_sphere((1.5 * RADIUS, 0.0, 0.0), RADIUS, mat)
        sim = wd.Simulation(scene, device="cpu", neighbor_skin=skin, overlap_limit=1.0)
        h = sim.contacts_history
        h.mesh_count.assign(np.array([1], dtype=np.int32))
        h.mesh_wall.assign(np.zeros((1, h.mesh_wall.shape[1]), dtype=np.int32))
        normal = np.zeros((1, h.mesh_normal.shape[1], 3), dtype=np.float32)
        normal[0, 0] = (1.0, 0.0, 0.0)  # from the centre towards the wall: the sphere belongs in front
        h.mesh_normal.assign(normal)
        overlap = np.zeros((1, h.mesh_overlap.shape[1]), dtype=np.float32)
        overlap[0, 0] = 2.5 * RADIUS  # the contact point on the wall's plane
        h.mesh_overlap.assign(overlap)
        return sim

    runs = [build(0.0), build(4.0)]
    assert runs[1].solver.mesh_rows.count.numpy()[0] == 2  # the wall's two triangles
    for sim in runs:
        sim.solver.step(sim.state, sim.contacts_history, sim.dt)
    assert runs[0].contacts_history.mesh_count.numpy()[0] == 0
    assert_identical(*runs)


def test_far_from_origin_wall_with_a_skin_equals_the_search_every_step():
    """A sphere thrown onto a jittered inclined plate 1 km from the origin (it bounces, slides and
    rolls across the triangles): 2500 steps with a 0.4 R_min skin equal those of skin 0 bit for bit."""
    offset = np.array([1000.3, -999.7, 1000.1])
    tilt = math.radians(25.0)
    turn = np.array([[math.cos(tilt), 0.0, math.sin(tilt)], [0.0, 1.0, 0.0], [-math.sin(tilt), 0.0, math.cos(tilt)]])
    vertices, faces = tessellated_square(12, half=0.3, jitter=0.3, seed=3)

    def build(skin):
        material = rock()
        scene = wd.Scene()
        scene.add_mesh((vertices @ turn.T + offset, faces), material)
        scene.add_sphere(offset + (-0.05, 0.01, 0.05), RADIUS, material, velocity=(0.5, 0.2, -0.5))
        return wd.Simulation(scene, device="cpu", neighbor_skin=skin)

    runs = [build(0.0), build(0.4)]
    assert runs[1].solver.mesh_rows is not None
    start = runs[1].positions()
    for _ in range(5):
        for sim in runs:
            sim.step(500)
        assert_identical(*runs)
    assert float(np.abs(runs[1].positions() - start).max()) > 0.02  # it moved along the plate
    assert runs[1].energy().dissipated > 0.0  # contacts happened
    assert 1 < runs[1].solver.search.rebuild_count < runs[1].step_count / 10


def resting_scene(*, skin=0.4):
    """Sphere 0 resting on a static tessellated floor, sphere 1 on a floor sliding at 1 mm/s."""
    mat = rock(shear_modulus=1.0e9, restitution=0.5, friction=0.5)
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    floor, faces = tessellated_square(8, half=0.1, jitter=0.2, seed=4)
    scene.add_mesh((floor, faces), mat, name="floor")
    scene.add_mesh((floor + [0.5, 0.0, 0.0], faces), mat, linear_velocity=(1.0e-3, 0.0, 0.0), name="sliding")
    z = RADIUS - resting_overlap(mat)
    scene.add_sphere((0.003, 0.002, z), RADIUS, mat)
    scene.add_sphere((0.503, 0.002, z), RADIUS, mat)
    return wd.Simulation(scene, device="cpu", neighbor_skin=skin)


def test_between_rebuilds_the_static_walls_come_from_the_rows_alone():
    """Emptying the rows of a run at rest (no rebuild due) takes the static floor from under
    sphere 0, and only from it: the sliding floor is searched every step. An invalidation (as at
    an insertion or a restore) rebuilds the rows, and the floor is back."""
    sim = resting_scene()
    sim.step(200)
    assert list(sim.contacts_history.mesh_count.numpy()) == [1, 1]
    rebuilds = sim.solver.search.rebuild_count
    sim.solver.mesh_rows.count.fill_(0)  # valid, empty rows: stale on purpose
    sim.step(50)
    assert sim.solver.search.rebuild_count == rebuilds, "nothing moved half the skin"
    assert list(sim.contacts_history.mesh_count.numpy()) == [0, 1]
    assert sim.velocities()[0, 2] < -0.5 * 9.81 * 50 * sim.dt, "sphere 0 falls freely"
    sim.solver.search.invalidate()
    sim.step(1)
    assert list(sim.contacts_history.mesh_count.numpy()) == [1, 1]
    assert sim.solver.search.rebuild_count == rebuilds + 1


def falling_scene(*, skin, capacity=None):
    """A sphere falling at 2 m/s onto a floor of triangles the size of its radius (it starts out of
    the skin's reach, so its rows are rebuilt in flight)."""
    mat = rock(shear_modulus=1.0e9, restitution=0.5, friction=0.5)
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    floor, faces = tessellated_square(20, half=0.1, jitter=0.2, seed=4)
    scene.add_mesh((floor, faces), mat)
    scene.add_sphere((0.003, 0.002, 3.0 * RADIUS), RADIUS, mat, velocity=(0.0, 0.0, -2.0))
    return wd.Simulation(scene, device="cpu", neighbor_skin=skin, mesh_candidate_capacity=capacity)


def test_rows_hold_the_triangles_near_each_sphere_ascending_in_face(device):
    """A rebuilt row holds the floor triangles whose box overlaps the sphere's box enlarged by the
    skin and which lie within max(r, skin) + skin of the centre, each once, ascending in face:
    rows of none, a few, and more than ``ROW_BUILD_LOCAL`` triangles (sorted in the thread's own
    memory, then in the global row past it), against numpy's test of every triangle (boxes and
    distances within 1e-6 m of the limit may go either way)."""
    import trimesh

    from warpdem.kernels.mesh import ROW_BUILD_LOCAL

    mat = rock()
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    floor, faces = tessellated_square(40, half=0.1, jitter=0.3, seed=7)  # 3,200 triangles, edges ~5 mm
    scene.add_mesh((floor, faces), mat, origin=(0.01, -0.02, 0.0))
    radii = [0.001, 0.0015, 0.002, 0.003, 0.004, 0.0042, 0.0044, 0.0046, 0.0048, 0.005, 0.006, 0.01]
    for k, r in enumerate(radii):
        scene.add_sphere((-0.08 + 0.014 * k, 0.01 * (k % 3), r + 1e-4), r, mat)
    scene.add_sphere((0.0, 0.0, 0.05), 0.002, mat)  # far above the floor: an empty row
    sim = wd.Simulation(scene, device=device, neighbor_skin=3.0, mesh_candidate_capacity=400)
    sim.step(1)
    rows = sim.solver.mesh_rows
    reference = sim.solver.search.reference_positions.numpy().astype(np.float32)
    walls = sim.model.meshes
    corners = walls.corners.numpy().reshape(-1, 3, 3)
    low, high = corners.min(axis=1), corners.max(axis=1)
    origin = walls.host["origin"][0].astype(np.float32)
    count, table = rows.count.numpy(), rows.faces.numpy()
    seen, boxed = [], 0
    for i, r in enumerate(radii + [0.002]):
        centre = reference[i] - origin
        reach = np.float32(r) + np.float32(rows.skin)
        row = table[i, :count[i]]
        assert np.all(np.diff(row) > 0), f"row {i} ascends in face: {row}"

        triangles = corners.astype(np.float64)
        distance = np.linalg.norm(trimesh.triangles.closest_point(triangles, np.repeat(
            centre.astype(np.float64)[None], len(triangles), axis=0)) - centre, axis=1)
        within = max(r, rows.skin) + rows.skin

        def near(pad):
            box = np.all((low <= centre + reach + pad) & (high >= centre - reach - pad), axis=1)
            return set(np.flatnonzero(box & (distance <= within + pad)))

        assert near(-1e-6) <= set(row) <= near(1e-6), f"row {i}"
        boxed += int(np.count_nonzero(np.all((low <= centre + reach) & (high >= centre - reach), axis=1)))
        seen.append(count[i])
    assert sum(seen) < 0.8 * boxed, (sum(seen), boxed)  # the distance leaves out the box's far triangles
    assert seen[-1] == 0 and min(seen[:-1]) > 0
    assert min(seen[:-1]) < ROW_BUILD_LOCAL < max(seen) and ROW_BUILD_LOCAL in seen, seen  # a full head too


def test_candidate_row_overflow_names_the_setting():
    """A row too small for the triangles near a sphere stops the run with a CapacityError naming
    mesh_candidate_capacity and the count needed."""
    sim = falling_scene(skin=0.5, capacity=2)
    with pytest.raises(CapacityError, match=r"had \d+ mesh triangles within.*mesh_candidate_capacity >= \d+"):
        sim.step(1500)


def test_rows_left_at_their_default_grow_where_they_overflow(monkeypatch):
    """Rows sized by default (here 2 triangles) widen where a particle needs more, with a warning
    naming the size to pass, and the run equals one with rows wide enough from the start (the
    particle's walls were searched meanwhile); a size that was set still raises (test above)."""
    monkeypatch.setattr(MeshCandidateRows, "default_capacity", staticmethod(lambda model, skin: 2))
    grown = falling_scene(skin=0.5)
    assert grown.solver.mesh_rows.capacity == 2
    with pytest.warns(UserWarning, match=r"mesh candidate rows grew from 2 to (\d+) triangles: a particle had "
                                         r"\d+ .*mesh_candidate_capacity=\d+"):
        grown.step(1500)
    assert grown.solver.mesh_rows.capacity > 2
    wide = falling_scene(skin=0.5, capacity=grown.solver.mesh_rows.capacity)
    wide.step(1500)
    assert wide.contacts_history.mesh_count.numpy()[0] > 0 or wide.velocities()[0, 2] > 0.0, "it landed"
    assert_identical(grown, wide)


def test_overflowing_rows_miss_no_triangle():
    """Until the error is raised (the watchdog's check), a particle whose row overflowed walks the
    BVHs: the steps equal the search every step."""
    runs = [falling_scene(skin=s, capacity=c) for s, c in ((0.0, None), (0.5, 2))]
    for _ in range(1500):
        for sim in runs:
            sim.solver.step(sim.state, sim.contacts_history, sim.dt)
    assert runs[1].solver.read_alarms()[ALARM_MESH_CANDIDATE_OVERFLOW] > 2
    assert runs[1].contacts_history.mesh_count.numpy()[0] > 0 or runs[1].velocities()[0, 2] > 0.0, "it landed"
    assert_identical(*runs)


def test_restart_with_a_skin_reproduces_the_uninterrupted_run(tmp_path):
    """Checkpoint mid-impact; a simulation loaded from it ends equal to the uninterrupted run: the
    load rebuilds the mesh rows (checkpoints do not hold them), whatever they held before."""
    reference = impact_scene(20.0, skin=0.5)
    reference.step(400)
    path = save_checkpoint(reference, tmp_path / "ckpt.h5")
    reference.step(1200)
    restarted = impact_scene(20.0, skin=0.5)
    restarted.step(100)
    restarted.solver.mesh_rows.count.fill_(0)  # rows that are no use at the checkpoint's positions
    load_checkpoint(restarted, path)
    restarted.step(1200)
    assert_identical(restarted, reference)


def test_a_checkpoint_holding_mesh_vertices_and_vertex_numbers_restarts_the_same(tmp_path):
    """Checkpoints written before the walls' triangles were held as corners (``meshes.points``,
    vertices, and ``meshes.indices``, three vertex numbers a face) still restart, bit for bit."""
    import h5py

    reference = impact_scene(20.0, skin=0.5)
    reference.step(400)
    path = save_checkpoint(reference, tmp_path / "ckpt.h5")
    reference.step(800)
    walls = reference.model.meshes
    with h5py.File(path, "r+") as f:
        group = f["model"]
        corners = group["meshes.corners"][()]
        assert corners.shape == (walls.face_wall.shape[0] * 3, 3)
        del group["meshes.corners"], group["meshes.face_wall"]
        # the older layout: each wall's vertices once, faces as global vertex numbers
        points, indices, base = [], [], 0
        for mesh in walls.meshes:
            points.append(mesh.points.numpy())
            indices.append(mesh.indices.numpy() + base)
            base += mesh.points.shape[0]
        group["meshes.points"] = np.concatenate(points)
        group["meshes.indices"] = np.concatenate(indices).astype(np.int32)
        np.testing.assert_array_equal(group["meshes.points"][()][group["meshes.indices"][()]], corners)
    restarted = impact_scene(20.0, skin=0.5)
    load_checkpoint(restarted, path)
    np.testing.assert_array_equal(restarted.model.meshes.face_wall.numpy(), walls.face_wall.numpy())
    restarted.step(800)
    assert_identical(restarted, reference)


def test_a_skin_too_small_for_the_walls_extent_searches_them_every_step():
    """Below 1e-5 of the walls' extent a skin keeps no mesh rows (float32 rounding would eat their
    margin): the walls are searched every step, with the same results; setting the rows' capacity
    then is refused."""
    runs = [impact_scene(20.0, skin=s) for s in (0.0, 1.0e-5)]
    assert runs[1].solver.search.skin > 0.0 and runs[1].solver.mesh_rows is None
    for sim in runs:
        sim.step(500)
    assert_identical(*runs)
    with pytest.raises(ValueError, match="mesh_candidate_capacity applies only.*below the .* R_min"):
        impact_scene(20.0, skin=1.0e-5, capacity=64)


def test_mesh_row_settings_are_checked():
    with pytest.raises(ValueError, match="mesh_candidate_capacity"):
        impact_scene(20.0, skin=0.5, capacity=0)
    with pytest.raises(ValueError, match="mesh_candidate_capacity must be in 1 ... 4096"):
        impact_scene(20.0, skin=0.5, capacity=5000)
    with pytest.raises(ValueError, match="mesh_candidate_capacity applies.*neighbor_skin 0"):
        impact_scene(20.0, skin=0.0, capacity=64)
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    scene.add_sphere((0.0, 0.0, 0.0), RADIUS, rock())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ValueError, match="mesh_candidate_capacity applies.*no mesh walls"):
            wd.Simulation(scene, device="cpu", neighbor_skin=0.5, mesh_candidate_capacity=64)
    assert impact_scene(20.0, skin=0.5).solver.mesh_rows.capacity >= 48
