"""Median runtime and accuracy of every relative and absolute pose back end on the same correspondences.

    python -m benchmarks.solvers_speed                 # synthetic scene, plus fountain-P11 SIFT matches if present
    python -m benchmarks.solvers_speed --repeats 50 --points 2000 --no-real

Synthetic: random points 6-15 m in front of two 800x600 cameras (f 600 / 750 px), 1.5 m baseline, 0.5 px noise,
25 % outliers; the absolute problem uses the true 3D points and a third camera. Real (optional): SIFT matches of
fountain-P11 images (4, 5) for relative pose and (3, 5) triangulated with ground-truth poses -> image 4 for PnP.
Every back end sees the same arrays; the seed changes per repeat.
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from solvers import (ABSOLUTE_METHODS, RELATIVE_METHODS, Camera, Pose, estimate_absolute_pose,
                     estimate_relative_pose, rotation_error_deg, translation_direction_error_deg, triangulate)

CAM0 = Camera(600.0, 600.0, 399.5, 299.5, 800, 600)
CAM1 = Camera(750.0, 740.0, 405.0, 290.0, 800, 600)


def synthetic(n: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    X = rng.uniform([-4.0, -3.0, 6.0], [4.0, 3.0, 15.0], (n, 3))
    pose1 = Pose.from_center(Rotation.from_rotvec([0.05, 0.2, -0.03]).as_matrix(), [1.2, 0.3, 0.8])
    pose2 = Pose.from_center(Rotation.from_rotvec([-0.1, 0.1, 0.05]).as_matrix(), [0.5, -0.2, 0.4])
    k0 = CAM0.project(X) + rng.normal(0, 0.5, (n, 2))
    k1 = CAM1.project(pose1.transform(X)) + rng.normal(0, 0.5, (n, 2))
    k2 = CAM1.project(pose2.transform(X)) + rng.normal(0, 0.5, (n, 2))
    for k in (k1, k2):
        out = rng.random(n) < 0.25
        k[out] = rng.uniform([0, 0], [800, 600], (int(out.sum()), 2))
    return {"rel": (k0, k1, CAM0, CAM1, pose1), "abs": (k2, X, CAM1, pose2)}


def read_strecha_camera(path: Path) -> tuple[Camera, Pose]:
    """K (rows 1-3), distortion (4), camera-to-world R (5-7), centre C (8), size (9) -> (Camera, world-to-camera)."""
    rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    K, R_c2w, C = np.array(rows[0:3], float), np.array(rows[4:7], float), np.array(rows[7], float)
    return Camera.from_matrix(K, int(rows[8][0]), int(rows[8][1])), Pose.from_center(R_c2w.T, C)


def fountain(data_root: Path) -> dict | None:
    root = data_root / "strecha-fountain-p11"
    if not root.is_dir():
        return None
    try:
        from matchers import get_matcher
    except ImportError:
        return None
    cams, poses = {}, {}
    for i in (3, 4, 5):
        cams[i], poses[i] = read_strecha_camera(root / "cameras" / f"{i:04d}.jpg.camera")
    m = get_matcher("sift", max_keypoints=8000)
    f = {i: m.extract(str(root / "images" / f"{i:04d}.jpg")) for i in (3, 4, 5)}
    m45, m35, m34 = m.match_features(f[4], f[5]), m.match_features(f[3], f[5]), m.match_features(f[3], f[4])
    X, valid = triangulate(m35.keypoints0, m35.keypoints1, cams[3], poses[3], cams[5], poses[5])
    point_of = {int(a): x for (a, _), x, ok in zip(m35.indices, X, valid) if ok}
    pairs = [(f[4].keypoints[b], point_of[int(a)]) for a, b in m34.indices if int(a) in point_of]
    p2d, p3d = np.array([p for p, _ in pairs]), np.array([x for _, x in pairs])
    return {"rel": (m45.keypoints0, m45.keypoints1, cams[4], cams[5], poses[5] @ poses[4].inverse()),
            "abs": (p2d, p3d, cams[4], poses[4])}


def bench_relative(k0, k1, cam0, cam1, gt: Pose, repeats: int) -> list[tuple]:
    rows = []
    for method in RELATIVE_METHODS:
        estimate_relative_pose(k0, k1, cam0, cam1, method)  # warm-up: lazy imports, first-call allocations
        times, rot, trans, inl = [], [], [], []
        for r in range(repeats):
            res = estimate_relative_pose(k0, k1, cam0, cam1, method, seed=r)
            times.append(res.runtime_s)
            rot.append(rotation_error_deg(res.pose.R, gt.R) if res.success else np.inf)
            trans.append(translation_direction_error_deg(res.pose.t, gt.t) if res.success else np.inf)
            inl.append(res.num_inliers)
        rows.append((method, np.median(times) * 1e3, np.median(rot), np.median(trans), int(np.median(inl))))
    return rows


def bench_absolute(p2d, p3d, cam, gt: Pose, repeats: int) -> list[tuple]:
    rows = []
    for method in ABSOLUTE_METHODS:
        estimate_absolute_pose(p2d, p3d, cam, method)
        times, rot, centre, inl = [], [], [], []
        for r in range(repeats):
            res = estimate_absolute_pose(p2d, p3d, cam, method, seed=r)
            times.append(res.runtime_s)
            rot.append(rotation_error_deg(res.pose.R, gt.R) if res.success else np.inf)
            centre.append(np.linalg.norm(res.pose.center - gt.center) * 1e3 if res.success else np.inf)
            inl.append(res.num_inliers)
        rows.append((method, np.median(times) * 1e3, np.median(rot), np.median(centre), int(np.median(inl))))
    return rows


def report(title: str, n: int, rel: list[tuple], ab: list[tuple]) -> None:
    print(f"\n## {title}: {n} 2D-2D correspondences (relative pose)")
    print(f"{'relative method':<16}{'median ms':>10}{'rot err deg':>13}{'t dir err deg':>15}{'inliers':>9}")
    for name, ms, r, t, k in rel:
        print(f"{name:<16}{ms:>10.2f}{r:>13.3f}{t:>15.3f}{k:>9d}")
    print(f"{'absolute method':<16}{'median ms':>10}{'rot err deg':>13}{'centre err mm':>15}{'inliers':>9}")
    for name, ms, r, c, k in ab:
        print(f"{name:<16}{ms:>10.2f}{r:>13.3f}{c:>15.2f}{k:>9d}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20, help="runs per back end (median reported)")
    parser.add_argument("--points", type=int, default=1000, help="synthetic correspondences")
    parser.add_argument("--data-root", type=Path,
                        default=Path(os.environ.get("PENG_GEO_DATA", Path(__file__).resolve().parents[2] / "shared"
                                                    / "data")))
    parser.add_argument("--no-real", action="store_true", help="skip the fountain-P11 SIFT matches")
    args = parser.parse_args(argv)
    import cv2
    print(f"OpenCV {cv2.__version__}, threads: cv2 {cv2.getNumThreads()}; median of {args.repeats} runs, "
          f"library default options (relative 1 px, absolute 4 px)")
    s = synthetic(args.points)
    report("synthetic", args.points, bench_relative(*s["rel"], args.repeats), bench_absolute(*s["abs"], args.repeats))
    if not args.no_real:
        start = time.perf_counter()
        real = fountain(args.data_root)
        if real is None:
            print(f"\n(fountain-P11 skipped: {args.data_root / 'strecha-fountain-p11'} or matchers unavailable)")
        else:
            print(f"\n(fountain SIFT extraction + matching: {time.perf_counter() - start:.1f} s, not timed below)")
            report("fountain-P11 SIFT, pair (4, 5); PnP of 4 from (3, 5)", len(real["rel"][0]),
                   bench_relative(*real["rel"], args.repeats), bench_absolute(*real["abs"], args.repeats))


if __name__ == "__main__":
    main()
