"""A track as GeoJSON: one LineString through the frames with a position (in order), and per frame a Point with its
properties and a Polygon of its uncertainty ellipse, all in [lon, lat] order (RFC 7946)."""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from peng_geo.localisation import Localisation
from peng_geo.localise.uncertainty import SIGMA_LEVELS, mahalanobis_radius

TWO_SIGMA = SIGMA_LEVELS[2]


def ellipse_xy(centre: np.ndarray, cov: np.ndarray, probability: float = TWO_SIGMA,
               points: int = 36) -> np.ndarray:
    """The closed ring (points + 1, 2) of the region of a 2-D Gaussian N(``centre``, ``cov``) holding
    ``probability``: the ellipse of squared Mahalanobis radius -2 ln(1 - p). With the default p = 0.9545 (the
    "2-sigma" region of a 1-D Gaussian) the radius is sqrt(-2 ln 0.0455) = 2.486 along each principal axis's
    sigma: a calibrated filter's truth lies inside it in 95.45 % of frames."""
    r = mahalanobis_radius(probability)
    vals, vecs = np.linalg.eigh(0.5 * (np.asarray(cov, float) + np.asarray(cov, float).T))
    axes = vecs * np.sqrt(np.maximum(vals, 0.0))
    t = np.linspace(0.0, 2.0 * math.pi, points + 1)
    ring = np.asarray(centre, float)[:2] + r * (np.stack([np.cos(t), np.sin(t)], axis=1) @ axes.T)
    ring[-1] = ring[0]
    return ring


def track_geojson(fixes: Sequence[Localisation], frame: Any, *, images: Sequence[str] | None = None,
                  probability: float = TWO_SIGMA, summary: dict | None = None) -> dict:
    """A FeatureCollection of a track: the LineString (``kind: "track"``), then per frame a Point (``kind:
    "frame"``: frame, image, tracking, success, reason, sigma_m, covariance_en, yaw_deg, yaw_sigma_deg, confidence,
    timings; no geometry without a position) and, with a covariance, the Polygon of its ``probability`` ellipse
    (``kind: "ellipse"``). ``frame``: the graph's :class:`peng_geo.geo.LocalFrame` (local xy -> lat/lon)."""
    features = []
    line = [[float(f.lon), float(f.lat)] for f in fixes if f.success and math.isfinite(f.lat)]
    features.append({"type": "Feature", "geometry": {"type": "LineString", "coordinates": line} if len(line) >= 2
                     else None, "properties": {"kind": "track", "frames": len(fixes), **(summary or {})}})
    for k, f in enumerate(fixes):
        props = {"kind": "frame", "frame": k, "image": images[k] if images is not None else f.query_id,
                 "tracking": f.tracking or None, "success": f.success, "reason": f.reason,
                 "sigma_m": None if math.isnan(f.horizontal_sigma_m) else f.horizontal_sigma_m,
                 "covariance_en": None if f.covariance_en is None else [[float(v) for v in r] for r in f.covariance_en],
                 "yaw_deg": None if math.isnan(f.yaw_deg) else f.yaw_deg,
                 "yaw_sigma_deg": None if math.isnan(f.yaw_sigma_deg) else f.yaw_sigma_deg,
                 "confidence": f.confidence, "edge": f.edge, "timings": dict(f.timings),
                 "assumed": list(f.assumed)}
        has = f.success and math.isfinite(f.lat)
        features.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [f.lon, f.lat]} if has
                         else None, "properties": props})
        if has and f.covariance_en is not None and f.position is not None:
            ring = ellipse_xy(f.position[:2], f.covariance_en, probability)
            lat, lon = frame.to_latlon(ring)
            features.append({"type": "Feature",
                             "geometry": {"type": "Polygon",
                                          "coordinates": [[[float(a), float(b)] for a, b in zip(lon, lat)]]},
                             "properties": {"kind": "ellipse", "frame": k, "probability": probability}})
    return {"type": "FeatureCollection", "features": features}


__all__ = ["track_geojson", "ellipse_xy"]
