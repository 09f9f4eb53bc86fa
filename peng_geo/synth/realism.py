"""Measuring how hard the synthetic imagery is for a matcher: SIFT matches between two views and which of them
agree with the exact ground truth.

A match is *correct* when the first view's keypoint, lifted to 3D with the rendered depth and projected into the
second view with the true poses, lands within ``px`` pixels of the matched keypoint (a stronger test than the
epipolar distance, which repeated windows along a street row can pass by accident). Both are reported.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from solvers import Camera, Pose


@dataclass(frozen=True)
class MatchStats:
    """Counts for one image pair: ratio-test matches, those within ``px`` of the true reprojection, and those within
    ``px`` of the true epipolar line."""

    matches: int
    correct: int
    epipolar_ok: int

    @property
    def ratio(self) -> float:
        return self.correct / self.matches if self.matches else 0.0


def sift_matches(img1: np.ndarray, img2: np.ndarray, n_features: int = 4000,
                 ratio: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV SIFT + brute-force L2 + Lowe's ratio test. RGB uint8 images -> matched pixels (M, 2), (M, 2)."""
    sift = cv2.SIFT_create(nfeatures=n_features)
    g1, g2 = (cv2.cvtColor(i, cv2.COLOR_RGB2GRAY) for i in (img1, img2))
    k1, d1 = sift.detectAndCompute(g1, None)
    k2, d2 = sift.detectAndCompute(g2, None)
    if d1 is None or d2 is None or len(k1) < 2 or len(k2) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2)
    good = [m for m, n in (p for p in pairs if len(p) == 2) if m.distance < ratio * n.distance]
    p1 = np.array([k1[m.queryIdx].pt for m in good]).reshape(-1, 2)
    p2 = np.array([k2[m.trainIdx].pt for m in good]).reshape(-1, 2)
    return p1, p2


def fundamental(cam1: Camera, pose1: Pose, cam2: Camera, pose2: Pose) -> np.ndarray:
    """F (3, 3) with x2^T F x1 = 0 for world-to-camera poses pose1, pose2."""
    R = pose2.R @ pose1.R.T
    t = pose2.t - R @ pose1.t
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(cam2.K).T @ tx @ R @ np.linalg.inv(cam1.K)


def epipolar_distance(F: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    """Symmetric point-to-epipolar-line distance (M,) in pixels."""
    x1 = np.hstack([p1, np.ones((len(p1), 1))])
    x2 = np.hstack([p2, np.ones((len(p2), 1))])
    l2 = x1 @ F.T
    l1 = x2 @ F
    num = np.abs(np.sum(x2 * l2, axis=1))
    return 0.5 * num * (1 / np.hypot(l2[:, 0], l2[:, 1]) + 1 / np.hypot(l1[:, 0], l1[:, 1]))


def reprojection_error(p1: np.ndarray, p2: np.ndarray, depth1: np.ndarray, cam1: Camera, pose1: Pose,
                       cam2: Camera, pose2: Pose) -> np.ndarray:
    """Pixel distance (M,) between p2 and p1 lifted with ``depth1`` (H, W) (range along the ray, metres) and
    projected into view 2; inf where the depth is unknown (sky) or the point falls behind camera 2."""
    rays = cam1.unproject(p1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    best = np.full(len(p1), np.inf)
    # A keypoint on a depth edge may take its depth from either side: try the 3 x 3 neighbourhood's depths.
    for du in (-1, 0, 1):
        for dv in (-1, 0, 1):
            u = np.clip(np.round(p1[:, 0]).astype(int) + du, 0, depth1.shape[1] - 1)
            v = np.clip(np.round(p1[:, 1]).astype(int) + dv, 0, depth1.shape[0] - 1)
            r = depth1[v, u].astype(float)
            fin = np.isfinite(r)
            X_cam1 = rays * np.where(fin, r, 1.0)[:, None]
            X = (X_cam1 - pose1.t) @ pose1.R                       # R^T (x - t)
            proj = cam2.project(X @ pose2.R.T + pose2.t)
            err = np.linalg.norm(proj - p2, axis=1)
            best = np.minimum(best, np.where(fin & np.isfinite(err), err, np.inf))
    return best


def match_stats(img1: np.ndarray, depth1: np.ndarray, cam1: Camera, pose1: Pose, img2: np.ndarray, cam2: Camera,
                pose2: Pose, px: float = 3.0) -> MatchStats:
    """SIFT-match two views and count the matches the ground truth confirms (see the module doc)."""
    p1, p2 = sift_matches(img1, img2)
    if len(p1) == 0:
        return MatchStats(0, 0, 0)
    err = reprojection_error(p1, p2, depth1, cam1, pose1, cam2, pose2)
    epi = epipolar_distance(fundamental(cam1, pose1, cam2, pose2), p1, p2)
    return MatchStats(len(p1), int(np.sum(err < px)), int(np.sum(epi < px)))
