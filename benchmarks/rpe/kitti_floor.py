"""Is KITTI's ground truth the floor? Epipolar residuals of the cached SIFT matches of each reference pair under the
ground-truth relative pose against under the relative pose re-estimated from the same matches.

    python -m benchmarks.rpe.kitti_floor [--cache runs/rpe/full/cache] [--data-root ../shared/data]

If the measured cameras were exact, the two medians would agree (the estimate can only overfit slightly); a ground
truth that is off shows up as larger residuals under it, and as a rotation / direction disagreement between the two.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from benchmarks.rpe.datasets import default_data_root, load_kitti
from benchmarks.rpe.methods import MatcherSpec, MatchProvider
from benchmarks.rpe.metrics import relative_pose_errors
from solvers import Camera, Pose, estimate_relative_pose


def sampson_px(kp0: np.ndarray, kp1: np.ndarray, cam0: Camera, cam1: Camera, rel: Pose) -> np.ndarray:
    """Sampson distance (pixels, approx.) of matches (N, 2) each under cam1_from_cam0 = rel."""
    t = rel.t / np.linalg.norm(rel.t)
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ rel.R
    F = np.linalg.inv(cam1.K).T @ E @ np.linalg.inv(cam0.K)
    x0 = np.c_[kp0, np.ones(len(kp0))]
    x1 = np.c_[kp1, np.ones(len(kp1))]
    Fx0, Ftx1 = x0 @ F.T, x1 @ F
    num = np.sum(x1 * Fx0, axis=1)
    return np.abs(num) / np.sqrt(Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, default=Path("runs/rpe/full/cache"))
    ap.add_argument("--data-root", type=Path, default=default_data_root())
    args = ap.parse_args(argv)
    ds = load_kitti(args.data_root)
    prov = MatchProvider(MatcherSpec("sift", "sift"), args.cache / ds.notes["cache"])
    views = {v.name: v for it in ds.items for v in (it.query, *it.refs)}
    pairs = list(dict.fromkeys((it.refs[0].name, it.refs[1].name) for it in ds.items))
    prov.prepare(views, pairs)
    print("| reference pair | matches | inliers | median Sampson px, GT pose | re-estimated | rot / dir disagreement deg |")
    print("|---|---|---|---|---|---|")
    for a, b in pairs:
        va, vb = views[a], views[b]
        m = prov.get(a, b)
        est = estimate_relative_pose(m.keypoints0, m.keypoints1, va.camera, vb.camera, "pycolmap", seed=0)
        gt = vb.true_pose @ va.true_pose.inverse()
        inl = est.inliers
        r_gt = np.median(sampson_px(m.keypoints0[inl], m.keypoints1[inl], va.camera, vb.camera, gt))
        r_est = np.median(sampson_px(m.keypoints0[inl], m.keypoints1[inl], va.camera, vb.camera, est.pose))
        rot, d = relative_pose_errors(est.pose, gt)
        print(f"| {a[-10:-4]}-{b[-10:-4]} | {len(m)} | {int(inl.sum())} | {r_gt:.3f} | {r_est:.3f} | "
              f"{rot:.3f} / {d:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
