"""Pinhole camera intrinsics.

Pixel convention (OpenCV): the centre of the top-left pixel is (0, 0); the image spans [-0.5, W - 0.5] horizontally.
pycolmap uses (0.5, 0.5) for that pixel centre; the +0.5 conversion happens only in ``solvers._pycolmap``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from solvers.errors import SolverInputError


@dataclass(frozen=True)
class Camera:
    """A pinhole camera without distortion: focal lengths and principal point in pixels, image size in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy)
        if not all(_is_number(v) for v in (*values, self.width, self.height)):
            raise SolverInputError(f"Camera intrinsics and size must be numbers (not booleans), got fx={self.fx!r}, "
                                   f"fy={self.fy!r}, cx={self.cx!r}, cy={self.cy!r}, size={self.width!r}x"
                                   f"{self.height!r}")
        if not all(math.isfinite(v) for v in values):
            raise SolverInputError(f"Camera intrinsics must be finite, got fx={self.fx}, fy={self.fy}, "
                                   f"cx={self.cx}, cy={self.cy}")
        if self.fx <= 0 or self.fy <= 0:
            raise SolverInputError(f"Camera focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if int(self.width) != self.width or int(self.height) != self.height or self.width <= 0 or self.height <= 0:
            raise SolverInputError(f"Camera size must be positive integers, got {self.width}x{self.height}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        for name in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @classmethod
    def from_matrix(cls, K: np.ndarray, width: int, height: int) -> "Camera":
        """Build from a 3x3 calibration matrix (zero skew required)."""
        K = np.asarray(K, dtype=float)
        if K.shape != (3, 3):
            raise SolverInputError(f"K must be a 3x3 matrix, got shape {K.shape}")
        if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]) or not np.allclose(K[2], [0, 0, 1]):
            raise SolverInputError(f"K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got {K.tolist()}")
        return cls(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height)

    @classmethod
    def from_fov(cls, hfov_deg: float, width: int, height: int) -> "Camera":
        """Square pixels, principal point at the image centre, horizontal field of view ``hfov_deg`` (0, 180)."""
        if not _is_number(hfov_deg) or not 0.0 < hfov_deg < 180.0:
            raise SolverInputError(f"hfov_deg must be a number in (0, 180), got {hfov_deg!r}")
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(f, f, (width - 1) / 2.0, (height - 1) / 2.0, width, height)

    @property
    def K(self) -> np.ndarray:
        """The 3x3 calibration matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.width / (2.0 * self.fx)))

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return self.width, self.height

    def scaled(self, width: int, height: int) -> "Camera":
        """The same camera for the image resized to ``width`` x ``height`` (pixel-centre rule c' = (c+0.5)s - 0.5)."""
        sx, sy = width / self.width, height / self.height
        return Camera(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
                      width, height)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Project camera-frame points (N, 3) to pixels (N, 2). Points with z <= 0 give non-finite pixels."""
        p = np.asarray(points_cam, dtype=float).reshape(-1, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(p[:, 2] > 0, p[:, 2], np.nan)
            return np.stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy], axis=1)

    def unproject(self, pixels: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) -> camera-frame rays (N, 3) with z = 1 (not unit length)."""
        uv = np.asarray(pixels, dtype=float).reshape(-1, 2)
        return np.stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy,
                         np.ones(len(uv))], axis=1)

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width,
                "height": self.height}

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        return cls(d["fx"], d["fy"], d["cx"], d["cy"], d["width"], d["height"])


def _is_number(value: object) -> bool:
    """A Python or numpy int / float, not a bool (``True`` is an int to Python, but never a focal length)."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
