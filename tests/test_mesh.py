"""Mesh walls against closed forms: tessellated planes and cylinders, edges and vertices, thin walls,
moving walls, file import and bad meshes."""

import math

import numpy as np
import pytest
import trimesh

import warpdem as wd

RADIUS = 0.01  # [m]
DENSITY = 2500.0  # [kg/m^3]
G = 9.81  # [m/s^2]


def rock(shear_modulus=1.0e7, restitution=0.5, friction=0.5):
    return wd.Material(density=DENSITY, shear_modulus=shear_modulus, poisson_ratio=0.25, restitution=restitution,
                       static_friction=friction)


def hertz_wall_force(material, overlap, radius=RADIUS):
    """4/3 E* sqrt(R) delta^(3/2) of a sphere on a wall of the same material [N]."""
    e_star = 1.0 / (2.0 * (1.0 - material.poisson_ratio**2) / material.youngs_modulus)
    return 4.0 / 3.0 * e_star * math.sqrt(radius) * np.maximum(overlap, 0.0) ** 1.5


def sphere_mass(radius=RADIUS):
    return DENSITY * 4.0 / 3.0 * math.pi * radius**3


def resting_overlap(material, radius=RADIUS):
    """delta with 4/3 E* sqrt(R) delta^(3/2) = m g."""
    e_star = 1.0 / (2.0 * (1.0 - material.poisson_ratio**2) / material.youngs_modulus)
    return (sphere_mass(radius) * G / (4.0 / 3.0 * e_star * math.sqrt(radius))) ** (2.0 / 3.0)


def tessellated_square(cells, half=0.2, jitter=0.0, seed=0):
    """A flat square z = 0 of cells x cells quads split into triangles, interior vertices moved in-plane."""
    xs = np.linspace(-half, half, cells + 1)
    x, y = np.meshgrid(xs, xs, indexing="ij")
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    if jitter:
        rng = np.random.default_rng(seed)
        interior = (np.abs(vertices[:, 0]) < half) & (np.abs(vertices[:, 1]) < half)
        vertices[interior, :2] += rng.uniform(-jitter, jitter, (interior.sum(), 2)) * (2 * half / cells)
    faces = []
    for i in range(cells):
        for j in range(cells):
            a = i * (cells + 1) + j
            b, c, d = a + 1, a + cells + 1, a + cells + 2
            faces += [(a, c, b), (b, c, d)] if (i + j) % 2 else [(a, c, d), (a, d, b)]
    return vertices, np.array(faces)


def apart(points, spacing):
    """Index batches of ``points`` whose members are at least ``spacing`` apart (greedy)."""
    left = list(range(len(points)))
    batches = []
    while left:
        batch, rest = [], []
        for k in left:
            if all(np.linalg.norm(points[k] - points[b]) >= spacing for b in batch):
                batch.append(k)
            else:
                rest.append(k)
        batches.append(np.array(batch))
        left = rest
    return batches


def mesh_contacts(sim):
    c = sim.contacts()
    keep = c.kind == "mesh"
    return c.first[keep], np.linalg.norm(c.normal_force[keep], axis=1), c.normal_force[keep]


def test_tessellated_plane_force_equals_analytic_plane(device):
    """Spheres above faces, edges and vertices of an irregular triangulation feel the plane's force."""
    mat = rock()
    vertices, faces = tessellated_square(10, jitter=0.3)
    # centres on a lattice that hits vertices, edges and faces, plus every vertex exactly
    lattice = np.linspace(-0.17, 0.17, 9)
    xy = np.array([(a, b) for a in lattice for b in lattice])
    inner = vertices[(np.abs(vertices[:, 0]) < 0.19) & (np.abs(vertices[:, 1]) < 0.19), :2]
    forces = {}
    for label, points in (("lattice", xy), ("vertices", inner)):
        overlap = resting_overlap(mat)
        for wall in ("mesh", "plane"):
            scene = wd.Scene()
            if wall == "mesh":
                scene.add_mesh((vertices, faces), mat)
            else:
                scene.add_plane((0, 0, 0), (0, 0, 1), mat)
            centers = np.column_stack([points, np.full(len(points), RADIUS - overlap)])
            result = np.zeros((len(points), 3))
            for batch in apart(centers[:, :2], 2.2 * RADIUS):
                s = wd.Scene()
                s._meshes, s._planes, s._materials = scene._meshes, scene._planes, scene._materials
                s.add_spheres(centers[batch], RADIUS, mat)
                result[batch] = wd.Simulation(s, device=device).state.forces.numpy()
            forces[label, wall] = result
        mesh, plane = forces[label, "mesh"], forces[label, "plane"]
        expected = hertz_wall_force(mat, overlap)
        np.testing.assert_allclose(plane[:, 2], expected, rtol=1e-4)
        np.testing.assert_allclose(mesh[:, 2], plane[:, 2], rtol=1e-2 * 0.1)  # 0.1 %, well inside 1 %
        assert np.abs(mesh[:, :2]).max() < 1e-4 * expected


def test_one_contact_and_exact_distance_sweeping_across_edges_and_vertices(device):
    """A line of spheres crossing edges and vertices of a triangulated floor: one contact each, whose
    force matches the analytic plane to 0.1 %; on a faceted cylinder (convex and concave) the force
    matches the distance to the faceted surface."""
    mat = rock()
    overlap = resting_overlap(mat)
    vertices, faces = tessellated_square(8)
    t = np.linspace(-0.15, 0.15, 61)  # the diagonal through vertices, and a line along edges
    lines = [np.column_stack([t, t]), np.column_stack([t, np.full_like(t, 0.05)])]
    for points in lines:
        scene = wd.Scene()
        scene.add_mesh((vertices, faces), mat)
        centers = np.column_stack([points, np.full(len(points), RADIUS - overlap)])
        sims = []
        for batch in apart(centers, 2.2 * RADIUS):
            subset = centers[batch]
            s = wd.Scene()
            s.add_mesh((vertices, faces), mat)
            s.add_spheres(subset, RADIUS, mat)
            sims.append(wd.Simulation(s, device=device))
        for sim in sims:
            first, magnitude, _ = mesh_contacts(sim)
            assert np.array_equal(np.sort(first), np.arange(sim.model.particle_count)), "one contact per sphere"
            np.testing.assert_allclose(magnitude, hertz_wall_force(mat, overlap), rtol=1e-3)

    # faceted cylinder of radius 0.2 m (axis y), 72 facets: outside (convex) and inside (concave)
    cylinder_radius = 0.2
    n_facets = 72
    angle = np.linspace(0.0, 2 * math.pi, n_facets + 1)[:-1]
    ring = np.column_stack([cylinder_radius * np.cos(angle), cylinder_radius * np.sin(angle)])
    ys = np.array([-0.05, 0.0, 0.05])
    verts = np.array([(x, y, z) for y in ys for (x, z) in ring])
    tri = []
    for j in range(len(ys) - 1):
        for k in range(n_facets):
            a, b = j * n_facets + k, j * n_facets + (k + 1) % n_facets
            c, d = a + n_facets, b + n_facets
            tri += [(a, b, c), (b, d, c)]
    tri = np.array(tri)
    phis = np.linspace(math.radians(60), math.radians(75), 31)  # across two facet edges
    for side in (+1, -1):
        # facet sagitta R (1 - cos 2.5 deg) = 0.19 mm: a deeper overlap keeps every sphere touching
        centre_distance = cylinder_radius + side * (RADIUS - 4.0e-4)
        centers = np.column_stack([centre_distance * np.cos(phis), np.zeros_like(phis), centre_distance * np.sin(phis)])
        # exact distance of each centre to the faceted polygon (2D segments)
        dist = np.full(len(phis), np.inf)
        for k in range(n_facets):
            a, b = ring[k], ring[(k + 1) % n_facets]
            p = centers[:, [0, 2]]
            u = np.clip(((p - a) @ (b - a)) / ((b - a) @ (b - a)), 0.0, 1.0)
            dist = np.minimum(dist, np.linalg.norm(p - (a + u[:, None] * (b - a)), axis=1))
        expected = hertz_wall_force(mat, RADIUS - dist)
        for batch in apart(centers, 2.2 * RADIUS):
            s = wd.Scene()
            s.add_mesh((verts, tri), mat)
            s.add_spheres(centers[batch], RADIUS, mat)
            sim = wd.Simulation(s, device=device)
            first, magnitude, _ = mesh_contacts(sim)
            assert len(first) == len(batch), f"side {side}: one contact per sphere"
            np.testing.assert_allclose(magnitude[np.argsort(first)], expected[batch], rtol=2e-3)


def test_rolling_across_edges_and_vertices_has_no_force_spike(device):
    """A sphere rolling diagonally across a finely triangulated floor: |F_z - m g| < 5 % of m g
    once settled, as on the analytic plane."""
    mat = rock()
    vertices, faces = tessellated_square(40, half=0.2, jitter=0.25)  # 1 cm cells: 2 per diameter
    speed = 1.0
    v = np.array([speed, speed * 0.7, 0.0])
    w = np.cross([0.0, 0.0, 1.0], v) / RADIUS  # rolling without slip
    peaks = {}
    for wall in ("mesh", "plane"):
        scene = wd.Scene()
        if wall == "mesh":
            scene.add_mesh((vertices, faces), mat)
        else:
            scene.add_plane((0, 0, 0), (0, 0, 1), mat)
        scene.add_sphere((-0.1, -0.07, RADIUS - resting_overlap(mat)), RADIUS, mat, velocity=v, angular_velocity=w)
        sim = wd.Simulation(scene, device=device)
        fz = []
        for _ in range(1500):
            sim.step(1)
            fz.append(float(sim.state.forces.numpy()[0, 2]))
        weight = sphere_mass() * G
        x = sim.positions()[0]
        assert x[0] > 0.03, "the sphere rolled across many triangles"
        peaks[wall] = np.abs(np.array(fz) - weight).max() / weight
    print(f"rolling: largest |F_z - m g| / m g: mesh {100 * peaks['mesh']:.3f} %, plane {100 * peaks['plane']:.3f} %")
    assert peaks["plane"] < 0.05
    assert peaks["mesh"] < 0.05, f"force spike {100 * peaks['mesh']:.2f} % of m g"
    assert peaks["mesh"] < peaks["plane"] + 0.01


@pytest.mark.parametrize("speed", [10.0, 30.0])
def test_thin_wall_bounces_back(device, speed):
    """A sphere thrown at a zero-thickness wall of two triangles rebounds with the pair's restitution
    and never reaches the wall's plane."""
    mat = rock(shear_modulus=1.0e9, restitution=0.5, friction=0.0)
    wall = np.array([[0.0, -0.1, -0.1], [0.0, 0.1, -0.1], [0.0, 0.1, 0.1], [0.0, -0.1, 0.1]])
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    scene.add_mesh((wall, [(0, 1, 2), (0, 2, 3)]), mat)
    scene.add_sphere((-RADIUS - 0.002, 0.013, 0.0), RADIUS, mat, velocity=(speed, 0.0, 0.0))
    sim = wd.Simulation(scene, device=device)
    x_max = -1.0
    for _ in range(40):
        sim.step(5)
        x_max = max(x_max, sim.positions()[0, 0])
    v = sim.velocities()[0]
    assert x_max < 0.0, "the centre never crosses the wall"
    assert v[0] == pytest.approx(-0.5 * speed, rel=0.03)


def test_deep_impact_and_one_step_crossing_still_bounce_back(device):
    """Sidedness: the wall pushes a particle back to the side it came from even when the impact is
    deep enough to carry the centre through the plane, or one step jumps it across."""
    wall = np.array([[0.0, -0.2, -0.2], [0.0, 0.2, -0.2], [0.0, 0.2, 0.2], [0.0, -0.2, 0.2]])
    faces = [(0, 1, 2), (0, 2, 3)]
    # (a) so soft that the Hertz overlap at 10 m/s exceeds the radius
    soft = rock(shear_modulus=3.0e5, restitution=0.9, friction=0.0)
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    scene.add_mesh((wall, faces), soft)
    scene.add_sphere((-RADIUS - 0.001, 0.0, 0.0), RADIUS, soft, velocity=(10.0, 0.0, 0.0))
    with pytest.warns(UserWarning, match="steps per contact"):  # deliberately coarse
        sim = wd.Simulation(scene, device=device, overlap_limit=1.0, expected_impact_speed=10.0)
    x_max = -1.0
    for _ in range(400):  # the solver's own step: the watchdog would stop an overlap beyond r
        sim.solver.step(sim.state, sim.contacts_history, sim.dt)
        x_max = max(x_max, float(sim.state.positions.numpy()[0, 0]))
    assert x_max > 0.0, "the centre went through the wall's plane (the test needs a deep impact)"
    assert sim.state.positions.numpy()[0, 0] < -RADIUS and sim.state.velocities.numpy()[0, 0] < -5.0

    # (b) one step carries the centre from in front of the wall to behind it
    mat = rock(shear_modulus=1.0e7, restitution=0.5, friction=0.0)
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    scene.add_mesh((wall, faces), mat)
    scene.add_sphere((-0.0125, 0.0, 0.0), RADIUS, mat, velocity=(20.0, 0.0, 0.0))
    with pytest.warns(UserWarning, match="Rayleigh"):  # deliberately far too coarse
        sim = wd.Simulation(scene, device=device, dt=1.0e-3, overlap_limit=1.0, expected_impact_speed=20.0)
    sim.solver.step(sim.state, sim.contacts_history, sim.dt)
    assert float(sim.state.positions.numpy()[0, 0]) > 0.0  # 2 cm in one step: behind the wall
    for _ in range(5):
        sim.solver.step(sim.state, sim.contacts_history, sim.dt)
    assert float(sim.state.velocities.numpy()[0, 0]) < 0.0
    assert float(sim.state.positions.numpy()[0, 0]) < 0.0


def test_deep_impact_through_a_hairline_seam_still_bounces_back(device):
    """The CPU twin of the CUDA failure of the deep-impact test: there the sphere moves along the
    diagonal the square's two triangles share, and fused multiply-adds made the point on that edge
    fall outside both triangles, so no triangle pushed the centre back once it had crossed the
    plane. Here the two triangles are pulled apart by a seam far narrower than float32 noise at
    this scale matters to the contact (1e-6 R), so the centre's foot lies outside both on every
    device; the inside test's slack (a fraction of R) keeps the push-back."""
    seam = 1.0e-6 * RADIUS
    lower = np.array([[0.0, -0.2, -0.2], [0.0, 0.2, -0.2], [0.0, 0.2, 0.2]]) + [0.0, seam, -seam]
    upper = np.array([[0.0, -0.2, -0.2], [0.0, 0.2, 0.2], [0.0, -0.2, 0.2]]) + [0.0, -seam, seam]
    wall = np.concatenate([lower, upper])
    soft = rock(shear_modulus=3.0e5, restitution=0.9, friction=0.0)
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    scene.add_mesh((wall, [(0, 1, 2), (3, 4, 5)]), soft)
    scene.add_sphere((-RADIUS - 0.001, 0.0, 0.0), RADIUS, soft, velocity=(10.0, 0.0, 0.0))
    with pytest.warns(UserWarning, match="steps per contact"):  # deliberately coarse
        sim = wd.Simulation(scene, device=device, overlap_limit=1.0, expected_impact_speed=10.0)
    x_max = -1.0
    for _ in range(400):
        sim.solver.step(sim.state, sim.contacts_history, sim.dt)
        x_max = max(x_max, float(sim.state.positions.numpy()[0, 0]))
    assert x_max > 0.0, "the centre went through the wall's plane (the test needs a deep impact)"
    assert sim.state.positions.numpy()[0, 0] < -RADIUS and sim.state.velocities.numpy()[0, 0] < -5.0


def test_fast_moving_thin_plate_hits_a_resting_sphere(device):
    """A zero-thickness plate at 20 m/s strikes a sphere at rest: in the plate's frame an impact at
    20 m/s with restitution e, so the sphere leaves at (1 + e) 20 m/s, ahead of the plate."""
    mat = rock(shear_modulus=1.0e9, restitution=0.5, friction=0.0)
    plate = np.array([[0.0, -0.1, -0.1], [0.0, 0.1, -0.1], [0.0, 0.1, 0.1], [0.0, -0.1, 0.1]]) - [0.03, 0.0, 0.0]
    speed = 20.0
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    scene.add_mesh((plate, [(0, 1, 2), (0, 2, 3)]), mat, linear_velocity=(speed, 0.0, 0.0))
    scene.add_sphere((0.0, 0.004, 0.0), RADIUS, mat)
    sim = wd.Simulation(scene, device=device, expected_impact_speed=speed)
    lead = []
    for _ in range(60):
        sim.step(5)
        lead.append(sim.positions()[0, 0] - (-0.03 + speed * sim.time))
    assert min(lead) > 0.0, "the sphere stays ahead of the plate"
    assert sim.velocities()[0, 0] == pytest.approx(1.5 * speed, rel=0.03)


def test_moving_walls_translation_and_rotation(device):
    """A floor rising at u lifts a resting sphere at u; a wall rotating about z sits at angle omega t."""
    mat = rock()
    vertices, faces = tessellated_square(4, half=0.1)
    u = 0.2
    scene = wd.Scene()
    scene.add_mesh((vertices, faces), mat, linear_velocity=(0.0, 0.0, u))
    scene.add_sphere((0.01, 0.02, RADIUS - resting_overlap(mat)), RADIUS, mat)
    sim = wd.Simulation(scene, device=device)
    sim.run(0.1)
    z_floor = u * sim.time
    assert sim.velocities()[0, 2] == pytest.approx(u, rel=0.02)
    assert sim.positions()[0, 2] - z_floor == pytest.approx(RADIUS - resting_overlap(mat), abs=0.2 * resting_overlap(mat))

    # a vertical wall x = 0.1 rotating about the z axis at omega: after time t its normal is at omega t
    omega = 2.0
    wall = np.array([[0.1, -0.05, -0.05], [0.1, 0.05, -0.05], [0.1, 0.05, 0.05], [0.1, -0.05, 0.05]])
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    scene.add_mesh((wall, [(0, 1, 2), (0, 2, 3)]), mat, angular_velocity=(0.0, 0.0, omega))
    scene.add_sphere((0.0, 0.0, 0.0), RADIUS, mat)  # at the axis: never touched
    sim = wd.Simulation(scene, device=device)
    sim.run(0.3)
    angle = omega * sim.time
    radial = np.array([math.cos(angle), math.sin(angle), 0.0])
    overlap = 1.0e-4
    sim.state.positions.assign(np.array([(0.1 - RADIUS + overlap) * radial], dtype=np.float32))
    first, magnitude, force = mesh_contacts(sim)
    assert len(first) == 1
    np.testing.assert_allclose(force[0] / magnitude[0], -radial, atol=1e-3)
    assert magnitude[0] == pytest.approx(float(hertz_wall_force(mat, overlap)), rel=0.02)


@pytest.mark.parametrize("extension", ["stl", "obj", "ply"])
def test_mesh_files_load_with_unit_scale(device, tmp_path, extension):
    """A floor exported by trimesh in millimetres loads at scale 0.001 and carries a sphere like a plane."""
    mat = rock()
    vertices, faces = tessellated_square(3, half=0.1)
    path = tmp_path / f"floor.{extension}"
    trimesh.Trimesh(vertices * 1000.0, faces, process=False).export(path)
    scene = wd.Scene()
    surface = scene.add_mesh(path, mat, scale=0.001, name="floor")
    assert surface.name == "floor" and surface.triangle_count == len(faces)
    np.testing.assert_allclose(surface.upper[:2], [0.1, 0.1], rtol=1e-6)
    overlap = resting_overlap(mat)
    scene.add_sphere((0.01, 0.0, RADIUS - overlap), RADIUS, mat)
    sim = wd.Simulation(scene, device=device)
    assert sim.state.forces.numpy()[0, 2] == pytest.approx(float(hertz_wall_force(mat, overlap)), rel=1e-3)


def test_open_mesh_is_accepted_and_bad_meshes_are_rejected(tmp_path):
    mat = rock()
    scene = wd.Scene()
    # a single open triangle is a valid wall
    scene.add_mesh(([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]]), mat)
    with pytest.raises(ValueError, match="does not exist"):
        scene.add_mesh(tmp_path / "missing.stl", mat)
    with pytest.raises(ValueError, match="empty"):
        scene.add_mesh((np.zeros((0, 3)), np.zeros((0, 3), dtype=int)), mat)
    with pytest.raises(ValueError, match=r"vertices\[1\] is not finite"):
        scene.add_mesh(([[0, 0, 0], [np.nan, 0, 0], [0, 1, 0]], [[0, 1, 2]]), mat)
    with pytest.raises(ValueError, match="faces must index vertices"):
        scene.add_mesh(([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 3]]), mat)
    with pytest.raises(ValueError, match="zero area"):
        scene.add_mesh(([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]]), mat)
    with pytest.raises(ValueError, match="scale"):
        scene.add_mesh(([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]]), mat, scale=-1.0)
    empty = tmp_path / "empty.stl"
    empty.write_text("solid empty\nendsolid empty\n")
    with pytest.raises(ValueError, match="no triangles|cannot read"):
        scene.add_mesh(empty, mat)
    nan_file = tmp_path / "nan.obj"
    nan_file.write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(ValueError, match="not finite|cannot read"):
        scene.add_mesh(nan_file, mat)
    with pytest.raises(ValueError, match="already exists"):
        scene.add_mesh(([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]]), mat, name="mesh0")


def test_corner_of_one_mesh_gives_one_contact_per_face_and_large_meshes_work(device):
    """A sphere pressed into a 90-degree corner of a single mesh feels both walls as analytic planes
    would; a floor of 51,200 triangles carries 5 mm spheres like a plane (BVH query, the particle
    grid does not see the mesh)."""
    mat = rock()
    # floor z = 0 and wall x = 0 of one mesh, each split into many triangles
    floor_v, floor_f = tessellated_square(6, half=0.1)
    wall_v = floor_v[:, [2, 0, 1]] + np.array([0.0, 0.0, 0.1])  # the plane x = 0, z in [0, 0.2]
    vertices = np.concatenate([floor_v, wall_v])
    faces = np.concatenate([floor_f, floor_f + len(floor_v)])
    overlaps = (3.0e-5, 5.0e-5)
    scene = wd.Scene(gravity=(0.0, 0.0, 0.0))
    scene.add_mesh((vertices, faces), mat)
    scene.add_sphere((RADIUS - overlaps[0], 0.013, RADIUS - overlaps[1]), RADIUS, mat)
    sim = wd.Simulation(scene, device=device)
    force = sim.state.forces.numpy()[0].astype(np.float64)
    expected = [hertz_wall_force(mat, overlaps[0]), 0.0, hertz_wall_force(mat, overlaps[1])]
    np.testing.assert_allclose(force, expected, rtol=1e-3, atol=1e-6 * max(expected))
    assert len(mesh_contacts(sim)[0]) == 2

    small = 0.005
    vertices, faces = tessellated_square(160, half=0.8)
    assert len(faces) == 51200
    scene = wd.Scene()
    scene.add_mesh((vertices, faces), mat)
    overlap = resting_overlap(mat, small)
    xy = np.array([(-0.51, 0.3), (0.0, 0.0), (0.2537, -0.7)])
    scene.add_spheres(np.column_stack([xy, np.full(3, small - overlap)]), small, mat)
    sim = wd.Simulation(scene, device=device)
    np.testing.assert_allclose(sim.state.forces.numpy()[:, 2], hertz_wall_force(mat, overlap, small), rtol=1e-3)
    sim.run(0.01)
    assert np.abs(sim.velocities()).max() < 1e-3


@pytest.mark.parametrize("moving", [False, True], ids=["fixed", "translating"])
def test_mesh_wall_far_from_origin_matches_the_wall_at_origin(device, moving):
    """A sphere thrown onto a jittered, inclined mesh plate (it bounces, slides and rolls across
    its triangles) at the world's origin and 1 km away on every axis (offsets not representable in
    float32), with the plate fixed or translating at 0.3 m/s. Over 2500 steps the trajectories
    agree within 5e-4 R (measured 0.8e-4 R on the CPU: round-off of the relative coordinates,
    which differs in the last bit between the two, grows slowly as the sphere rolls across the
    jittered triangles: a plate moved by 1e-9 m at the origin strays 2e-5 R). Before walls got their own frame
    with a float32 residual, the vertices at 1 km were rounded to the float32 spacing there
    (6e-5 m = 6e-3 R): the sphere then strayed 2e-3 to 0.1 R."""
    offset = np.array([1000.3, -999.7, 1000.1])
    tilt = math.radians(25.0)
    turn = np.array([[math.cos(tilt), 0.0, math.sin(tilt)], [0.0, 1.0, 0.0], [-math.sin(tilt), 0.0, math.cos(tilt)]])
    vertices, faces = tessellated_square(12, half=0.3, jitter=0.3, seed=3)
    vertices = vertices @ turn.T
    velocity = (0.3, 0.1, 0.0) if moving else (0.0, 0.0, 0.0)

    def build(shift):
        material = rock()
        scene = wd.Scene()
        scene.add_mesh((vertices + shift, faces), material, linear_velocity=velocity)
        scene.add_sphere(shift + (-0.05, 0.01, 0.05), RADIUS, material, velocity=(0.5, 0.2, -0.5))
        return wd.Simulation(scene, device=device, rayleigh_fraction=0.2)

    near, far = build(np.zeros(3)), build(offset)
    start = near.positions()
    diff = 0.0
    for _ in range(5):
        near.step(500)
        far.step(500)
        diff = max(diff, float(np.abs((far.positions() - offset) - near.positions()).max()))
    assert float(np.abs(near.positions() - start).max()) > 0.02  # it moved along the plate
    assert near.energy().dissipated > 0.0  # contacts happened
    assert diff < 5e-4 * RADIUS, f"far from the origin the sphere strays {diff / RADIUS:.2g} R"
