"""What the pose adjustments measure, and how accurate it is: one definition shared by the per-edge adjustment of the
precompute (:mod:`peng_geo.references.priors`) and the city-wide one of ``peng-geo refine``
(:mod:`peng_geo.refine.core`), which are the same problem (:mod:`peng_geo.references.adjustment`).

* :class:`MetadataAccuracy`: the 1-sigma accuracy of the references' stored positions and yaws, and the one rule
  that decides it (configured, else declared by the graph's metadata, else typical GNSS / compass figures);
* :class:`RelativeAccuracy`: the accuracy of a measured relative pose (rotation, translation direction);
* :class:`RelativeObservation`: one measured relative pose between two reference views;
* :class:`ScaleObservation`: one measured spacing ratio of three consecutive references.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from peng_geo.references.views import View
from solvers import Pose


@dataclass(frozen=True)
class MetadataAccuracy:
    """1-sigma accuracy of the references' metadata: horizontal position (metres, per axis), yaw (degrees) and the
    photos' pitch and roll (``attitude_sigma_deg``; None: not stated, taken as the yaw's, :attr:`tilt_sigma_deg`; a
    camera's own ``NodeCamera.attitude_sigma_deg`` overrides it). The defaults are typical consumer GNSS and compass
    figures, used when neither the configuration nor the graph says. Zero means exact metadata: nothing to adjust."""

    position_sigma_m: float = 1.5
    yaw_sigma_deg: float = 2.0
    attitude_sigma_deg: float | None = None

    @classmethod
    def resolve(cls, graph_metadata: Mapping[str, Any], position_sigma_m: float | None = None,
                yaw_sigma_deg: float | None = None, attitude_sigma_deg: float | None = None) -> "MetadataAccuracy":
        """The accuracy as configured (a non-None argument), else as the graph's metadata declares it
        (``gnss_sigma_m``, ``yaw_sigma_deg``, ``attitude_sigma_deg``: a refined city declares its refined sigmas),
        else the defaults."""
        default = cls()
        xy = position_sigma_m if position_sigma_m is not None else graph_metadata.get("gnss_sigma_m",
                                                                                       default.position_sigma_m)
        yaw = yaw_sigma_deg if yaw_sigma_deg is not None else graph_metadata.get("yaw_sigma_deg",
                                                                                 default.yaw_sigma_deg)
        tilt = attitude_sigma_deg if attitude_sigma_deg is not None else graph_metadata.get("attitude_sigma_deg")
        return cls(float(xy), float(yaw), None if tilt is None else float(tilt))

    @property
    def tilt_sigma_deg(self) -> float:
        """The pitch and roll sigma (degrees): as stated, else the yaw's."""
        return self.yaw_sigma_deg if self.attitude_sigma_deg is None else self.attitude_sigma_deg

    @property
    def exact(self) -> bool:
        """Whether the metadata is declared exact (either sigma zero): there is nothing to adjust."""
        return self.position_sigma_m <= 0 or self.yaw_sigma_deg <= 0


@dataclass(frozen=True)
class RelativeAccuracy:
    """1-sigma accuracy of a relative pose supported by ``reference_inliers`` inliers: its rotation (degrees, per
    axis) and its translation direction (degrees). A pose with fewer inliers is less certain: its sigmas grow as
    ``sqrt(reference_inliers / inliers)`` (:meth:`sigmas`)."""

    rotation_sigma_deg: float = 0.15
    direction_sigma_deg: float = 0.4
    reference_inliers: int = 100

    def sigmas(self, inliers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rotation sigmas (K,) degrees, direction sigmas (K,) radians) of poses with ``inliers`` (K,)."""
        inl = np.maximum(np.asarray(inliers, float), 1.0)
        factor = np.sqrt(np.maximum(1.0, self.reference_inliers / inl))
        return self.rotation_sigma_deg * factor, math.radians(self.direction_sigma_deg) * factor


@dataclass(frozen=True)
class RelativeObservation:
    """One measured relative pose between views ``view_a`` and ``view_b`` (names), of nodes ``node_a``/``node_b``
    facing ``heading_a``/``heading_b`` (degrees, the store's labels). ``R`` (3, 3) cam_b-from-cam_a; ``direction``
    (3,) unit centre of b in a's frame; ``source`` "edge" or "junction"."""

    view_a: str
    view_b: str
    node_a: int
    node_b: int
    heading_a: float
    heading_b: float
    R: np.ndarray
    direction: np.ndarray
    inliers: int
    source: str

    @classmethod
    def from_pose(cls, va: View, vb: View, relative: Pose, inliers: int, source: str) -> "RelativeObservation":
        """The observation of a solver's relative pose (``x_b = R x_a + t``, any |t|) between views ``va``, ``vb``."""
        R = np.asarray(relative.R, float)
        direction = -(R.T @ np.asarray(relative.t, float))
        direction = direction / max(float(np.linalg.norm(direction)), 1e-12)
        return cls(va.name, vb.name, va.node, vb.node, va.heading_deg, vb.heading_deg, R, direction, int(inliers),
                   source)

    @property
    def pose(self) -> Pose:
        """The relative pose cam_b-from-cam_a with a unit translation (``t = -R direction``)."""
        return Pose(self.R, -(self.R @ self.direction))

    def to_dict(self) -> dict[str, Any]:
        return {"view_a": self.view_a, "view_b": self.view_b, "node_a": self.node_a, "node_b": self.node_b,
                "heading_a": self.heading_a, "heading_b": self.heading_b, "R": self.R.tolist(),
                "direction": self.direction.tolist(), "inliers": self.inliers, "source": self.source}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "RelativeObservation":
        return cls(str(d["view_a"]), str(d["view_b"]), int(d["node_a"]), int(d["node_b"]), float(d["heading_a"]),
                   float(d["heading_b"]), np.array(d["R"], float), np.array(d["direction"], float),
                   int(d["inliers"]), str(d["source"]))


@dataclass(frozen=True)
class ScaleObservation:
    """The measured spacing ratio ``|C_c - C_b| / |C_b - C_a|`` of three consecutive references (nodes ``node_a``,
    ``node_b``, ``node_c`` of one edge, views facing one way) as ``log_ratio``, with its standard error
    ``sigma`` (from the spread of the per-point ratios) and the number of shared points ``points``."""

    node_a: int
    node_b: int
    node_c: int
    log_ratio: float
    sigma: float
    points: int

    def to_dict(self) -> dict[str, Any]:
        return {"node_a": self.node_a, "node_b": self.node_b, "node_c": self.node_c, "log_ratio": self.log_ratio,
                "sigma": self.sigma, "points": self.points}
