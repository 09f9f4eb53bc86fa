"""Result values of the pose solvers.

Every solver returns one of these instead of raising on bad geometry: ``success`` False comes with ``pose`` None and
a ``reason`` that says what went wrong, so a batch never dies on one hard pair and a caller never receives a silent
fallback pose.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from solvers.camera import Camera
from solvers.pose import Pose


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@dataclass(frozen=True)
class _PoseResult:
    """Fields shared by every pose result.

    success: whether a pose was found that passed every check.
    pose: the estimated Pose, or None on failure.
    inliers: (N,) bool, one flag per input correspondence (False for dropped non-finite rows).
    reason: '' on success, otherwise a sentence saying why no pose was returned.
    runtime_s: wall-clock seconds of the whole call (validation, back end, post-checks).
    method: the back end's registry name, e.g. 'opencv-magsac'.
    diagnostics: extra numbers about the estimate (e.g. 'median_parallax_deg' for relative pose).
    """

    success: bool
    pose: Pose | None
    inliers: np.ndarray
    reason: str
    runtime_s: float
    method: str
    diagnostics: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        mask = np.asarray(self.inliers, dtype=bool).reshape(-1)
        object.__setattr__(self, "inliers", mask)
        if self.success and self.pose is None:
            raise ValueError("a successful result needs a pose")
        if not self.success and (self.pose is not None or not self.reason):
            raise ValueError("a failed result has pose None and a non-empty reason")

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())

    def __bool__(self) -> bool:
        return self.success


@dataclass(frozen=True)
class RelativePoseResult(_PoseResult):
    """Relative pose of camera1 with respect to camera0: ``x_cam1 = R @ x_cam0 + t`` with ``|t| = 1``.

    The scale of ``t`` is unobservable from two views, so it is fixed to one.
    """

    @property
    def essential_matrix(self) -> np.ndarray | None:
        """E (3, 3) = [t]x R, with ``x1_n^T E x0_n = 0`` for normalised image coordinates; None on failure."""
        if self.pose is None:
            return None
        return _skew(self.pose.t) @ self.pose.R

    def fundamental_matrix(self, camera0: Camera, camera1: Camera) -> np.ndarray | None:
        """F (3, 3) = K1^-T E K0^-1 in OpenCV pixels (``x1^T F x0 = 0``), unit Frobenius norm; None on failure."""
        E = self.essential_matrix
        if E is None:
            return None
        F = np.linalg.inv(camera1.K).T @ E @ np.linalg.inv(camera0.K)
        return F / np.linalg.norm(F)


@dataclass(frozen=True)
class AbsolutePoseResult(_PoseResult):
    """World-to-camera pose of one camera from 2D-3D correspondences (metric when the 3D points are)."""
