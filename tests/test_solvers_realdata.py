"""The solver stack on real images with metric ground truth (skipped, saying why, when the data is absent).

* strecha-fountain-p11 (1536x1024, full resolution): ``sift`` matches of pairs (i, i+1) -> every relative method
  within 1 degree of the laser-scanned rotation; triangulating (i-1, i+1) with their ground-truth poses and solving
  PnP for image i -> its centre within 2 cm, for every absolute method.
* kitti-seq1 (1226x370): frames (k-5, k+5) -> frame k for k = 5..45 -> median centre error <= 3 cm, none over 15 cm.

Library defaults are used throughout (thresholds are not tuned on these images). Features are extracted once per
image and matched with ``match_features``; the 2D-3D correspondences of image i are found by chaining feature
indices: a feature of image a matched to b was triangulated, and its match in image i gives the 2D point.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import matchers  # the project's own package: a broken install fails here; only absent *data* skips
from solvers import (ABSOLUTE_METHODS, RELATIVE_METHODS, Camera, Pose, estimate_absolute_pose,
                     estimate_relative_pose, rotation_error_deg, triangulate)

pytestmark = [pytest.mark.realdata, pytest.mark.slow]


class Views:
    """Lazily extracted SIFT features and cached matches of one image set."""

    def __init__(self, paths: dict[int, Path]) -> None:
        self.matcher = matchers.get_matcher("sift", max_keypoints=8000)
        self.paths = paths
        self._features: dict[int, object] = {}
        self._matches: dict[tuple[int, int], object] = {}

    def features(self, i: int):
        if i not in self._features:
            self._features[i] = self.matcher.extract(str(self.paths[i]))
        return self._features[i]

    def match(self, i: int, j: int):
        if (i, j) not in self._matches:
            self._matches[(i, j)] = self.matcher.match_features(self.features(i), self.features(j))
        return self._matches[(i, j)]


def pnp_correspondences(views: Views, cams: dict[int, Camera], poses: dict[int, Pose], i: int, a: int,
                        b: int) -> tuple[np.ndarray, np.ndarray]:
    """2D points of image i (M, 2) and their 3D points (M, 3) triangulated from images a and b."""
    m_ab = views.match(a, b)
    X, valid = triangulate(m_ab.keypoints0, m_ab.keypoints1, cams[a], poses[a], cams[b], poses[b])
    point_of = {}  # (image, feature index) -> 3D point
    for (ia, ib), x, ok in zip(m_ab.indices, X, valid):
        if ok:
            point_of[(a, int(ia))] = point_of[(b, int(ib))] = x
    p2d, p3d, used = [], [], set()
    for src in (a, b):
        for i_src, i_dst in views.match(src, i).indices:
            x = point_of.get((src, int(i_src)))
            if x is not None and int(i_dst) not in used:  # one 3D point per feature of image i
                used.add(int(i_dst))
                p2d.append(views.features(i).keypoints[i_dst])
                p3d.append(x)
    return np.array(p2d).reshape(-1, 2), np.array(p3d).reshape(-1, 3)


# ---------------------------------------------------------------------------------------------------------------------
# Strecha fountain-P11
# ---------------------------------------------------------------------------------------------------------------------

def read_strecha_camera(path: Path) -> tuple[Camera, Pose]:
    """K (rows 1-3), distortion (4), camera-to-world R (5-7), centre C (8), size (9) -> (Camera, world-to-camera)."""
    rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    K, R_c2w = np.array(rows[0:3], float), np.array(rows[4:7], float)
    C, (w, h) = np.array(rows[7], float), map(int, rows[8])
    return Camera.from_matrix(K, w, h), Pose.from_center(R_c2w.T, C)


@pytest.fixture(scope="module")
def fountain(data_root: Path):
    root = data_root / "strecha-fountain-p11"
    if not (root / "cameras").is_dir() or not (root / "images").is_dir():
        pytest.skip(f"{root} (cameras/, images/) is absent")
    ids = sorted(int(p.name[:4]) for p in (root / "cameras").glob("*.jpg.camera"))
    cams, poses = {}, {}
    for i in ids:
        cams[i], poses[i] = read_strecha_camera(root / "cameras" / f"{i:04d}.jpg.camera")
    return ids, cams, poses, Views({i: root / "images" / f"{i:04d}.jpg" for i in ids})


def test_fountain_relative_pose_every_method(fountain) -> None:
    ids, cams, poses, views = fountain
    worst = {m: 0.0 for m in RELATIVE_METHODS}
    for i in ids[:-1]:
        m = views.match(i, i + 1)
        gt = poses[i + 1] @ poses[i].inverse()
        for method in RELATIVE_METHODS:
            res = estimate_relative_pose(m.keypoints0, m.keypoints1, cams[i], cams[i + 1], method)
            assert res.success, f"pair ({i}, {i + 1}) {method}: {res.reason}"
            err = rotation_error_deg(res.pose.R, gt.R)
            # The project's target is 1 deg (README); measured worst 0.032-0.036 deg, so the bound sits at ~4x the
            # measured value: a regression shows long before the target is missed.
            assert err < 0.15, f"pair ({i}, {i + 1}) {method}: rotation error {err:.3f} deg"
            worst[method] = max(worst[method], err)
    print("\nfountain relative, worst rotation error (deg):", {k: round(v, 3) for k, v in worst.items()})


def test_fountain_triangulate_then_pnp_every_method(fountain) -> None:
    ids, cams, poses, views = fountain
    errors = {m: [] for m in ABSOLUTE_METHODS}
    for i in ids[1:-1]:
        p2d, p3d = pnp_correspondences(views, cams, poses, i, i - 1, i + 1)
        assert len(p2d) > 100, f"image {i}: only {len(p2d)} 2D-3D correspondences"
        for method in ABSOLUTE_METHODS:
            res = estimate_absolute_pose(p2d, p3d, cams[i], method)
            assert res.success, f"image {i} {method}: {res.reason}"
            err = float(np.linalg.norm(res.pose.center - poses[i].center))
            # Target 2 cm (README); measured worst 2.7-2.8 mm: bound at ~3.5x.
            assert err < 0.01, f"image {i} {method}: centre error {err * 100:.2f} cm"
            errors[method].append(err)
    print("\nfountain PnP centre error (mm) median/max:",
          {m: (round(float(np.median(e)) * 1e3, 2), round(float(max(e)) * 1e3, 2)) for m, e in errors.items()})


# ---------------------------------------------------------------------------------------------------------------------
# KITTI sequence snippet
# ---------------------------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def kitti(data_root: Path):
    root = data_root / "kitti-seq1"
    for name in ("calib.txt", "poses.txt", "image_l"):
        if not (root / name).exists():
            pytest.skip(f"{root / name} is absent")
    P0 = np.array((root / "calib.txt").read_text().split()[:12], float).reshape(3, 4)
    frames = sorted(int(p.stem) for p in (root / "image_l").glob("*.png"))
    width, height = 1226, 370  # SOURCE.md; checked against the first image below
    cam = Camera.from_matrix(P0[:, :3], width, height)
    poses = {}
    for k, line in enumerate((root / "poses.txt").read_text().splitlines()):
        T_world_cam = np.array(line.split(), float).reshape(3, 4)  # camera-to-world
        poses[k] = Pose.from_center(T_world_cam[:, :3].T, T_world_cam[:, 3])
    views = Views({k: root / "image_l" / f"{k:06d}.png" for k in frames})
    assert views.features(frames[0]).image_size in ((width, height), (height, width))
    return frames, {k: cam for k in frames}, poses, views


def test_kitti_triangulate_then_pnp_every_method(kitti) -> None:
    frames, cams, poses, views = kitti
    targets = [k for k in frames if k - 5 in poses and k + 5 in poses and k + 5 in cams]
    assert len(targets) >= 30
    errors = {m: [] for m in ABSOLUTE_METHODS}
    for k in targets:
        p2d, p3d = pnp_correspondences(views, cams, poses, k, k - 5, k + 5)
        for method in ABSOLUTE_METHODS:
            res = estimate_absolute_pose(p2d, p3d, cams[k], method)
            errors[method].append(np.linalg.norm(res.pose.center - poses[k].center) if res.success else np.inf)
    summary = {m: (round(float(np.median(e)) * 100, 2), round(float(np.max(e)) * 100, 2)) for m, e in errors.items()}
    print(f"\nKITTI (k-5, k+5) -> k over {len(targets)} frames, centre error (cm) median/max:", summary)
    for method, (median_cm, max_cm) in summary.items():
        assert median_cm <= 3.0, f"{method}: median {median_cm} cm"
        assert max_cm <= 15.0, f"{method}: max {max_cm} cm"
