"""Data pipeline pieces: the multi-level point pyramid (SPEC 3.3)."""

from coff.data.pyramid import (
    build_pyramid,
    calibrate_neighbor_limits,
    grid_subsample,
    neighbor_histogram_size,
    radius_neighbors,
)

__all__ = [
    "build_pyramid",
    "calibrate_neighbor_limits",
    "grid_subsample",
    "neighbor_histogram_size",
    "radius_neighbors",
]
