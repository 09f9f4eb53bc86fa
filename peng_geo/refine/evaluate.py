"""Refinement against a synthetic city's ground truth (``manifest.json``): per-node position and yaw errors."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from peng_geo.geo import angle_diff_deg
from peng_geo.graph.model import CityGraph


def node_errors(truth_city: str | Path, graph: CityGraph) -> tuple[np.ndarray, np.ndarray]:
    """Position errors (N,) metres and absolute yaw errors (N,) degrees of ``graph``'s nodes against the truth of the
    synthetic city at ``truth_city`` (matched by node id)."""
    from peng_geo.synth import load_synth_city

    city = load_synth_city(truth_city)
    by_id = {n.id: n for n in city.nodes}
    true_xy = np.array([by_id[i].pose.center[:2] for i in graph.node_ids])
    true_yaw = np.array([by_id[i].yaw_deg for i in graph.node_ids])
    pos = np.hypot(*(graph.frame.to_xy(graph.lat, graph.lon) - graph.frame.to_xy(
        *city.graph.frame.to_latlon(true_xy))).T)
    yaw = angle_diff_deg(graph.yaw_deg, true_yaw)
    return pos, yaw


def summary(errors_m: np.ndarray, yaw_errors_deg: np.ndarray) -> dict[str, Any]:
    """Median / p90 / max of the position errors and median / p90 of the yaw errors."""
    return {"position_median_m": float(np.median(errors_m)), "position_p90_m": float(np.percentile(errors_m, 90)),
            "position_max_m": float(np.max(errors_m)), "yaw_median_deg": float(np.median(yaw_errors_deg)),
            "yaw_p90_deg": float(np.percentile(yaw_errors_deg, 90))}


def evaluate_refinement(truth_city: str | Path, refined: CityGraph) -> dict[str, Any]:
    """{"before": summary of the stored graph, "after": summary of ``refined``} against the manifest's truth."""
    from peng_geo.synth import load_synth_city

    stored = load_synth_city(truth_city).graph
    return {"before": summary(*node_errors(truth_city, stored)), "after": summary(*node_errors(truth_city, refined))}
