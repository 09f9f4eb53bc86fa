"""Placing secondary nodes at a regular spacing along road polylines (OSM ways, synthetic streets)."""
from __future__ import annotations

import numpy as np

from peng_geo.errors import GraphError
from peng_geo.graph.model import interpolate_polyline, polyline_lengths


def secondary_offsets(length_m: float, spacing_m: float) -> np.ndarray:
    """Distances from the start at which to place secondary nodes on a road of ``length_m``.

    ``round(length / spacing) - 1`` nodes evenly spread, so consecutive steps (including those to the two primary
    ends) are as close to ``spacing_m`` as an even split allows; roads shorter than 1.5 spacings get none.
    """
    if not np.isfinite(spacing_m) or spacing_m <= 0:
        raise GraphError(f"secondary spacing must be a positive number of metres, got {spacing_m}")
    n = max(int(round(length_m / spacing_m)) - 1, 0)
    return length_m * np.arange(1, n + 1) / (n + 1)


def resample_polyline(shape_xy: np.ndarray, spacing_m: float) -> np.ndarray:
    """Secondary node positions (K, 2) along a polyline (M, 2) at ~``spacing_m``, ends excluded."""
    length = polyline_lengths(shape_xy)[-1]
    return interpolate_polyline(shape_xy, secondary_offsets(length, spacing_m)).reshape(-1, 2)
