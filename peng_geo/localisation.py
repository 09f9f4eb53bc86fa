"""The value types of PEnG end to end: what goes in (a :class:`Query`), what stage 1 gives (:class:`Candidate`),
what stage 2 gives per edge (:class:`EdgeEstimate`) and what comes out (:class:`Localisation`).

Positions are in the graph's local frame (x east, y north, z up, metres) and as WGS84 lat/lon; poses are world-to-camera
(``x_cam = R @ X + t``) in that local frame; yaws are degrees clockwise from north.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any, Union

import numpy as np

from peng_geo.errors import QueryError
from peng_geo.numbers import is_finite_number
from solvers import Camera, Pose

ImageInput = Union[np.ndarray, str, os.PathLike]


@dataclass(frozen=True)
class GnssFix:
    """A (degraded) GNSS position: WGS84 lat/lon and its 1-sigma horizontal error per axis in metres."""

    lat: float
    lon: float
    sigma_m: float

    def __post_init__(self) -> None:
        for name in ("lat", "lon", "sigma_m"):
            value = getattr(self, name)
            if not is_finite_number(value):
                raise QueryError(f"GnssFix.{name} must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if not -90 <= self.lat <= 90 or not -180 <= self.lon <= 180:
            raise QueryError(f"GnssFix position ({self.lat}, {self.lon}) is outside WGS84 ranges")
        if self.sigma_m <= 0:
            raise QueryError(f"GnssFix.sigma_m must be positive metres, got {self.sigma_m}")


@dataclass(frozen=True)
class Truth:
    """Ground truth of a query, when known (evaluation only; never read by stage 2): the local-frame camera
    position (3,), world-to-camera pose, and the edge it lies on (None when unknown)."""

    position: np.ndarray
    pose: Pose | None = None
    edge: int | None = None


@dataclass(frozen=True)
class Query:
    """One street-level image to localise.

    Attributes:
        image: RGB uint8 (H, W, 3) array or a path to an image file.
        camera: its pinhole intrinsics; None means "unknown", and the pipeline's ``default_hfov_deg`` is assumed.
        heading_deg: compass heading of the optical axis (clockwise from north), or None without a compass.
        heading_sigma_deg: 1-sigma error of that heading.
        gnss: a degraded GNSS fix, or None.
        id: a name for reports.
        truth: ground truth for evaluation (the ``oracle`` back end and the error metrics read it; nothing else does).
    """

    image: ImageInput
    camera: Camera | None = None
    heading_deg: float | None = None
    heading_sigma_deg: float = 5.0
    gnss: GnssFix | None = None
    id: str = "query"
    truth: Truth | None = None

    def __post_init__(self) -> None:
        if self.heading_deg is not None:
            if not is_finite_number(self.heading_deg):
                raise QueryError(f"query {self.id}: heading_deg must be a finite number or None, got "
                                 f"{self.heading_deg!r}")
            object.__setattr__(self, "heading_deg", float(self.heading_deg) % 360.0)
        if not is_finite_number(self.heading_sigma_deg) or not self.heading_sigma_deg >= 0:
            raise QueryError(f"query {self.id}: heading_sigma_deg must be a finite number >= 0, got "
                             f"{self.heading_sigma_deg!r}")
        object.__setattr__(self, "heading_sigma_deg", float(self.heading_sigma_deg))
        if self.camera is not None and not isinstance(self.camera, Camera):
            raise QueryError(f"query {self.id}: camera must be a solvers.Camera or None")
        if not isinstance(self.image, (np.ndarray, str, os.PathLike)):
            raise QueryError(f"query {self.id}: image must be an array or a path, got {type(self.image).__name__}")


@dataclass(frozen=True)
class Candidate:
    """A stage-1 candidate primary node: its graph index, raw score and min-max scaled confidence in [0, 1]."""

    node: int
    score: float
    confidence: float


@dataclass(frozen=True)
class Correspondences:
    """2D-3D correspondences of a query: its pixels (N, 2) and the local-frame points (N, 3, metres) they see."""

    pixels: np.ndarray
    points: np.ndarray

    def __len__(self) -> int:
        return len(self.points)


@dataclass(frozen=True)
class EdgeEstimate:
    """Stage 2 on one candidate edge.

    ``pose`` (world-to-camera, local frame) is None when ``success`` is False, and ``reason`` says why.
    ``references`` names the reference views used for the refinement; ``coarse_node`` the best-ranked reference node
    of the coarse step; ``rotation_error_deg`` the paper's weighted rotational score against the expected rotation;
    ``confidence`` the stage-2 confidence in [0, 1] and ``fused_confidence`` its fusion with stage 1.
    ``covariance_en`` (2, 2; m^2, east/north) and ``yaw_sigma_deg``: the estimate's uncertainty
    (:mod:`peng_geo.localise.uncertainty`); None / NaN where the path has no pose information to give one (the
    paper's relative variant); ``reference_covariance_en`` the part of it that comes from the references (shared by
    every fix on the same references, so not averaged away by repeating them). ``direction``: the way the query was
    taken to face along the edge ("forward", "backward"; "" where the path does not say); ``inliers``: the
    correspondences the pose stands on (the PnP's inliers against an edge cloud, or the joint refinement's refined
    points where it ran), on the paths that solve against an edge cloud (what a tracker's next frame follows:
    :mod:`peng_geo.localise.follow`), else None. ``pose_method``: how the edge-cloud path found the pose: "pnp"
    (a PnP on the cloud points) or "single-view" (one reference's relative pose, placed along it by a few cloud
    points: :func:`peng_geo.localise.edge._single_view_pose`); "" on the other paths.
    """

    edge: int
    success: bool
    pose: Pose | None = None
    reason: str = ""
    num_inliers: int = 0
    rotation_error_deg: float = math.inf
    confidence: float = 0.0
    fused_confidence: float = 0.0
    coarse_node: int | None = None
    coarse_position: np.ndarray | None = None
    references: tuple[str, ...] = ()
    timings: dict[str, float] = field(default_factory=dict)
    covariance_en: np.ndarray | None = None
    yaw_sigma_deg: float = math.nan
    reference_covariance_en: np.ndarray | None = None
    direction: str = ""
    inliers: Correspondences | None = None
    pose_method: str = ""

    @property
    def position(self) -> np.ndarray | None:
        """Camera centre (3,) in the local frame, or None."""
        return None if self.pose is None else self.pose.center


@dataclass(frozen=True)
class Localisation:
    """The answer for one query. Every query gets one; ``success`` False means no fix, and ``reason`` says why.

    Attributes:
        position: camera centre (3,) in the local frame (metres), or None.
        lat, lon: the same position in WGS84 (NaN without a fix).
        yaw_deg: heading of the optical axis (clockwise from north), NaN without a fix.
        pose: world-to-camera pose in the local frame, or None.
        confidence: fused confidence of both stages in [0, 1].
        edge: the edge the fix was made on (None without one).
        candidates: the stage-1 candidates, best first.
        estimates: the stage-2 estimate of every edge tried, in the order tried.
        timings: seconds per stage: ``extract_s``, ``stage1_s``, ``stage2_s``, ``total_s``.
        assumed: what the pipeline assumed about the query because its input did not say (e.g. its intrinsics).
        error_traceback: for a failure caused by an unexpected exception (a bug, not a hard query: ``reason`` then
            starts ``internal error: <Type>``), its formatted traceback; "" otherwise.
        covariance_en: the fix's 2 x 2 horizontal covariance (east, north; m^2): the pose solver's own uncertainty
            plus that of the references it stands on (:mod:`peng_geo.localise.uncertainty`); None without a fix.
        yaw_sigma_deg: 1-sigma of ``yaw_deg`` (degrees), NaN without a fix.
        reference_covariance_en: the part of ``covariance_en`` that comes from the references the fix stands on
            (shared by consecutive fixes on the same references: a sequence must not average it away), plus, for a
            fix by following a previous frame's points (:mod:`peng_geo.localise.follow`), the covariance of the fix
            it follows (shared by every fix following it); None without.
        tracking: "" for a single-image localisation; in a sequence (:mod:`peng_geo.sequential`) "fix" (a frame
            whose own image was localised and fused with the track), "predicted" (bridged by the prediction alone:
            the frame's image gave no accepted fix) or "lost" (no track: the frame is a failure).
        pose_method: how the chosen estimate's pose was found (``EdgeEstimate.pose_method``: "pnp", or
            "single-view" for a fix that stands on one reference's relative pose and a few points); "" where the
            path does not say, and without a fix.
    """

    query_id: str
    success: bool
    reason: str = ""
    position: np.ndarray | None = None
    lat: float = math.nan
    lon: float = math.nan
    yaw_deg: float = math.nan
    pose: Pose | None = None
    confidence: float = 0.0
    edge: int | None = None
    candidates: tuple[Candidate, ...] = ()
    estimates: tuple[EdgeEstimate, ...] = ()
    timings: dict[str, float] = field(default_factory=dict)
    assumed: tuple[str, ...] = ()
    error_traceback: str = ""
    covariance_en: np.ndarray | None = None
    yaw_sigma_deg: float = math.nan
    tracking: str = ""
    pose_method: str = ""
    reference_covariance_en: np.ndarray | None = None

    @property
    def horizontal_sigma_m(self) -> float:
        """The larger semi-axis of the 1-sigma ellipse of ``covariance_en`` (metres), NaN without one."""
        return math.nan if self.covariance_en is None else semi_major_sigma(self.covariance_en)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready summary (no arrays larger than a pose)."""
        return {"query_id": self.query_id, "success": self.success, "reason": self.reason,
                "position": None if self.position is None else [float(v) for v in self.position],
                "lat": None if math.isnan(self.lat) else self.lat, "lon": None if math.isnan(self.lon) else self.lon,
                "yaw_deg": None if math.isnan(self.yaw_deg) else self.yaw_deg,
                "pose": None if self.pose is None else self.pose.to_dict(), "confidence": self.confidence,
                "edge": self.edge,
                "candidates": [{"node": c.node, "score": c.score, "confidence": c.confidence}
                               for c in self.candidates],
                "estimates": [{"edge": e.edge, "success": e.success, "reason": e.reason,
                               "num_inliers": e.num_inliers,
                               "rotation_error_deg": None if math.isinf(e.rotation_error_deg)
                               else e.rotation_error_deg, "confidence": e.confidence,
                               "fused_confidence": e.fused_confidence, "references": list(e.references),
                               "pose_method": e.pose_method or None}
                              for e in self.estimates],
                "covariance_en": None if self.covariance_en is None
                else [[float(v) for v in row] for row in self.covariance_en],
                "yaw_sigma_deg": None if math.isnan(self.yaw_sigma_deg) else self.yaw_sigma_deg,
                "tracking": self.tracking or None, "pose_method": self.pose_method or None,
                "timings": dict(self.timings), "assumed": list(self.assumed),
                "error_traceback": self.error_traceback or None}


def semi_major_sigma(covariance: np.ndarray) -> float:
    """The larger semi-axis (metres) of the 1-sigma ellipse of a horizontal covariance (2, 2; m^2)."""
    return float(math.sqrt(max(float(np.linalg.eigvalsh(np.asarray(covariance, float))[-1]), 0.0)))


def failed(query_id: str, reason: str, **extra: Any) -> Localisation:
    """A failed localisation with its reason."""
    return Localisation(query_id=query_id, success=False, reason=reason, **extra)


__all__ = ["GnssFix", "Truth", "Query", "QueryError", "Candidate", "Correspondences", "EdgeEstimate", "Localisation",
           "failed", "semi_major_sigma",
           "ImageInput"]
