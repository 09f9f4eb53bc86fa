"""Phase 1a of ``refine_city``: every reference photo's pitch and roll from its own vertical lines.

Why a phase of its own: a photo's stored pitch and roll (a phone's accelerometer, a rig's INS) are about a degree off,
and a degree matters twice. The ground 10-20 m ahead of a camera 2.5 m up is seen 7-14 deg below the horizon, so the
satellite registration (phase 1) misplaces a photo by metres; and the precompute store triangulates each edge's
cloud from the photos' rotations, so a degree of tilt bends it and the queries' PnP finds few consistent points
(measured on the synthetic photo city, 60 queries, oracle back end: refined positions with the stored tilt 50.0 %
within 1 m, 23 failures; with the true tilt 71.7 %, 11 failures). The estimate is
:func:`peng_geo.imagery.image_attitude` (a MAP with the stored tilt as its prior), so it runs on every photo whether
or not it has a satellite tile, and the refined graph carries it (``NodeCamera.pitch_deg`` / ``roll_deg`` with
``attitude_sigma_deg`` and sources ``"lines"``), which the precompute store's bundle adjustment then holds with that
sigma instead of the compass's.

A photo without vertical structure (no segment took part) keeps its stored camera. Panoramas are level by
construction and are skipped.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from peng_geo.errors import RefineError
from peng_geo.fileio import atomic_write_json
from peng_geo.graph.camera import NodeCamera
from peng_geo.graph.model import CityGraph
from peng_geo.imagery import image_attitude, load_image, undistort_photo

#: The source name the refined cameras' pitch and roll carry (``NodeCamera.sources``).
LINES_SOURCE = "lines"


@dataclass(frozen=True)
class PhotoAttitude:
    """One photo's tilt from its lines: ``pitch_deg``, ``roll_deg`` (degrees), ``sigma_deg`` the larger of their
    one-sigma errors, ``n_lines`` / ``n_inliers`` the segments that took part / fit, and the prior it started from
    (``prior_pitch_deg``, ``prior_roll_deg``, ``prior_sigma_deg``)."""

    pitch_deg: float
    roll_deg: float
    sigma_deg: float
    n_lines: int
    n_inliers: int
    prior_pitch_deg: float
    prior_roll_deg: float
    prior_sigma_deg: float

    @property
    def informed(self) -> bool:
        """Whether any line said something (else the estimate is the prior)."""
        return self.n_inliers > 0

    @property
    def change_deg(self) -> float:
        """How far the lines moved the tilt from the stored one (degrees, the larger of pitch and roll)."""
        return max(abs(self.pitch_deg - self.prior_pitch_deg), abs(self.roll_deg - self.prior_roll_deg))

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PhotoAttitude":
        return cls(**{k: d[k] for k in cls.__dataclass_fields__})


#: The stored tilt's sigma assumed where neither the photo's camera, the graph nor the options state one (degrees;
#: a phone's accelerometer or a rig's INS is about a degree off: twice that keeps the lines in charge).
ASSUMED_PRIOR_SIGMA_DEG = 2.0


def prior_sigma_deg(camera: NodeCamera | None, graph_metadata: dict,
                    configured_deg: float | None) -> tuple[float, str]:
    """The stored tilt's sigma and where it came from: the camera's own (``attitude_sigma_deg``: "camera"), else the
    graph's declared ``attitude_sigma_deg`` ("graph"), else ``configured_deg`` (RefineOptions.attitude_prior_sigma_deg,
    ``--tilt-sigma``: "configured"), else :data:`ASSUMED_PRIOR_SIGMA_DEG` ("assumed", which refine announces)."""
    if camera is not None and camera.attitude_sigma_deg is not None:
        return float(camera.attitude_sigma_deg), "camera"
    declared = graph_metadata.get("attitude_sigma_deg")
    if declared is not None:
        return float(declared), "graph"
    if configured_deg is not None:
        return float(configured_deg), "configured"
    return ASSUMED_PRIOR_SIGMA_DEG, "assumed"


def photo_attitude(rgb: np.ndarray, camera: NodeCamera | None, prior_sigma: float, photo_hfov_deg: float = 90.0,
                   photo_pitch_deg: float = 0.0) -> PhotoAttitude:
    """One perspective photo's (H, W, 3) tilt from its lines, around its stored one of sigma ``prior_sigma``
    (degrees). The photo's camera is its metadata's (``refine.satellite.PhotoGeometry.resolve``: what it lacks, a
    centred pinhole of ``photo_hfov_deg`` pitched ``photo_pitch_deg``, level), its radial distortion removed first."""
    from peng_geo.refine.satellite import PhotoGeometry, SatelliteOptions

    photo = PhotoGeometry.resolve(camera, rgb.shape[1::-1],
                                  SatelliteOptions(photo_hfov_deg=photo_hfov_deg, photo_pitch_deg=photo_pitch_deg))
    if camera is not None:      # a distorted photo's straight edges are curves: its lines are read undistorted
        rgb = undistort_photo(rgb, photo.camera, camera.k1, camera.k2)
    est = image_attitude(rgb, photo.camera, photo.pitch_deg, photo.roll_deg, prior_sigma)
    return PhotoAttitude(est.pitch_deg, est.roll_deg, max(est.sigma_deg), est.n_lines, est.n_inliers,
                         photo.pitch_deg, photo.roll_deg, prior_sigma)


def attitude_task(image: str, camera: NodeCamera | None, prior_sigma: float, photo_hfov_deg: float,
                  photo_pitch_deg: float, cache: str, node: int) -> tuple[str, int, float, str]:
    """:func:`photo_attitude` of one street image, written to its cache file (``null`` for a panorama). Returns
    ("attitude", node, seconds, error or '')."""
    from peng_geo.refine.satellite import is_panorama

    start = time.perf_counter()
    try:
        rgb = load_image(image)
        estimate = None if is_panorama(rgb) else \
            photo_attitude(rgb, camera, prior_sigma, photo_hfov_deg, photo_pitch_deg).to_dict()
        atomic_write_json(cache, estimate)
        return "attitude", node, time.perf_counter() - start, ""
    except Exception as exc:
        return "attitude", node, time.perf_counter() - start, f"{type(exc).__name__}: {exc}"


def read_attitudes(paths: dict[int, Any]) -> dict[int, PhotoAttitude]:
    """The cached estimates of the photos (panoramas' ``null`` files left out)."""
    out = {}
    for node, p in paths.items():
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
            if d is not None:
                out[node] = PhotoAttitude.from_dict(d)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise RefineError(f"cache file {p} is unreadable ({exc}); delete it and rerun") from None
    return out


def with_line_attitudes(graph: CityGraph, attitudes: dict[int, PhotoAttitude]) -> CityGraph:
    """``graph`` with each informed photo's camera tilted as its lines say (pitch, roll, ``attitude_sigma_deg``,
    sources ``"lines"``); every other camera as it was."""
    cameras = list(graph.cameras)
    for i, a in attitudes.items():
        if not a.informed:
            continue
        cam = cameras[i] or NodeCamera()
        cameras[i] = replace(cam, pitch_deg=a.pitch_deg, roll_deg=a.roll_deg, attitude_sigma_deg=a.sigma_deg,
                             sources={**cam.sources, "pitch_deg": LINES_SOURCE, "roll_deg": LINES_SOURCE})
    return graph.replace_nodes(cameras=cameras)


def attitude_report(attitudes: dict[int, PhotoAttitude], failures: dict[str, str],
                    prior_sources: dict[int, str]) -> dict[str, Any]:
    """Phase 1a in refine_report.json: how many photos the lines informed, the median sigma and change, and where
    each photo's prior sigma came from (``prior_sigma_from``: camera / graph / configured / assumed, the assumed
    one being ``assumed_sigma_deg``)."""
    informed = [a for a in attitudes.values() if a.informed]
    sources = [prior_sources[i] for i in attitudes if i in prior_sources]

    def med(xs: list[float]) -> float | None:
        return float(np.median(xs)) if xs else None
    return {"photos": len(attitudes), "from_lines": len(informed), "kept_stored": len(attitudes) - len(informed),
            "failed": len(failures), "median_sigma_deg": med([a.sigma_deg for a in informed]),
            "median_change_deg": med([a.change_deg for a in informed]),
            "max_change_deg": max((a.change_deg for a in informed), default=None),
            "prior_sigma_from": {k: sources.count(k) for k in ("camera", "graph", "configured", "assumed")},
            "assumed_sigma_deg": ASSUMED_PRIOR_SIGMA_DEG}


def assumed_prior_warning(report: dict[str, Any]) -> str | None:
    """The one-line warning when some photos' stored tilt had no stated accuracy (the assumed sigma was used)."""
    n = (report.get("prior_sigma_from") or {}).get("assumed", 0)
    if not n:
        return None
    return (f"the stored pitch and roll of {n} photo(s) state no accuracy: {report['assumed_sigma_deg']:g} deg "
            "assumed as the prior of their lines' estimate (--tilt-sigma, a sidecar attitude_sigma column or the "
            "graph's attitude_sigma_deg to say otherwise)")
