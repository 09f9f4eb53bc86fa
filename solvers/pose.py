"""Rigid poses and rotation/translation error measures.

Convention (COLMAP's): a ``Pose(R, t)`` maps world points into the camera frame, ``x_cam = R @ X + t``; the camera
frame has x right, y down, z forward. ``a @ b`` composes: ``(a @ b).transform(X) == a.transform(b.transform(X))``, so
``cam1_from_cam0 @ cam0_from_world == cam1_from_world``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from solvers.errors import SolverInputError

# Weights of PEnG's rotational score over the [X, Y, Z] axes of the body frame defined below: pitch, roll, yaw.
PENG_ROTATION_WEIGHTS = (1.0, 0.25, 1.0)

# Camera frame (x right, y down, z forward) -> body frame (x right, y forward, z up). In the body frame a rotation
# about X is pitch, about Y (the viewing direction) roll, about Z (up) yaw. The paper weights [X, Y, Z] by
# [1, 0.25, 1] "as roll has a smaller impact"; this is the only axis labelling in which the down-weighted Y axis is
# roll, so it is the reading we implement.
_CAM_TO_BODY = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def _as_rotation(R: np.ndarray, name: str = "R") -> np.ndarray:
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        raise SolverInputError(f"{name} must be a 3x3 rotation matrix, got shape {R.shape}")
    if not np.all(np.isfinite(R)):
        raise SolverInputError(f"{name} contains non-finite values")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise SolverInputError(f"{name} is not a proper rotation (R R^T != I or det(R) < 0)")
    return R


def _as_vector3(v: np.ndarray, name: str) -> np.ndarray:
    v = np.asarray(v, dtype=float).reshape(-1)
    if v.shape != (3,):
        raise SolverInputError(f"{name} must have 3 elements, got shape {np.shape(v)}")
    if not np.all(np.isfinite(v)):
        raise SolverInputError(f"{name} contains non-finite values: {v.tolist()}")
    return v


@dataclass(frozen=True)
class Pose:
    """World-to-camera rigid transform: ``x_cam = R @ X + t``. R (3, 3), t (3,)."""

    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        R = _as_rotation(self.R)
        # Re-orthonormalise so that products of many poses do not drift away from SO(3).
        u, _, vt = np.linalg.svd(R)
        object.__setattr__(self, "R", u @ vt)
        object.__setattr__(self, "t", _as_vector3(self.t, "t"))

    @classmethod
    def identity(cls) -> "Pose":
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_center(cls, R: np.ndarray, C: np.ndarray) -> "Pose":
        """From the world-to-camera rotation R and the camera centre C in world coordinates (t = -R C)."""
        R = _as_rotation(R)
        return cls(R, -R @ _as_vector3(C, "C"))

    @classmethod
    def from_matrix(cls, T: np.ndarray) -> "Pose":
        """From a 4x4 (or 3x4) world-to-camera matrix."""
        T = np.asarray(T, dtype=float)
        if T.shape not in ((4, 4), (3, 4)):
            raise SolverInputError(f"T must be 4x4 or 3x4, got shape {T.shape}")
        return cls(T[:3, :3], T[:3, 3])

    @classmethod
    def from_rvec(cls, rvec: np.ndarray, tvec: np.ndarray) -> "Pose":
        """From an axis-angle vector (radians, as OpenCV's rvec) and a translation."""
        return cls(Rotation.from_rotvec(_as_vector3(rvec, "rvec")).as_matrix(), tvec)

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, (3,)."""
        return -self.R.T @ self.t

    @property
    def rvec(self) -> np.ndarray:
        """Axis-angle rotation (3,), radians, as OpenCV's rvec."""
        return Rotation.from_matrix(self.R).as_rotvec()

    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous world-to-camera matrix."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T

    def inverse(self) -> "Pose":
        return Pose(self.R.T, -self.R.T @ self.t)

    def __matmul__(self, other: "Pose") -> "Pose":
        if not isinstance(other, Pose):
            return NotImplemented
        return Pose(self.R @ other.R, self.R @ other.t + self.t)

    def transform(self, points: np.ndarray) -> np.ndarray:
        """Apply to points (N, 3) -> (N, 3)."""
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        return p @ self.R.T + self.t

    def to_dict(self) -> dict:
        return {"R": self.R.tolist(), "t": self.t.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Pose":
        return cls(np.array(d["R"]), np.array(d["t"]))

    def __eq__(self, other: object) -> bool:  # dataclass eq on arrays is ambiguous; compare exactly
        return isinstance(other, Pose) and np.array_equal(self.R, other.R) and np.array_equal(self.t, other.t)

    __hash__ = None  # mutable numpy members: not hashable


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle between two rotations (degrees, [0, 180])."""
    R = _as_rotation(R_a, "R_a") @ _as_rotation(R_b, "R_b").T
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return math.degrees(math.acos(cos))


def translation_direction_error_deg(t_a: np.ndarray, t_b: np.ndarray) -> float:
    """Angle between two translation directions (degrees, [0, 180]); NaN when either is zero."""
    a, b = _as_vector3(t_a, "t_a"), _as_vector3(t_b, "t_b")
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        return float("nan")
    return math.degrees(math.acos(np.clip(a @ b / (na * nb), -1.0, 1.0)))


def rotation_to_pitch_roll_yaw_deg(R_delta: np.ndarray) -> np.ndarray:
    """Split a camera-frame rotation into (pitch, roll, yaw) degrees about the body axes (X right, Y forward, Z up).

    Intrinsic Z-X-Y order: yaw about up first, then pitch about the rotated right axis, then roll about the viewing
    direction - the heading-pitch-roll order used for vehicles, which keeps yaw and pitch well defined for the small
    rolls of road cameras. Returns (3,) = [X, Y, Z] = [pitch, roll, yaw].
    """
    B = _CAM_TO_BODY @ _as_rotation(R_delta, "R_delta") @ _CAM_TO_BODY.T
    yaw, pitch, roll = Rotation.from_matrix(B).as_euler("ZXY", degrees=True)
    return np.array([pitch, roll, yaw])


def weighted_rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray,
                                weights: tuple[float, float, float] = PENG_ROTATION_WEIGHTS) -> float:
    """PEnG's rotational score between two world-to-camera rotations (degrees).

    The relative rotation R_a R_b^T is split into [pitch, roll, yaw] (see ``rotation_to_pitch_roll_yaw_deg``) and the
    weighted Euclidean norm ``sqrt(sum((w_i * angle_i)^2))`` is returned, with weights [1, 0.25, 1] over [X, Y, Z]
    by default. The paper calls it a "3-DoF summed euclidean distance" without a formula; this reading keeps it
    equal to the plain angle for a pure yaw or pitch error and discounts roll four-fold.
    """
    angles = rotation_to_pitch_roll_yaw_deg(_as_rotation(R_a, "R_a") @ _as_rotation(R_b, "R_b").T)
    w = np.asarray(weights, dtype=float)
    if w.shape != (3,):
        raise SolverInputError(f"weights must have 3 elements [X, Y, Z], got {weights}")
    return float(np.linalg.norm(w * angles))
