"""The library of bulk-material particle shapes (defined in :mod:`warpdem.clumps`).

    import warpdem as wd
    rock = wd.shapes.rock3(0.005)          # the seed's 3-sphere rock, sphere radius 5 mm
    wd.shapes.SHAPES["tetra4"](0.005, spacing=1.0)
"""

from .clumps import SHAPES, pair, rock3, sphere, tetra4

__all__ = ["SHAPES", "pair", "rock3", "sphere", "tetra4"]
