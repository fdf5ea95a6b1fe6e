"""Sphere-triangle-mesh wall contacts (CAD chutes, belts), built by a cached factory.

One thread per particle visits every mesh wall whose box its (swept) box overlaps, queries the
wall's BVH (``wp.Mesh``) for the triangles near the sphere, computes each one's candidate contact
once, and turns them into contacts (:func:`collect_wall_contacts`). The rules that give ONE smooth contact
on a flat or gently curved surface split into many triangles:

1. Each triangle near the sphere yields its closest point c (face, edge or vertex) and the
   gap |x - c|. A triangle's contact is genuine only if no other nearby triangle that contains
   c is closer to the centre (ties go to the lower face index). On a surface split into
   triangles, the closest point of a neighbour of the true contact triangle lies on their
   shared edge or vertex, which belongs to the true triangle, which is closer: the neighbour's
   contact is dropped. At a convex edge or vertex every triangle touching it has the same
   closest point: one of them is kept. This is the closest-feature rule of the distance
   field to the union of triangles (Hu et al. 2013, Powder Technol. 241; Kremmer & Favier 2001,
   Int. J. Numer. Meth. Eng. 51).
2. Contacts whose normals lie within ``MERGE_ANGLE`` of each other (a gently concave crease,
   or a seam between two meshes) merge into the deepest one, so a sphere in a shallow valley
   does not feel two springs. Concave corners sharper than that (a chute's floor and wall)
   keep one contact per face.

Thin (zero-thickness) walls: the search box covers the step's travel (the centre's previous
position is x - dt v, exactly, for the drift of velocity Verlet), and the side of a wall that a
particle is on is remembered. If the centre crossed a triangle's plane inside the triangle
during the step (swept test), or the contact remembered from the last step was on the other
side of that plane, the wall pushes the sphere back to its side with overlap r + |s| (s the
centre's distance to the plane). Particles then bounce back even when an impact is deep enough
to carry the centre through the wall.

Tangential (and EPSD rolling) history is kept per (particle, contact) in rows of ``MESH_SLOTS``
entries (rebuilt in place: the thread copies its old row into thread-local storage first), matched from step to step by the contact normal (not by triangle index), so a sphere
rolling or sliding across many triangles keeps one continuous tangential spring. The force
response is the one shared with particle pairs and planes (:func:`.contacts.make_contact_response`,
dashpot cap included).

Positions: the sphere's position residual (``State.position_residuals``, the round-off of the
compensated float32 position) minus the wall frame's residual (``MeshWalls.origin_residuals``)
enters each contact's gap along its normal, as for pairs and planes. Vertices are float32
relative to their wall's frame (near them), so a wall far from the world's origin is as
precise as one at it.

Candidate rows (with a neighbour skin): where the neighbour rows are rebuilt,
:func:`build_mesh_candidate_rows` lists for each particle the triangles of the static walls near
its box enlarged by the skin; until the next rebuild the contact kernel (``cached``) reads them
from that row instead of walking the static walls' BVHs, and gets the same triangles in the same
order (see the kernel's docstring), so the same contacts to the last bit. Walls that move
rigidly are walked every step. Where no wall moves, a step may first take rules 1 and 2 apart
(:func:`evaluate_row_candidates`, CUDA's choice): a particle's lanes compute its row's candidates
side by side, apply rule 1 to them, and list the entries it keeps; the contact kernel's thread then
only merges those (rule 2, :func:`merge_wall_contact`) before the forces. In a scene where no wall moves, the row also says which walls a
particle visits at all: only those it names (the walls' frames, box tests and per-wall set-up of
the others cost nothing), where otherwise every wall is tried in turn.

Wall motion: a wall either moves rigidly (position ``origin + v t``, rotation by ``omega t``
about ``origin``; vertices are stored in the wall's own frame, so the BVH is never refitted), or
is a belt: a static surface with a surface velocity (``speed * direction`` on the run,
``omega x r`` around the head pulley). Time lives on the device (``time[0]``), so the step can be
captured in a CUDA graph.
"""

import functools
import math

import warp as wp

from .alarms import ALARM_MESH_CANDIDATE_OVERFLOW, ALARM_MESH_FACE_OVERFLOW, ALARM_OVERLAP
from .contacts import add_loss_terms, make_contact_response, make_stored_energy, summarize_contact
from .integrate import record_vector
from .rolling import inverse_rolling_inertia
from .types import ContactSummary, LossTerms, PairProperties

MESH_SLOTS = 8
MeshRowInts = wp.types.vector(length=MESH_SLOTS, dtype=wp.int32)
"""Thread-local copy of a mesh row's walls (the row is rebuilt in place)."""
"""Distinct mesh contacts (normals more than MERGE_ANGLE apart) one particle can hold."""
MERGE_ANGLE_DEG = 15.0
MERGE_COS = wp.constant(math.cos(math.radians(MERGE_ANGLE_DEG)))
MATCH_COS = wp.constant(0.5)
"""History match: the old contact whose normal is closest, within 60 degrees."""
ON_TRIANGLE_TOLERANCE = wp.constant(1.0e-3)
"""A point lies on a triangle if within this fraction of the sphere radius."""
GAP_TIE = wp.constant(1.0e-6)
"""Gaps closer than this fraction of the radius are equal (float32 rounding)."""
ROW_BUILD_LOCAL = 16
"""Entries of a candidate row that :func:`build_mesh_candidate_rows` sorts in the thread's own
(local) memory before one write each to the global row; only a longer row is sorted in the global
row itself, whose every shift is a store then a load through L2 on a GPU (the trial scene's rows hold
at most 12)."""
RowBuildInts = wp.types.vector(length=ROW_BUILD_LOCAL, dtype=wp.int32)

MAX_NEAR_FACES = 48
"""Triangles of one wall touching one sphere that a step considers (more raises the face-overflow alarm)."""
HitInts = wp.types.vector(length=MAX_NEAR_FACES, dtype=wp.int32)
HitFloats = wp.types.vector(length=MAX_NEAR_FACES, dtype=wp.float32)
"""Per-thread lists of the triangles touching the sphere (one row a triangle)."""
SlotInts = wp.types.vector(length=MESH_SLOTS, dtype=wp.int32)
SlotFloats = wp.types.vector(length=MESH_SLOTS, dtype=wp.float32)
SlotVectors = wp.types.matrix(shape=(MESH_SLOTS, 3), dtype=wp.float32)
"""Per-thread copies of a particle's contact rows (one row a contact)."""


@wp.struct
class MeshCandidate:
    """What one triangle contributes to a sphere (in the wall's frame)."""

    hit: int
    """1 if the triangle overlaps the sphere."""
    point: wp.vec3
    """Contact point on the triangle [m]."""
    normal: wp.vec3
    """Unit normal from the sphere centre towards the wall."""
    overlap: float
    """delta [m]."""
    gap: float
    """Centre-to-point distance [m]; negative when the centre is behind the wall."""
    feature: int
    """2 inside the face, 1 on an edge, 0 at a vertex (behind the wall: 2)."""


@wp.struct
class ClosestPoint:
    point: wp.vec3
    feature: int
    """2 inside the face, 1 on an edge, 0 at a vertex."""


@wp.func
def closest_point_on_segment(p: wp.vec3, a: wp.vec3, b: wp.vec3) -> ClosestPoint:
    """The point of segment ab closest to p: an edge point (feature 1) or an end (feature 0)."""
    ab = b - a
    t = wp.dot(p - a, ab) / wp.max(wp.dot(ab, ab), 1.0e-30)
    out = ClosestPoint()
    out.feature = 1
    if t <= 0.0:
        t = 0.0
        out.feature = 0
    elif t >= 1.0:
        t = 1.0
        out.feature = 0
    out.point = a + ab * t
    return out


@wp.func
def closest_point_on_triangle(p: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3) -> ClosestPoint:
    """The point of triangle abc closest to p, and which kind of region it is in.

    The foot of p on the plane if it lies inside the triangle (edge functions), else the closest
    of the three edges (each clamped to its ends). Every quantity stays bounded when p sits on an
    edge or above a vertex, where the barycentric form of Ericson's Voronoi-region method
    (Real-Time Collision Detection, 2005, sec. 5.1.5) divides two round-off-sized numbers.
    """
    n = wp.cross(b - a, c - a)
    length = wp.length(n)
    if length > 0.0:
        n = n / length
        foot = p - n * wp.dot(p - a, n)
        if (wp.dot(wp.cross(b - a, foot - a), n) >= 0.0 and wp.dot(wp.cross(c - b, foot - b), n) >= 0.0
                and wp.dot(wp.cross(a - c, foot - c), n) >= 0.0):
            out = ClosestPoint()
            out.point = foot
            out.feature = 2
            return out
    best = closest_point_on_segment(p, a, b)
    best_d = wp.length(best.point - p)
    other = closest_point_on_segment(p, b, c)
    d = wp.length(other.point - p)
    if d < best_d:
        best = other
        best_d = d
    other = closest_point_on_segment(p, c, a)
    d = wp.length(other.point - p)
    if d < best_d:
        best = other
    return best


@wp.func
def inside_triangle(q: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3, n: wp.vec3, slack: float) -> bool:
    """Whether q, a point in the plane of abc (unit normal n), lies inside the triangle or within
    ``slack`` [m] outside an edge (an edge function is the edge's length times the distance to
    its line). A point on an edge that two triangles share must count as inside at least one of
    them: with exact zeros (the CPU) both say inside, but CUDA fuses a * b - c * d into one
    multiply-add, whose rounding can make the edge function a tiny negative number for both (a
    sphere moving along the diagonal of a square then found no triangle to push it back)."""
    return (wp.dot(wp.cross(b - a, q - a), n) >= -slack * wp.length(b - a)
            and wp.dot(wp.cross(c - b, q - b), n) >= -slack * wp.length(c - b)
            and wp.dot(wp.cross(a - c, q - c), n) >= -slack * wp.length(a - c))


@wp.func
def triangle_vertex(corners: wp.array(dtype=wp.vec3), face: int, corner: int) -> wp.vec3:
    """Corner 0, 1 or 2 of global face ``face`` (``MeshWalls.corners``) [m]."""
    return corners[3 * face + corner]


@wp.func
def mesh_candidate(
    x: wp.vec3,
    x_low: wp.vec3,
    x_prev: wp.vec3,
    r: float,
    a: wp.vec3,
    b: wp.vec3,
    c: wp.vec3,
    old_normal: SlotVectors,
    old_point: SlotVectors,
    old_count: int,
) -> MeshCandidate:
    """The contact of sphere (centre x + x_low [m], x_low the position residual, radius r [m];
    centre x_prev one step ago) with triangle abc, all in the wall's frame. Rows ``k < old_count``
    of ``old_normal`` and ``old_point`` are the particle's contacts of the last step in the wall's
    frame: their normals, and their contact points as they were one step ago [m]. The residual, a
    few float32 spacings of x, corrects the gap along the contact normal (first order is exact there)."""
    out = MeshCandidate()
    out.hit = 0
    face_n = wp.cross(b - a, c - a)
    area2 = wp.length(face_n)
    if area2 <= 0.0:
        return out
    face_n = face_n / area2
    s = wp.dot(x - a, face_n) + wp.dot(x_low, face_n)
    side = float(1.0)
    if s < 0.0:
        side = -1.0
    # the side the particle belongs to: the one its contact with this plane had last step, else
    # (a first contact) the side it came from when the step carried the centre across the triangle
    ref_side = side
    remembered = bool(False)
    for k in range(old_count):
        along = wp.dot(old_normal[k], face_n)
        if wp.abs(along) > 0.9 and wp.abs(wp.dot(old_point[k] - a, face_n)) < 0.25 * r:
            # n_old points from the centre to the wall: a particle on the + side has along < 0
            remembered = True
            if along > 0.0:
                ref_side = -1.0
            else:
                ref_side = 1.0
    if not remembered:
        s_prev = wp.dot(x_prev - a, face_n)
        if s_prev * s < 0.0:
            q = x_prev + (x - x_prev) * (s_prev / (s_prev - s))
            if inside_triangle(q, a, b, c, face_n, ON_TRIANGLE_TOLERANCE * r):
                ref_side = -side
    if ref_side != side:
        foot = x - face_n * s
        if inside_triangle(foot, a, b, c, face_n, ON_TRIANGLE_TOLERANCE * r):
            out.hit = 1
            out.point = foot
            out.normal = face_n * (-ref_side)
            out.overlap = r + wp.abs(s)
            out.gap = -wp.abs(s)
            out.feature = 2
        return out
    # the gap below is at least |s| - 2 |x_low| (the plane is no farther than the triangle): a plane
    # farther than r, by more than float32 rounding of the coordinates, leaves no contact
    slack = 1.0e-5 * (r + wp.abs(x[0]) + wp.abs(x[1]) + wp.abs(x[2]) + wp.abs(a[0]) + wp.abs(a[1]) + wp.abs(a[2]))
    if wp.abs(s) - 2.0 * wp.length(x_low) > r + slack:
        return out
    closest = closest_point_on_triangle(x, a, b, c)
    p = closest.point
    d_vec = p - x
    dist = wp.length(d_vec)
    normal = face_n * (-side)
    if dist > 1.0e-12 * r:
        normal = d_vec / dist
    # the true centre is x + x_low: the gap along the normal (centre towards wall) shrinks by n . x_low
    gap = dist - wp.dot(normal, x_low)
    if gap >= r:
        return out
    out.hit = 1
    out.point = p
    out.normal = normal
    out.overlap = r - gap
    out.gap = gap
    out.feature = closest.feature
    return out


@wp.struct
class KeptContacts:
    """A particle's mesh contacts of this step so far (rows ``k < count``), in the world frame."""

    count: int
    wall: SlotInts
    normal: SlotVectors
    """Unit normals from the sphere centre towards the wall."""
    overlap: SlotFloats
    """delta [m]."""


@wp.func
def boxes_overlap(lo: wp.vec3, hi: wp.vec3, box_lo: wp.vec3, box_hi: wp.vec3) -> bool:
    """Whether boxes lo..hi and box_lo..box_hi [m] overlap (touching counts): the test Warp's BVH
    applies to each triangle's box in ``wp.mesh_query_aabb`` (``intersect_aabb_aabb``)."""
    return not (lo[0] > box_hi[0] or lo[1] > box_hi[1] or lo[2] > box_hi[2] or hi[0] < box_lo[0]
                or hi[1] < box_lo[1] or hi[2] < box_lo[2])


@wp.func
def triangle_box_overlaps(a: wp.vec3, b: wp.vec3, c: wp.vec3, lo: wp.vec3, hi: wp.vec3) -> bool:
    """Whether the bounding box of triangle abc overlaps lo..hi [m]."""
    return boxes_overlap(lo, hi, wp.min(wp.min(a, b), c), wp.max(wp.max(a, b), c))


@wp.func
def wall_face_end(face_offset: wp.array(dtype=wp.int32), face_wall: wp.array(dtype=wp.int32), w: int) -> int:
    """One past the last global face number of wall ``w``."""
    if w + 1 < face_offset.shape[0]:
        return face_offset[w + 1]
    return face_wall.shape[0]


@wp.func
def wall_is_static(linear_velocity: wp.array(dtype=wp.vec3), angular_velocity: wp.array(dtype=wp.vec3),
                   w: int) -> bool:
    """Wall ``w`` does not move rigidly (a belt's surface velocity leaves its triangles in place)."""
    v = linear_velocity[w]
    omega = angular_velocity[w]
    return (v[0] == 0.0 and v[1] == 0.0 and v[2] == 0.0 and omega[0] == 0.0 and omega[1] == 0.0
            and omega[2] == 0.0)


@wp.func
def drops_contact(gap: float, feature: int, order: int, gap2: float, feature2: int, order2: int, p: wp.vec3,
                  corners: wp.array(dtype=wp.vec3), g2: int, tie: float, tolerance: float) -> bool:
    """Rule 1 of the module's docstring: whether another hit of the same wall (gap ``gap2`` [m],
    ``feature2``, triangle ``g2``) drops the hit whose contact point is ``p`` (``gap``, ``feature``):
    it is closer (gaps within ``tie`` [m] of each other: a face beats an edge, an edge a vertex,
    then the lower ``order``, the hits' order by face) and its triangle holds ``p`` within
    ``tolerance`` [m]. The contact kernel's pass over a wall's hits and
    :func:`row_entry_kept` both take it."""
    if gap2 < gap - tie or (gap2 <= gap + tie and (feature2 > feature or (feature2 == feature and order2 < order))):
        q = closest_point_on_triangle(p, triangle_vertex(corners, g2, 0), triangle_vertex(corners, g2, 1),
                                      triangle_vertex(corners, g2, 2)).point
        return wp.length(q - p) < tolerance
    return False


@wp.func
def merge_wall_contact(kept: KeptContacts, w: int, normal: wp.vec3, overlap: float) -> KeptContacts:
    """Rule 2 of the module's docstring: ``kept`` with the genuine contact of wall ``w`` (world
    ``normal`` from the centre towards the wall, ``overlap`` [m]) added, or merged into the first
    kept contact whose normal is within ``MERGE_ANGLE`` of it (the deeper of the two stays); a
    particle holds at most ``MESH_SLOTS`` contacts."""
    out = kept
    merged = bool(False)
    for k in range(kept.count):
        if not merged and wp.dot(kept.normal[k], normal) > MERGE_COS:
            merged = True
            if overlap > kept.overlap[k]:
                out.wall[k] = w
                out.normal[k] = normal
                out.overlap[k] = overlap
    if not merged and kept.count < wp.static(MESH_SLOTS):
        out.wall[kept.count] = w
        out.normal[kept.count] = normal
        out.overlap[kept.count] = overlap
        out.count = kept.count + 1
    return out


@functools.cache
def make_collect_wall_contacts(rows: bool, moving: bool):
    """Build :func:`collect_wall_contacts`; ``rows`` compiles in the walk of a candidate row
    (the contact kernel's ``cached``), else it walks the BVH only; without ``moving`` every wall's
    frame is the world's orientation and no vector is rotated."""

    @wp.func
    def collect_wall_contacts(
        kept: KeptContacts,
        w: int,
        mesh: wp.uint64,
        corners: wp.array(dtype=wp.vec3),
        base: int,
        lo: wp.vec3,
        hi: wp.vec3,
        xb: wp.vec3,
        xb_low: wp.vec3,
        xb_prev: wp.vec3,
        r: float,
        rot: wp.quat,
        old_n: SlotVectors,
        old_o: SlotFloats,
        old_count: int,
        alarms: wp.array(dtype=wp.int32),
        row: wp.array2d(dtype=wp.int32),
        i: int,
        row_first: int,
        row_last: int,
    ) -> KeptContacts:
        """Add the genuine contacts of wall ``w`` (BVH ``mesh``, its triangles from global face ``base``
        on in ``corners``) with the sphere (in the wall's frame: centre xb, residual xb_low, centre one step
        ago xb_prev, radius r [m]; search box lo..hi) to ``kept`` (rules 1 and 2 of the module's
        docstring). ``rot`` takes the wall's frame to the world frame; ``old_n``, ``old_o``: the
        particle's contacts of the last step (world normals, overlaps [m]).

        Each triangle's candidate is computed once, in the BVH traversal; rule 1 then compares the
        stored candidates of the triangles that touch the sphere (a triangle that contains a contact
        point lies within r of the centre, so it touches too), and tests containment only against a
        triangle that would win. No BVH query runs inside another one, which on CUDA lost triangles
        of the outer traversal (found on H100 and H200). Kept in a function so that the per-thread
        lists below are set up only for the walls whose box the sphere's box overlaps.

        With ``rows`` compiled in and ``row_last >= 0``, the triangles come from particle i's
        candidate row, entries ``row_first`` to ``row_last`` (this wall's global face numbers,
        ascending, of the triangles the BVH returned for a box holding lo..hi:
        :func:`build_mesh_candidate_rows`), kept where the BVH's own test (triangle box against lo..hi) keeps them: the triangles the
        walk would return; both lists are sorted by face before rules 1 and 2, so the contacts are
        the same to the last bit (a kernel built ``evaluated`` reads the outcome of both rules for the
        row instead: :func:`evaluate_row_candidates`). Else (a moving wall, an overflowed row) the
        BVH is walked.
        """
        # the old contacts in this wall's frame: normals, and contact points one step ago
        old_nb = SlotVectors()
        old_pb = SlotVectors()
        for k in range(old_count):
            n_old = old_n[k]
            if wp.static(moving):
                n_old = wp.quat_rotate_inv(rot, n_old)
            old_nb[k] = n_old
            old_pb[k] = xb_prev + n_old * (r - old_o[k])
        # pass 1: the candidate of every triangle near the sphere, kept if it touches
        # only what rule 1 compares is kept (8 bytes a triangle, not 40: a thread's local memory is
        # what bounds this kernel on a GPU); a survivor's point, normal and overlap are computed again
        hit_code = HitInts()  # face * 4 + feature
        hit_gap = HitFloats()
        hits = int(0)
        walk = bool(True)
        if wp.static(rows):
            if row_last >= 0:
                walk = False
                for k in range(row_first, row_last):
                    g = row[i, k]
                    a = triangle_vertex(corners, g, 0)
                    b = triangle_vertex(corners, g, 1)
                    c = triangle_vertex(corners, g, 2)
                    if triangle_box_overlaps(a, b, c, lo, hi):
                        cand = mesh_candidate(xb, xb_low, xb_prev, r, a, b, c, old_nb, old_pb, old_count)
                        if cand.hit != 0:
                            if hits < wp.static(MAX_NEAR_FACES):
                                hit_code[hits] = (g - base) * 4 + cand.feature
                                hit_gap[hits] = cand.gap
                                hits += 1
                            else:
                                wp.atomic_max(alarms, ALARM_MESH_FACE_OVERFLOW, hits + 1)
        if walk:
            query = wp.mesh_query_aabb(mesh, lo, hi)
            f = int(0)
            while wp.mesh_query_next(query, f):
                g = base + f
                cand = mesh_candidate(xb, xb_low, xb_prev, r, triangle_vertex(corners, g, 0),
                                      triangle_vertex(corners, g, 1), triangle_vertex(corners, g, 2),
                                      old_nb, old_pb, old_count)
                if cand.hit != 0:
                    if hits < wp.static(MAX_NEAR_FACES):
                        hit_code[hits] = f * 4 + cand.feature
                        hit_gap[hits] = cand.gap
                        hits += 1
                    else:
                        wp.atomic_max(alarms, ALARM_MESH_FACE_OVERFLOW, hits + 1)
        # in ascending face order: rules 1 and 2 then see the same list whether it came from the
        # row or from a walk, on every device (the BVH returns a box's triangles in an order that
        # differs between Warp's CPU and CUDA traversals)
        for a in range(1, hits):
            code = hit_code[a]
            gap_a = hit_gap[a]
            k = a
            while k > 0 and hit_code[k - 1] > code:
                hit_code[k] = hit_code[k - 1]
                hit_gap[k] = hit_gap[k - 1]
                k -= 1
            hit_code[k] = code
            hit_gap[k] = gap_a
        tolerance = ON_TRIANGLE_TOLERANCE * r
        tie = GAP_TIE * r
        for h in range(hits):
            f = hit_code[h] >> 2
            feature = hit_code[h] & 3
            gap = hit_gap[h]
            g = base + f
            cand = mesh_candidate(xb, xb_low, xb_prev, r, triangle_vertex(corners, g, 0),
                                  triangle_vertex(corners, g, 1), triangle_vertex(corners, g, 2),
                                  old_nb, old_pb, old_count)
            p = cand.point
            # rule 1: dropped if a closer triangle contains this contact point (gaps equal to
            # rounding: a face contact beats an edge one, an edge a vertex, then the lower index)
            genuine = bool(True)
            for h2 in range(hits):
                if genuine and h2 != h:
                    f2 = hit_code[h2] >> 2
                    if drops_contact(gap, feature, f, hit_gap[h2], hit_code[h2] & 3, f2, p, corners, base + f2, tie,
                                     tolerance):
                        genuine = False
            if genuine:
                n_world = cand.normal
                if wp.static(moving):
                    n_world = wp.quat_rotate(rot, n_world)
                kept = merge_wall_contact(kept, w, n_world, cand.overlap)
        return kept

    return collect_wall_contacts


@wp.kernel(enable_backward=False)
def build_mesh_candidate_rows(
    positions: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    active: wp.array(dtype=wp.int32),
    skin: float,
    mesh_ids: wp.array(dtype=wp.uint64),
    corners: wp.array(dtype=wp.vec3),
    face_offset: wp.array(dtype=wp.int32),
    lower: wp.array(dtype=wp.vec3),
    upper: wp.array(dtype=wp.vec3),
    origin: wp.array(dtype=wp.vec3),
    linear_velocity: wp.array(dtype=wp.vec3),
    angular_velocity: wp.array(dtype=wp.vec3),
    rows: wp.array2d(dtype=wp.int32),
    row_count: wp.array(dtype=wp.int32),
    alarms: wp.array(dtype=wp.int32),
    first_slot: int,
):
    """Fill each particle's candidate row (a launch covers slots ``first_slot``, ``first_slot`` +
    1, ...): the global face number of every triangle of a static wall whose box overlaps B = (x - o) -/+ (r + skin) in the wall's frame (x the centre [m], o
    the frame's origin, r the radius, ``skin`` [m]) and which lies within max(r, skin) + skin of
    x, ascending in face number (so wall by wall); ``row_count`` gets how many (-1 for an empty
    slot).
    A row that cannot hold them all gets -1 (the contact kernel then walks the BVHs for that
    particle) and ``alarms[ALARM_MESH_CANDIDATE_OVERFLOW]`` the count. Launched where the
    neighbour rows are rebuilt (with the same skin), from the positions that become the skin's
    reference positions.

    Why a row holds every triangle a later step's walk returns: the contact kernel uses the row
    only while the centre now (x_j) and one step ago (x_j - dt v_j) both lie within skin / 2 of the
    reference x (the neighbour search rebuilds when x_j leaves that ball; x_j - dt v_j is only
    nearly the last position, the compensated drift leaves its residual out, so the contact kernel
    checks both). Its query box, min/max of the two -/+ r, then lies inside (x - o) -/+ (r + skin / 2),
    inside B with skin / 2 to spare for the float32 rounding of the differences with o (a few
    spacings of the wall's extent; rows are kept only where skin / 2 dwarfs them, see
    ``Simulation``). A triangle whose box overlaps the query box overlaps B, so the row holds it,
    and the contact kernel keeps exactly the row's triangles whose box overlaps the query box: the
    set a walk returns, less triangles that cannot touch. The kernel sorts a wall's hits by face
    before rules 1 and 2 (Warp's traversal order differs between its CPU and CUDA BVH walks); the
    row's own ascending order lets an ``evaluated`` kernel order its hits by row entry instead.

    Why a triangle farther than max(r, skin) + skin from x can be left out: only the triangles a
    step counts as hits enter rules 1 and 2, so leaving out one that cannot be a hit changes no
    contact. While the row is used the centre is within skin / 2 of x. A hit either touches (gap
    < r: the triangle within r + skin / 2 of x) or is a crossing (the centre went through the
    triangle in this step, or since a contact of the last step on the triangle's plane: it is
    then at most one step's travel, skin, behind the face, so within 1.5 skin of x). Skin / 2 is
    left for rounding, as for the box. Beyond these, a centre deeper behind a face than one step
    carried it is an overlap above the radius, which the watchdog stops (``overlap_limit`` <= 1).
    About half of the trial scene's box hits were the other triangle of a quad, out of reach.
    """
    i = first_slot + wp.tid()
    if active[i] == 0:
        row_count[i] = -1  # no row: a slot filled later is inserted, which rebuilds the rows
        return
    xi = positions[i]
    ri = radius[i]
    reach = wp.vec3(ri + skin)
    near = wp.max(ri, skin) + skin  # farther triangles cannot be a hit while the row is used
    near_squared = near * near
    capacity = rows.shape[1]
    count = int(0)
    head = RowBuildInts()  # the first ROW_BUILD_LOCAL entries, sorted in the thread's own memory
    for w in range(mesh_ids.shape[0]):
        if wall_is_static(linear_velocity, angular_velocity, w):
            xb = xi - origin[w]
            lo = xb - reach
            hi = xb + reach
            if boxes_overlap(lo, hi, lower[w], upper[w]):
                base = face_offset[w]
                query = wp.mesh_query_aabb(mesh_ids[w], lo, hi)
                f = int(0)
                while wp.mesh_query_next(query, f):
                    g = base + f
                    closest = closest_point_on_triangle(xb, triangle_vertex(corners, g, 0),
                                                        triangle_vertex(corners, g, 1), triangle_vertex(corners, g, 2))
                    offset = closest.point - xb
                    if wp.dot(offset, offset) > near_squared:
                        continue
                    if count < capacity:  # insertion keeps the row ascending in face
                        k = count
                        if count < wp.static(ROW_BUILD_LOCAL):
                            while k > 0:
                                if head[k - 1] < g:
                                    break
                                head[k] = head[k - 1]
                                k -= 1
                            head[k] = g
                        else:
                            if count == wp.static(ROW_BUILD_LOCAL):  # the head spills to the global row
                                for s in range(wp.static(ROW_BUILD_LOCAL)):
                                    rows[i, s] = head[s]
                            while k > 0:
                                if rows[i, k - 1] < g:
                                    break
                                rows[i, k] = rows[i, k - 1]
                                k -= 1
                            rows[i, k] = g
                    count += 1
    if count > capacity:
        wp.atomic_max(alarms, ALARM_MESH_CANDIDATE_OVERFLOW, count)
        count = -1
    if count <= wp.static(ROW_BUILD_LOCAL):  # a row the head holds whole (none at -1)
        for s in range(count):
            rows[i, s] = head[s]
    row_count[i] = count


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return 1;
#else
return 0;
#endif
""")
def lanes_run_together() -> int:
    """1 on CUDA (the threads of a warp run at once), 0 on the CPU (a launch's threads run one after
    another)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
const unsigned first = (threadIdx.x & 31u) & ~(unsigned)(lanes - 1);
const unsigned mask = lanes >= 32 ? 0xffffffffu : (((1u << lanes) - 1u) << first);
__syncwarp(mask);
#endif
""")
def lanes_barrier(lanes: int):
    """CUDA: the ``lanes`` threads of this thread's group (``lanes`` a power of two up to 32, the
    groups aligned in the warp) wait here for each other, and each then sees the group's global
    writes made before it (``__syncwarp``). The CPU runs one lane per group (see
    :func:`evaluate_row_candidates`): nothing to wait for."""
    ...


@wp.func
def evaluate_row_entries(
    i: int,
    first: int,
    stride: int,
    count: int,
    positions: wp.array(dtype=wp.vec3),
    position_residuals: wp.array(dtype=wp.vec3),
    velocities: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    corners: wp.array(dtype=wp.vec3),
    face_wall: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3),
    origin_residuals: wp.array(dtype=wp.vec3),
    candidate_faces: wp.array2d(dtype=wp.int32),
    normal_in: wp.array2d(dtype=wp.vec3),
    overlap_in: wp.array2d(dtype=float),
    count_in: wp.array(dtype=wp.int32),
    dt: float,
    candidate_feature: wp.array2d(dtype=wp.int8),
    candidate_gap: wp.array2d(dtype=float),
    candidate_point: wp.array2d(dtype=wp.vec3),
    candidate_normal: wp.array2d(dtype=wp.vec3),
):
    """The candidates of entries ``first``, ``first + stride``, ... below ``count`` of particle i's
    candidate row (see :func:`evaluate_row_candidates`)."""
    xi = positions[i]
    xi_low = position_residuals[i]
    ri = radius[i]
    x_prev = xi - velocities[i] * dt  # as the contact kernel's
    # the old contacts as the row walk sees them (static walls: the world's orientation)
    old_count = wp.min(count_in[i], wp.static(MESH_SLOTS))
    old_n = SlotVectors()
    old_o = SlotFloats()
    for m in range(old_count):
        old_n[m] = normal_in[i, m]
        old_o[m] = overlap_in[i, m]
    for k in range(first, count, stride):
        g = candidate_faces[i, k]
        w = face_wall[g]
        xb = xi - origin[w]
        xb_prev = x_prev - origin[w]
        lo = wp.min(xb, xb_prev) - wp.vec3(ri)
        hi = wp.max(xb, xb_prev) + wp.vec3(ri)
        old_nb = SlotVectors()
        old_pb = SlotVectors()
        for m in range(old_count):
            n_old = old_n[m]
            old_nb[m] = n_old
            old_pb[m] = xb_prev + n_old * (ri - old_o[m])
        a = triangle_vertex(corners, g, 0)
        b = triangle_vertex(corners, g, 1)
        c = triangle_vertex(corners, g, 2)
        feature = int(-1)
        if triangle_box_overlaps(a, b, c, lo, hi):
            cand = mesh_candidate(xb, xi_low - origin_residuals[w], xb_prev, ri, a, b, c, old_nb, old_pb, old_count)
            if cand.hit != 0:
                feature = cand.feature
                candidate_gap[i, k] = cand.gap
                candidate_point[i, k] = cand.point
                candidate_normal[i, k] = cand.normal
        candidate_feature[i, k] = wp.int8(feature)


@wp.func_native("""
#if defined(__CUDA_ARCH__)
const unsigned lane = threadIdx.x & 31u;
const unsigned first = lane & ~(unsigned)(lanes - 1);
const unsigned mask = lanes >= 32 ? 0xffffffffu : (((1u << lanes) - 1u) << first);
const unsigned bits = __ballot_sync(mask, flag != 0) & mask;
return (__popc(bits & ((1u << lane) - 1u)) << 8) | __popc(bits);
#else
return flag != 0 ? 1 : 0;
#endif
""")
def lanes_rank(flag: int, lanes: int) -> int:
    """Over this thread's group of ``lanes`` threads (see :func:`lanes_barrier`; every one of them
    calls it): how many of the group's lower threads pass a non-zero ``flag``, times 256, plus how
    many of the group do (CUDA: ``__ballot_sync``); on the CPU, one lane a group: 0 * 256 + (flag != 0)."""
    ...


@wp.func
def row_entry_kept(
    i: int,
    k: int,
    count: int,
    radius: wp.array(dtype=float),
    corners: wp.array(dtype=wp.vec3),
    face_wall: wp.array(dtype=wp.int32),
    face_offset: wp.array(dtype=wp.int32),
    candidate_faces: wp.array2d(dtype=wp.int32),
    candidate_feature: wp.array2d(dtype=wp.int8),
    candidate_gap: wp.array2d(dtype=float),
    candidate_point: wp.array2d(dtype=wp.vec3),
    alarms: wp.array(dtype=wp.int32),
) -> int:
    """Rule 1 of the module's docstring for entry k of particle i's candidate row (``count``
    entries), whose candidates are all computed: 1 where entry k is a hit that no other hit of the
    same wall drops (a closer one containing its contact point; gaps equal to rounding: a face
    beats an edge, an edge a vertex, then the lower entry, which is the lower face), else 0. The
    same test on the same numbers as the contact kernel's pass 2 over a wall's hits (the row
    ascends in face, so entries order them as faces do). A wall with more than ``MAX_NEAR_FACES``
    hits raises the face-overflow alarm, as the contact kernel's hit list does."""
    feature = int(candidate_feature[i, k])
    if feature < 0:
        return 0
    ri = radius[i]
    tolerance = ON_TRIANGLE_TOLERANCE * ri
    tie = GAP_TIE * ri
    w = face_wall[candidate_faces[i, k]]
    wall_first = face_offset[w]
    wall_end = wall_face_end(face_offset, face_wall, w)
    gap = candidate_gap[i, k]
    p = candidate_point[i, k]
    genuine = bool(True)
    wall_hits = int(0)
    for k2 in range(count):
        g2 = candidate_faces[i, k2]
        if g2 >= wall_first and g2 < wall_end:
            feature2 = int(candidate_feature[i, k2])
            if feature2 >= 0:
                wall_hits += 1
                if genuine and k2 != k:
                    if drops_contact(gap, feature, k, candidate_gap[i, k2], feature2, k2, p, corners, g2, tie,
                                     tolerance):
                        genuine = False
    if wall_hits > wp.static(MAX_NEAR_FACES):
        wp.atomic_max(alarms, ALARM_MESH_FACE_OVERFLOW, wall_hits)
    if genuine:
        return 1
    return 0


@wp.kernel(enable_backward=False)
def evaluate_row_candidates(
    positions: wp.array(dtype=wp.vec3),
    position_residuals: wp.array(dtype=wp.vec3),
    velocities: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    active: wp.array(dtype=wp.int32),
    corners: wp.array(dtype=wp.vec3),
    face_wall: wp.array(dtype=wp.int32),
    face_offset: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3),
    origin_residuals: wp.array(dtype=wp.vec3),
    candidate_faces: wp.array2d(dtype=wp.int32),
    candidate_count: wp.array(dtype=wp.int32),
    normal_in: wp.array2d(dtype=wp.vec3),
    overlap_in: wp.array2d(dtype=float),
    count_in: wp.array(dtype=wp.int32),
    dt: float,
    lanes: int,
    candidate_feature: wp.array2d(dtype=wp.int8),
    candidate_gap: wp.array2d(dtype=float),
    candidate_point: wp.array2d(dtype=wp.vec3),
    candidate_normal: wp.array2d(dtype=wp.vec3),
    kept_entries: wp.array2d(dtype=wp.int16),
    kept_count: wp.array(dtype=wp.int32),
    alarms: wp.array(dtype=wp.int32),
    first_slot: int,
):
    """The candidate of each entry k of particle i's candidate row (walls that never move), as the
    mesh contact kernel's row walk computes it, then rule 1 over them. First the triangle's box
    against the sphere's swept box, then :func:`mesh_candidate` with the old contacts of
    ``normal_in``/``overlap_in`` (the rows of the last step, before the contact kernel rewrites
    them): ``candidate_feature[i, k]`` gets the contact's feature (2 face, 1 edge, 0 vertex) or -1
    (no contact); ``candidate_gap`` [m], ``candidate_point`` [m] and ``candidate_normal`` the
    rest, in the world's orientation relative to the wall's origin. Then, every candidate of the
    row written, rule 1 (:func:`row_entry_kept`): ``kept_entries[i, :kept_count[i]]`` get the
    entries it keeps, ascending (also for an empty row: count 0).

    Launched over (slots, lanes), the lane fastest, ``lanes`` a power of two up to 32: lane l takes
    the entries l, l + lanes, ..., so a row's triangles are computed side by side; a particle's
    lanes, one group of a warp, wait for each other between the two rules (:func:`lanes_barrier`)
    and place their kept entries by rank (:func:`lanes_rank`). The contact kernel that follows
    (``evaluated``) then only merges the kept entries (rule 2): a thread's serial chain holds
    neither its row's candidates, nor rule 1's tests, nor a walk of its row. On the CPU the first
    lane does the particle's whole row, in turn. Every entry below the row's count is written; no
    thread leaves before the barrier. A launch covers slots ``first_slot``, ``first_slot`` + 1, ..."""
    slot, lane = wp.tid()
    i = first_slot + slot
    together = lanes_run_together()
    first = lane
    stride = lanes
    if together == 0:
        first = 0
        stride = 1
    count = int(-1)
    if active[i] != 0 and (together == 1 or lane == 0):
        count = candidate_count[i]  # -1: no row
    if count > 0:
        evaluate_row_entries(i, first, stride, count, positions, position_residuals, velocities, radius, corners,
                             face_wall, origin, origin_residuals, candidate_faces, normal_in, overlap_in, count_in,
                             dt, candidate_feature, candidate_gap, candidate_point, candidate_normal)
    if together == 1:
        lanes_barrier(lanes)
    # rule 1, a round of the group's lanes at a time (every lane of the group takes part in each)
    placed = int(0)
    rounds = int(0)
    if count > 0:
        rounds = (count + stride - 1) // stride
    for r in range(rounds):
        k = r * stride + first
        kept = int(0)
        if k < count:
            kept = row_entry_kept(i, k, count, radius, corners, face_wall, face_offset, candidate_faces,
                                  candidate_feature, candidate_gap, candidate_point, alarms)
        rank = lanes_rank(kept, lanes)
        if kept != 0:
            kept_entries[i, placed + (rank >> 8)] = wp.int16(k)
        placed += rank & 255
    if count >= 0 and first == 0:
        kept_count[i] = placed


@wp.func
def belt_velocity(p: wp.vec3, speed: float, direction: wp.vec3, pulley_center: wp.vec3, pulley_axis: wp.vec3,
                  pulley_radius: float) -> wp.vec3:
    """Surface velocity [m/s] of a belt at point p [m]: speed * direction on the run; around the
    head pulley (past its centre along ``direction``), omega x r with omega = speed / R about the
    pulley axis (oriented so that the pulley's top moves along ``direction``)."""
    if speed == 0.0:
        return wp.vec3(0.0)
    if pulley_radius > 0.0:
        rel = p - pulley_center
        if wp.dot(rel, direction) > 0.0:
            rel = rel - pulley_axis * wp.dot(rel, pulley_axis)
            return wp.cross(pulley_axis * (speed / pulley_radius), rel)
    return direction * speed


def make_mesh_contact_kernel(normal_law, *, rolling: bool, moving: bool, belts: bool, track_energy: bool,
                             report: bool, rolling_model: str = "constant", cached: bool = False,
                             evaluated: bool = False, apart: bool = False):
    """Build the mesh-wall contact kernel for one normal law and one set of features.

    Args:
        normal_law: a ``@wp.func`` from :mod:`warpdem.kernels.normal`.
        rolling: compile the rolling-friction torque in.
        moving: some wall moves rigidly (transform from device time); else walls are fixed.
        belts: some wall has a belt surface velocity.
        track_energy: accumulate dissipated energy.
        report: evaluate without advancing history; write one record per contact slot (report
            rows of zero columns: none), and digest each contact into ``summary`` if its arrays
            are not empty (see :class:`.types.ContactSummary`).
        rolling_model: ``"constant"`` or ``"epsd"`` (reads and writes the rolling history rows).
        cached: take the triangles of the static walls from each particle's candidate row
            (:func:`build_mesh_candidate_rows`, built with the neighbour rows) while the centre,
            now and one step ago, is within sqrt(``max_displacement_squared``) [m] (half the skin)
            of ``reference_positions``, the row's build positions; the row and the BVH's own box
            test give the walk's triangles (sorted by face, as the walk's are: bit-identical
            contacts). Where no wall moves (``moving`` off), a particle with a row visits only the walls
            it names. Moving walls, overflowed rows (count -1) and particles out of that reach walk the BVHs.
            Without it the row arguments are not read (pass empty arrays).
        evaluated: with ``cached`` and without ``moving``: each row entry's candidate and rule 1 over
            them were taken just before on the same state, a thread an entry
            (:func:`evaluate_row_candidates`); a particle that reads its row merges the kept entries
            (``kept_entries``, their gaps and normals; rule 2) and visits no wall: the same contacts,
            while a thread's serial chain shrinks from its row's candidates, rule 1 and the walls'
            set-up to a few reads. Else ``candidate_gap``, ``candidate_normal``, ``kept_entries``
            and ``kept_count`` are not read.
        apart: write the particle's mesh forces, torques and loss terms to ``forces``/``torques``/
            ``losses`` rows of their own (overwritten: the second half kick adds them to the
            particle contacts'), so that the kernel may run beside the particle contact kernel.

    Without ``apart``, the kernel adds its forces and torques to ``forces``/``torques`` and its
    loss terms to ``losses`` (launch it after the particle contact kernel, which overwrites them).
    Either way it books the work of belts and moving walls on each particle (force times the
    wall's surface velocity, times dt) in ``wall_work``.
    """
    if evaluated and (moving or not cached):
        raise ValueError("evaluated candidates need cached candidate rows and no moving wall")
    return _build_mesh_contact_kernel(normal_law, rolling=bool(rolling), moving=bool(moving), belts=bool(belts),
                   track_energy=bool(track_energy), report=bool(report),
                   rolling_model=rolling_model if rolling else None, cached=bool(cached), evaluated=bool(evaluated),
                   apart=bool(apart) and not report)


@functools.cache
def _build_mesh_contact_kernel(normal_law, *, rolling, moving, belts, track_energy, report, rolling_model, cached,
                               evaluated, apart):
    """The cached build (arguments normalised by the public factory)."""
    collect_wall_contacts = make_collect_wall_contacts(cached and not evaluated, moving)
    response = make_contact_response(normal_law, rolling_model if rolling else None, track_energy and not report)
    epsd = rolling and rolling_model == "epsd"
    stored_energy = make_stored_energy(normal_law, epsd)

    @wp.kernel(enable_backward=False, module="unique")
    def mesh_contact_kernel(
        positions: wp.array(dtype=wp.vec3),
        position_residuals: wp.array(dtype=wp.vec3),
        velocities: wp.array(dtype=wp.vec3),
        angular_velocities: wp.array(dtype=wp.vec3),
        velocity_estimates: wp.array(dtype=wp.vec4),
        angular_velocity_estimates: wp.array(dtype=wp.vec4),
        radius: wp.array(dtype=float),
        mass: wp.array(dtype=float),
        inv_inertia: wp.array(dtype=float),
        material: wp.array(dtype=wp.int32),
        active: wp.array(dtype=wp.int32),
        pair_properties: wp.array2d(dtype=PairProperties),
        mesh_ids: wp.array(dtype=wp.uint64),
        corners: wp.array(dtype=wp.vec3),
        face_wall: wp.array(dtype=wp.int32),
        face_offset: wp.array(dtype=wp.int32),
        lower: wp.array(dtype=wp.vec3),
        upper: wp.array(dtype=wp.vec3),
        mesh_material: wp.array(dtype=wp.int32),
        origin: wp.array(dtype=wp.vec3),
        origin_residuals: wp.array(dtype=wp.vec3),
        linear_velocity: wp.array(dtype=wp.vec3),
        angular_velocity: wp.array(dtype=wp.vec3),
        belt_speed: wp.array(dtype=float),
        belt_direction: wp.array(dtype=wp.vec3),
        belt_pulley_center: wp.array(dtype=wp.vec3),
        belt_pulley_axis: wp.array(dtype=wp.vec3),
        belt_pulley_radius: wp.array(dtype=float),
        time: wp.array(dtype=wp.float64),
        candidate_faces: wp.array2d(dtype=wp.int32),
        candidate_count: wp.array(dtype=wp.int32),
        reference_positions: wp.array(dtype=wp.vec3),
        max_displacement_squared: float,
        candidate_gap: wp.array2d(dtype=float),
        candidate_normal: wp.array2d(dtype=wp.vec3),
        kept_entries: wp.array2d(dtype=wp.int16),
        kept_count: wp.array(dtype=wp.int32),
        wall_in: wp.array2d(dtype=wp.int32),
        normal_in: wp.array2d(dtype=wp.vec3),
        spring_in: wp.array2d(dtype=wp.vec3),
        rolling_in: wp.array2d(dtype=wp.vec3),
        overlap_in: wp.array2d(dtype=float),
        count_in: wp.array(dtype=wp.int32),
        wall_out: wp.array2d(dtype=wp.int32),
        normal_out: wp.array2d(dtype=wp.vec3),
        spring_out: wp.array2d(dtype=wp.vec3),
        rolling_out: wp.array2d(dtype=wp.vec3),
        overlap_out: wp.array2d(dtype=float),
        count_out: wp.array(dtype=wp.int32),
        dt: float,
        overlap_limit: float,
        forces: wp.array(dtype=wp.vec3),
        torques: wp.array(dtype=wp.vec3),
        losses: wp.array(dtype=LossTerms),
        wall_work: wp.array(dtype=wp.float64),
        alarms: wp.array(dtype=wp.int32),
        report_normal_force: wp.array2d(dtype=wp.vec3),
        report_tangential_force: wp.array2d(dtype=wp.vec3),
        report_elastic_energy: wp.array2d(dtype=float),
        summary: ContactSummary,
        first_slot: int,
    ):
        i = first_slot + wp.tid()  # a launch covers slots first_slot, first_slot + 1, ...
        if active[i] == 0:
            count_out[i] = 0
            return
        xi = positions[i]
        xi_low = position_residuals[i]
        vi = velocities[i]
        ri = radius[i]
        # velocity Verlet drifted x by dt * v (v the half-step velocity): this is exact
        x_prev = xi - vi * dt
        # the old row, copied before the new one is written over it (in place)
        old_count = wp.min(count_in[i], wp.static(MESH_SLOTS))
        old_wall = MeshRowInts()
        old_spring = SlotVectors()
        for m in range(old_count):
            old_wall[m] = wall_in[i, m]
            old_spring[m] = spring_in[i, m]
        if wp.static(epsd):
            old_rolling = SlotVectors()
            for m in range(old_count):
                old_rolling[m] = rolling_in[i, m]
        t = float(0.0)
        if wp.static(moving):
            t = float(time[0])
        # the contact rows of the last step, read once
        old_n = SlotVectors()
        old_o = SlotFloats()
        for k in range(old_count):
            old_n[k] = normal_in[i, k]
            old_o[k] = overlap_in[i, k]
        kept = KeptContacts()
        kept.count = 0
        # the candidate row, while the centre now and one step ago are within half the skin of
        # where it was built (see build_mesh_candidate_rows); -1: walk the BVHs
        row_count = int(-1)
        if wp.static(cached):
            reference = reference_positions[i]
            d = xi - reference
            d_prev = x_prev - reference
            if wp.dot(d, d) <= max_displacement_squared and wp.dot(d_prev, d_prev) <= max_displacement_squared:
                row_count = candidate_count[i]
        row_next = int(0)

        # -- collect the genuine contacts of every wall ---------------------------------------
        # no wall moves and the particle has its row: only the walls the row names, one segment
        # each (a wall it does not name has no triangle near the sphere), no box test; else every
        # wall in turn. One loop, so one call site of collect_wall_contacts: its code is most of
        # the kernel's machine code, and a GPU thread runs the kernel's code from cache
        by_row = bool(False)
        if wp.static(cached and not moving):
            by_row = row_count >= 0
        wall_total = mesh_ids.shape[0]
        k = int(0)  # by_row: the row's next entry
        w = int(-1)  # else: the wall visited last
        if wp.static(evaluated):
            if by_row:
                # rules 1 and 2 of the row's entries were taken (evaluate_row_candidates): merge the
                # kept ones, ascending in entry, so wall by wall and face by face as the walk does
                for j in range(kept_count[i]):
                    e = int(kept_entries[i, j])
                    kept = merge_wall_contact(kept, face_wall[candidate_faces[i, e]], candidate_normal[i, e],
                                              ri - candidate_gap[i, e])
                k = row_count  # no wall left to visit
        while (by_row and k < row_count) or (not by_row and w + 1 < wall_total):
            row_first = int(0)
            row_last = int(-1)
            if by_row:
                w = face_wall[candidate_faces[i, k]]
                row_first = k
                end_face = wall_face_end(face_offset, face_wall, w)
                k += 1
                while k < row_count and candidate_faces[i, k] < end_face:
                    k += 1
                row_last = k
            else:
                w += 1
            rot = wp.quat_identity()
            rot_prev = rot
            # the centre relative to the frame's origin first: both are large far from the world's
            # origin, their difference is exact (Sterbenz), and the small terms follow
            rel = xi - origin[w]
            rel_prev = x_prev - origin[w]
            if wp.static(moving):
                # the wall where it is now, and where it was one step ago (for the swept test)
                omega = angular_velocity[w]
                speed = wp.length(omega)
                if speed > 0.0:
                    rot = wp.quat_from_axis_angle(omega / speed, speed * t)
                    rot_prev = wp.quat_from_axis_angle(omega / speed, speed * (t - dt))
                rel = rel - linear_velocity[w] * t
                rel_prev = rel_prev - linear_velocity[w] * (t - dt)
            # the centre in the wall's frame (walls that never move: the world's orientation)
            xb = rel
            xb_low = xi_low - origin_residuals[w]
            xb_prev = rel_prev
            if wp.static(moving):
                xb = wp.quat_rotate_inv(rot, xb)
                xb_low = wp.quat_rotate_inv(rot, xb_low)
                xb_prev = wp.quat_rotate_inv(rot_prev, xb_prev)
            lo = wp.min(xb, xb_prev) - wp.vec3(ri)
            hi = wp.max(xb, xb_prev) + wp.vec3(ri)
            if not by_row and not boxes_overlap(lo, hi, lower[w], upper[w]):
                continue
            if wp.static(cached and moving):
                if row_count >= 0 and wall_is_static(linear_velocity, angular_velocity, w):
                    # this wall's entries (the row is sorted by wall, walls ascending)
                    first_face = face_offset[w]
                    end_face = wall_face_end(face_offset, face_wall, w)
                    while row_next < row_count and candidate_faces[i, row_next] < first_face:
                        row_next += 1
                    row_first = row_next
                    while row_next < row_count and candidate_faces[i, row_next] < end_face:
                        row_next += 1
                    row_last = row_next
            kept = wp.static(collect_wall_contacts)(kept, w, mesh_ids[w], corners, face_offset[w], lo, hi,
                                                    xb, xb_low, xb_prev, ri, rot, old_n, old_o, old_count, alarms,
                                                    candidate_faces, i, row_first, row_last)
        count = kept.count
        kept_w = kept.wall
        kept_n = kept.normal
        kept_o = kept.overlap
        for k in range(count):
            wall_out[i, k] = kept_w[k]
            normal_out[i, k] = kept_n[k]
            overlap_out[i, k] = kept_o[k]
        count_out[i] = count

        # -- forces of the kept contacts ------------------------------------------------------
        wi = angular_velocities[i]
        vi_est = record_vector(velocity_estimates[i])
        wi_est = record_vector(angular_velocity_estimates[i])
        mi = mass[i]
        inv_ii = inv_inertia[i]
        mat_i = material[i]
        force = wp.vec3(0.0)
        torque = wp.vec3(0.0)
        terms = LossTerms()
        if wp.static(track_energy and not report and not apart):
            terms = losses[i]  # the particle contact kernel wrote this step's terms of the other contacts
        work = float(0.0)
        deepest = float(0.0)
        m_t = 1.0 / (1.0 / mi + ri * ri * inv_ii)
        rolling_inertia = float(0.0)
        if wp.static(epsd):
            rolling_inertia = 1.0 / inverse_rolling_inertia(inv_ii, mi, ri)  # Ai et al. 2011, eq. 20, at a wall
        matched = int(0)  # bit m: old contact m continues in this step
        for k in range(count):
            w = kept_w[k]
            n = kept_n[k]
            overlap = kept_o[k]
            lever = n * (ri - overlap)
            contact = xi + lever
            wall_v = wp.vec3(0.0)
            wall_w = wp.vec3(0.0)
            if wp.static(moving):
                wall_w = angular_velocity[w]
                wall_v = linear_velocity[w] + wp.cross(wall_w, (contact - origin[w]) - linear_velocity[w] * t)
            if wp.static(belts):
                wall_v = wall_v + belt_velocity(contact, belt_speed[w], belt_direction[w], belt_pulley_center[w],
                                                belt_pulley_axis[w], belt_pulley_radius[w])
            # history: the old contact with the closest normal
            spring_old = wp.vec3(0.0)
            rolling_old = wp.vec3(0.0)
            best = float(MATCH_COS)
            best_m = int(-1)
            for m in range(old_count):
                alignment = wp.dot(old_n[m], n)
                if alignment > best:
                    best = alignment
                    best_m = m
            if best_m >= 0:
                matched = matched | (1 << best_m)
                spring_old = wp.vec3(old_spring[best_m])  # the thread's copy: the row is rewritten in place
                if wp.static(epsd):
                    rolling_old = wp.vec3(old_rolling[best_m])
            props = pair_properties[mat_i, mesh_material[w]]
            v_mid = vi + wp.cross(wi, lever) - wall_v
            v_rel = vi_est + wp.cross(wi_est, lever) - wall_v
            overlap_before = overlap
            if wp.static(track_energy and not report):
                # the previous step's overlap (the centre moved by dt * v_mid)
                overlap_before = overlap - dt * wp.dot(v_mid, n)
            c = wp.static(response)(overlap, overlap_before, n, lever, v_mid, v_rel, wi - wall_w, wi_est - wall_w,
                                    ri, mi, m_t, props, spring_old, rolling_old, ri, inv_ii, rolling_inertia, dt)
            force = force + c.normal_force + c.tangential_force
            torque = torque + c.torque
            if wp.static(report):
                if report_normal_force.shape[1] > 0:
                    report_normal_force[i, k] = c.normal_force
                    report_tangential_force[i, k] = c.tangential_force
                    report_elastic_energy[i, k] = c.elastic_energy
                if summary.deepest.shape[0] > 0:
                    summarize_contact(summary, i, summary.wall_partner_base + w, overlap / ri, overlap,
                                      c.elastic_energy, True, 1.0)
            else:
                spring_out[i, k] = c.spring
                if wp.static(epsd):
                    rolling_out[i, k] = c.rolling_spring
                if wp.static(track_energy and (moving or belts)):
                    work += wp.dot(c.normal_force + c.tangential_force, wall_v) * dt  # the wall's force times its velocity
                if wp.static(track_energy):
                    terms = add_loss_terms(terms, c, lever, 1.0)
                    # what the wall's motion puts into each channel (booked as wall work too)
                    terms.wall_power = terms.wall_power + wp.vec3(
                        wp.dot(c.damping_force, wall_v), wp.dot(c.tangential_force, wall_v),
                        wp.dot(c.rolling_torque, wall_w))
                deepest = wp.max(deepest, overlap / ri)

        if wp.static(track_energy and not report):
            # old contacts no new one continues: their springs' energy is booked as lost
            for m in range(old_count):
                if (matched & (1 << m)) == 0:
                    rolling_old = wp.vec3(0.0)
                    if wp.static(epsd):
                        rolling_old = wp.vec3(old_rolling[m])
                    lost = wp.static(stored_energy)(old_o[m], ri, mi,
                                                    pair_properties[mat_i, mesh_material[old_wall[m]]],
                                                    wp.vec3(old_spring[m]), rolling_old, ri)
                    terms.stored_tangential = terms.stored_tangential - lost[0]
                    terms.stored_rolling = terms.stored_rolling - lost[1]

        if wp.static(not report):
            if wp.static(apart):  # rows of the mesh contacts' own, added by the second half kick
                forces[i] = force
                torques[i] = torque
            else:
                forces[i] = forces[i] + force
                torques[i] = torques[i] + torque
            if wp.static(track_energy):
                if wp.static(moving or belts):
                    wall_work[i] = wall_work[i] + wp.float64(work)
                losses[i] = terms  # booked after the second half kick (book_contact_losses)
            if deepest > overlap_limit:
                wp.atomic_min(alarms, ALARM_OVERLAP, i)

    return mesh_contact_kernel


@wp.kernel(enable_backward=False)
def advance_clock(time: wp.array(dtype=wp.float64), dt: float):
    """time[0] += dt [s] (device-side simulation time, read by moving walls)."""
    time[0] = time[0] + wp.float64(dt)
