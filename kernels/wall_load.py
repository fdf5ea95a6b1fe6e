"""Which triangle of a mesh wall a contact point lies on (for per-triangle wall loads).

Layer 1: Warp only. The sensors (``warpdem.sensors.WallLoadSensor``) call it with contact points
already moved into each wall's own frame.
"""

import warp as wp


@wp.kernel(enable_backward=False)
def nearest_wall_triangle(
    mesh_ids: wp.array(dtype=wp.uint64),
    wall: wp.array(dtype=wp.int32),
    points: wp.array(dtype=wp.vec3),
    max_distance: float,
    face: wp.array(dtype=wp.int32),
):
    """face[k]: the triangle of mesh ``mesh_ids[wall[k]]`` closest to ``points[k]`` (wall frame), or
    -1 if none lies within ``max_distance`` [m]."""
    k = wp.tid()
    query = wp.mesh_query_point_no_sign(mesh_ids[wall[k]], points[k], max_distance)
    if query.result:
        face[k] = query.face
    else:
        face[k] = -1
