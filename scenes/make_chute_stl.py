"""Make the transfer chute of the trial scenes and write it as an STL file in millimetres.

    python scenes/make_chute_stl.py            # writes scenes/trial_chute.stl

The chute is given in its own frame: the origin is the top of the feeding belt's head pulley
(the discharge point), x runs along the feeding belt, z is up. It is a head box around the head
pulley (back wall with the belt's entry opening, roof, impact wall at the front) over a vertical
duct that ends in a rectangular outlet 1.05 m below the discharge point. The walls are single
sheets (zero thickness, open mesh), as a CAD liner export would be, meshed into triangles of
about 50 mm. This is a tool for the scene author (it uses trimesh); the scenes only load the STL.
"""

import os

import numpy as np
import trimesh

MM = 1.0  # the file is in millimetres
TRIANGLE = 50.0  # target triangle edge [mm]

HALF_WIDTH = 350.0  # duct and head box half width (y) [mm]
BACK = -350.0  # head box back wall (x) [mm]
FRONT = 550.0  # impact wall (x) [mm]
DUCT_BACK = 50.0  # back wall of the duct under the pulley (x) [mm]
ROOF = 400.0  # head box roof (z) [mm]
ENTRY_TOP = 150.0  # top of the belt's entry opening in the back wall (z) [mm]
BOX_BOTTOM = -400.0  # where the head box narrows into the duct (z) [mm]
OUTLET = -1050.0  # bottom of the duct (z) [mm]


def sheet(corner, edge_u, edge_v):
    """A flat quadrilateral corner + s edge_u + t edge_v (s, t in [0, 1]) as a grid of triangles."""
    corner, edge_u, edge_v = (np.asarray(a, dtype=float) for a in (corner, edge_u, edge_v))
    nu = max(1, int(np.ceil(np.linalg.norm(edge_u) / TRIANGLE)))
    nv = max(1, int(np.ceil(np.linalg.norm(edge_v) / TRIANGLE)))
    s, t = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    vertices = corner + s.reshape(-1, 1) * edge_u + t.reshape(-1, 1) * edge_v
    faces = []
    for i in range(nu):
        for j in range(nv):
            a = i * (nv + 1) + j
            b, c, d = a + 1, a + nv + 1, a + nv + 2
            faces += [(a, c, b), (b, c, d)]
    return trimesh.Trimesh(vertices, np.array(faces), process=False)


def trial_chute() -> trimesh.Trimesh:
    w = HALF_WIDTH
    parts = [
        # impact wall: full height at the front
        sheet((FRONT, -w, OUTLET), (0, 2 * w, 0), (0, 0, ROOF - OUTLET)),
        # roof
        sheet((BACK, -w, ROOF), (FRONT - BACK, 0, 0), (0, 2 * w, 0)),
        # back wall above the belt's entry opening
        sheet((BACK, -w, ENTRY_TOP), (0, 2 * w, 0), (0, 0, ROOF - ENTRY_TOP)),
        # floor of the head box behind the duct, sloping into it (catches carry-back)
        sheet((BACK, -w, BOX_BOTTOM + 100.0), (DUCT_BACK - BACK, 0, -100.0), (0, 2 * w, 0)),
        # back wall of the duct under the pulley
        sheet((DUCT_BACK, -w, OUTLET), (0, 2 * w, 0), (0, 0, BOX_BOTTOM - OUTLET)),
    ]
    for side in (-w, w):
        parts.append(sheet((BACK, side, BOX_BOTTOM), (FRONT - BACK, 0, 0), (0, 0, ROOF - BOX_BOTTOM)))
        parts.append(sheet((DUCT_BACK, side, OUTLET), (FRONT - DUCT_BACK, 0, 0), (0, 0, BOX_BOTTOM - OUTLET)))
    chute = trimesh.util.concatenate(parts)
    chute.merge_vertices()
    return chute


if __name__ == "__main__":
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "trial_chute.stl")
    mesh = trial_chute()
    mesh.export(path)
    print(f"wrote {path}: {len(mesh.faces)} triangles, bounds {mesh.bounds.tolist()} mm")
