"""Pure geometry of visibility-limited Voronoi coverage (no I/O, no networking).

agentd and worldsim both import this package; it depends only on numpy, scipy and shapely.
"""

from .cell import (ARC, OBSTACLE, Cell, compute_cell, compute_voronoi_cell, radial_extent,
                   sector_support)
from .density import Density, Moments, region_moments
from .environment import DEFAULT_ARC_SEGMENTS, Environment, build_environment, contract
from .visibility import OutsideFreeSpaceError, point_segment_distance, visibility_polygon

__all__ = [
    "ARC", "OBSTACLE", "Cell", "compute_cell", "compute_voronoi_cell", "radial_extent",
    "sector_support", "Density", "Moments",
    "region_moments", "DEFAULT_ARC_SEGMENTS", "Environment", "build_environment",
    "contract", "OutsideFreeSpaceError", "point_segment_distance", "visibility_polygon",
]
