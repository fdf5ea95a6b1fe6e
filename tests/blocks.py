"""Test scenes shared by several test files."""

import numpy as np

SPACING = 1.998
"""The compressed block's lattice spacing [R]: 0.1 % overlap a contact."""


def compressed_block(side: int, layers: int, radius: float, seed: int, height: float,
                     origin=(0.0, 0.0, 0.0)):
    """A slightly compressed, jittered simple-cubic block of ``side`` x ``side`` x ``layers`` spheres of
    ``radius`` [m] (centres jittered by up to 5e-4 R, rng ``seed``), and the box around it: (centres
    [m] (n, 3), box low corner, box high corner [m]); the box is ``height`` [m] tall and half a
    radius wider than the block, its low corner at ``origin`` [m]."""
    rng = np.random.default_rng(seed)
    origin = np.asarray(origin, dtype=np.float64)
    idx = np.arange(side * side * layers)
    centers = np.stack([idx % side, (idx // side) % side, idx // side**2], axis=1) * SPACING * radius + radius
    centers = origin + centers + rng.uniform(-5e-4, 5e-4, centers.shape) * radius
    width = side * SPACING * radius + 0.5 * radius
    return centers, tuple(origin), tuple(origin + np.array([width, width, height]))
