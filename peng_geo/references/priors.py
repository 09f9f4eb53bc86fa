"""Pose priors of an edge (the paper's "Pose Priors", computed offline with more RANSAC iterations than online).

For each direction along an edge (facing u -> v, and v -> u) the views of consecutive chain nodes are matched and
their relative pose estimated. The metadata poses of the edge's nodes are then adjusted, all at once, to agree with
those relative poses (rotation and translation direction) and with their own metadata (GNSS position and compass yaw
priors), by robust least squares (``scipy.optimize.least_squares``, soft-L1 loss on residuals in units of their sigma,
so an outlying relative pose costs linearly, not quadratically). Relative geometry cannot remove the offset a drive's
positions share (GNSS errors are correlated along it); it removes the scatter between neighbours, the yaw jitter, and
junction nodes disagreeing with the drive. Metric 3D points are then triangulated between consecutive views with the
adjusted poses; the edge's median rotation per direction is the rotation of the median adjusted heading (all views
are level crops; the paper's zeta_r^E).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from peng_geo.imagery import camera_rotation
from peng_geo.references.store import DIRECTIONS, EdgePrior, PairPrior, ReferenceStore
from peng_geo.references.views import ReferenceError, View, closest_view
from solvers import Pose, estimate_relative_pose, triangulate


@dataclass(frozen=True)
class _Measured:
    """A relative pose between two consecutive views and the matches behind it."""

    direction: str
    view_a: View
    view_b: View
    relative: Pose | None
    inliers: int
    kpts_a: np.ndarray
    kpts_b: np.ndarray
    index: np.ndarray       # (M, 2) keypoint indices of the inlier matches


def chain_headings(store: ReferenceStore, edge: int) -> list[tuple[int, float]]:
    """(node, forward heading) along ``edge`` from u to v; the forward heading faces towards v."""
    g = store.graph
    e = g.edges[edge]
    out = [(e.u, e.bearing_u_deg)]
    for node, along in zip(e.secondary, e.offsets_m):
        out.append((node, g.edge_direction_deg(edge, along)))
    out.append((e.v, (e.bearing_v_deg + 180.0) % 360.0 if math.isfinite(e.bearing_v_deg) else math.nan))
    return out


def chain_views(store: ReferenceStore, edge: int, direction: str) -> list[View]:
    """The views along ``edge`` facing ``direction``, in chain order u -> v (nodes without such a view skipped)."""
    flip = 0.0 if direction == "forward" else 180.0
    views = []
    for node, heading in chain_headings(store, edge):
        if not math.isfinite(heading):
            continue
        v = closest_view(store.views_of(node), (heading + flip) % 360.0, max_diff_deg=45.0)
        if v is not None and (not views or views[-1].name != v.name):
            views.append(v)
    return views


def _measure(store: ReferenceStore, matcher: Any, edge: int) -> tuple[dict[str, list[View]], list[_Measured]]:
    opts = store.config.priors
    views_by_dir, measured = {}, []
    for direction in DIRECTIONS:
        views = chain_views(store, edge, direction)
        views_by_dir[direction] = views
        for va, vb in zip(views[:-1], views[1:]):
            fa, fb = store.features(va), store.features(vb)
            m = matcher.match_features(fa, fb)
            rel = estimate_relative_pose(m.keypoints0, m.keypoints1, va.camera, vb.camera, method=opts.relative_method,
                                         max_error_px=opts.max_error_px, max_iterations=opts.max_iterations,
                                         min_inliers=opts.min_inliers, seed=0)
            keep = rel.inliers if rel.success else np.zeros(len(m), bool)
            measured.append(_Measured(direction, va, vb, rel.pose if rel.success else None, int(keep.sum()),
                                      m.keypoints0[keep], m.keypoints1[keep], m.indices[keep]))
    return views_by_dir, measured


def _adjusted_pose(view: View, correction: np.ndarray) -> Pose:
    """The view's pose with its node's correction (dx, dy metres, dyaw degrees) applied."""
    C = view.pose.center + np.array([correction[0], correction[1], 0.0])
    return Pose.from_center(camera_rotation(view.heading_deg + correction[2]), C)


def adjust_edge(store: ReferenceStore, views: list[View], measured: list[_Measured]) -> tuple[dict[int, np.ndarray],
                                                                                             dict[str, Any]]:
    """Per node of the edge, the correction (dx, dy, dyaw) that best explains the relative poses and the priors."""
    from scipy.optimize import least_squares

    opts = store.config.priors
    meta = store.graph.metadata
    sigma_xy = float(meta.get("gnss_sigma_m", opts.gnss_sigma_m))
    sigma_yaw = float(meta.get("yaw_sigma_deg", opts.yaw_sigma_deg))
    nodes = sorted({v.node for v in views})
    col = {n: k for k, n in enumerate(nodes)}
    usable = [m for m in measured if m.relative is not None]
    info: dict[str, Any] = {"nodes": len(nodes), "relative_poses": len(usable), "adjusted": False}
    zero = {n: np.zeros(3) for n in nodes}
    if not opts.adjust or not usable or sigma_xy <= 0 or sigma_yaw <= 0:
        return zero, info
    s_rot, s_dir = opts.relative_rotation_sigma_deg, math.radians(opts.relative_direction_sigma_deg)
    meas_dir = [-(m.relative.R.T @ m.relative.t) for m in usable]      # centre of b seen from a, unit

    def residuals(x: np.ndarray) -> np.ndarray:
        c = x.reshape(-1, 3)
        out = [c[:, 0] / sigma_xy, c[:, 1] / sigma_xy, c[:, 2] / sigma_yaw]
        for m, d_meas in zip(usable, meas_dir):
            pa = _adjusted_pose(m.view_a, c[col[m.view_a.node]])
            pb = _adjusted_pose(m.view_b, c[col[m.view_b.node]])
            out.append(_small_rotation_deg(m.relative.R @ (pb.R @ pa.R.T).T) / s_rot)
            d = pa.R @ (pb.center - pa.center)
            n = np.linalg.norm(d)
            out.append((d / n - d_meas) / s_dir if n > 1e-6 else np.zeros(3))
        return np.concatenate(out)

    x0 = np.zeros(3 * len(nodes))
    sol = least_squares(residuals, x0, loss="soft_l1", f_scale=1.0, jac_sparsity=_sparsity(usable, col),
                        x_scale=np.tile([sigma_xy, sigma_xy, sigma_yaw], len(nodes)))
    c = sol.x.reshape(-1, 3)
    info.update(adjusted=bool(sol.success), cost_before=float(0.5 * np.sum(residuals(x0) ** 2)),
                cost_after=float(0.5 * np.sum(residuals(sol.x) ** 2)),
                max_shift_m=float(np.max(np.hypot(c[:, 0], c[:, 1]))), max_yaw_deg=float(np.max(np.abs(c[:, 2]))))
    if not sol.success:
        return zero, info
    return {n: c[col[n]] for n in nodes}, info


def _small_rotation_deg(R: np.ndarray) -> np.ndarray:
    """The rotation vector (3,) of a near-identity rotation, degrees (sin(angle) times the axis: exact to 0.1 %
    below 5 degrees, and cheap enough for the numerical Jacobian)."""
    return np.degrees(0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]))


def _sparsity(usable: list[_Measured], col: dict[int, int]):
    """Which variables each residual depends on: priors on their own node, a relative pose on its two nodes."""
    from scipy.sparse import lil_matrix

    n = len(col)
    J = lil_matrix((3 * n + 6 * len(usable), 3 * n), dtype=int)
    for k in range(n):
        for j in range(3):
            J[j * n + k, 3 * k + j] = 1
    for r, m in enumerate(usable):
        for node in (m.view_a.node, m.view_b.node):
            J[3 * n + 6 * r: 3 * n + 6 * r + 6, 3 * col[node]: 3 * col[node] + 3] = 1
    return J


def compute_edge_prior(store: ReferenceStore, matcher: Any, edge: int) -> EdgePrior:
    """Measure, adjust and triangulate one edge (see the module docstring)."""
    opts = store.config.priors
    views_by_dir, measured = _measure(store, matcher, edge)
    all_views = {v.name: v for vs in views_by_dir.values() for v in vs}
    corrections, info = adjust_edge(store, list(all_views.values()), measured)
    poses = {name: _adjusted_pose(v, corrections.get(v.node, np.zeros(3))) for name, v in all_views.items()}
    pairs: dict[str, list[PairPrior]] = {d: [] for d in DIRECTIONS}
    for m in measured:
        pa, pb = poses[m.view_a.name], poses[m.view_b.name]
        X, valid = triangulate(m.kpts_a, m.kpts_b, m.view_a.camera, pa, m.view_b.camera, pb,
                               max_reprojection_error_px=opts.triangulation_max_error_px,
                               min_triangulation_angle_deg=opts.min_triangulation_angle_deg, min_depth=0.5)
        pairs[m.direction].append(PairPrior(m.view_a.name, m.view_b.name, m.relative, m.inliers, X[valid],
                                            m.index[valid, 0], m.index[valid, 1]))
    median = {}
    for d in DIRECTIONS:
        vs = views_by_dir[d]
        if not vs:
            median[d] = None
            continue
        headings = np.array([v.heading_deg + corrections.get(v.node, np.zeros(3))[2] for v in vs])
        ref = headings[0]
        median[d] = camera_rotation(float(ref + np.median(angle_diff_signed(headings, ref))))
    return EdgePrior(edge, {d: [v.name for v in views_by_dir[d]] for d in DIRECTIONS}, poses, pairs, median, info)


def angle_diff_signed(a: np.ndarray, b: float) -> np.ndarray:
    """a - b wrapped to [-180, 180) degrees."""
    return (np.asarray(a) - b + 180.0) % 360.0 - 180.0


# ---------------------------------------------------------------------------------------------------- file I/O
def write_edge_prior(path: Path, prior: EdgePrior) -> None:
    """Write atomically: built under a temp name in the same folder, then renamed into place."""
    import os
    import tempfile

    import h5py

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as h:
            h.attrs["edge"] = prior.edge
            h.attrs["adjustment"] = json.dumps(prior.adjustment)
            names = sorted(prior.poses)
            g = h.create_group("poses")
            g.create_dataset("names", data=np.array(names, dtype=object), dtype=h5py.string_dtype())
            g.create_dataset("R", data=np.array([prior.poses[n].R for n in names]).reshape(-1, 3, 3))
            g.create_dataset("t", data=np.array([prior.poses[n].t for n in names]).reshape(-1, 3))
            for d in DIRECTIONS:
                gd = h.create_group(d)
                gd.attrs["views"] = json.dumps(prior.chain_views[d])
                if prior.median_rotation[d] is not None:
                    gd.create_dataset("median_R", data=prior.median_rotation[d])
                for k, p in enumerate(prior.pairs[d]):
                    gp = gd.create_group(f"pair{k:03d}")
                    gp.attrs["view_a"], gp.attrs["view_b"], gp.attrs["num_inliers"] = p.view_a, p.view_b, p.num_inliers
                    if p.relative is not None:
                        gp.create_dataset("R", data=p.relative.R)
                        gp.create_dataset("t", data=p.relative.t)
                    gp.create_dataset("points3D", data=p.points3D)
                    gp.create_dataset("index_a", data=p.index_a.astype(np.int64))
                    gp.create_dataset("index_b", data=p.index_b.astype(np.int64))
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_edge_prior(path: Path, edge: int) -> EdgePrior | None:
    """Read an edge file; None when absent. A corrupt file raises ReferenceError naming it."""
    import h5py

    if not path.is_file():
        return None
    try:
        with h5py.File(path, "r") as h:
            g = h["poses"]
            names = [n.decode() if isinstance(n, bytes) else str(n) for n in g["names"][()]]
            poses = {n: Pose(R, t) for n, R, t in zip(names, g["R"][()], g["t"][()])}
            chain, pairs, median = {}, {}, {}
            for d in DIRECTIONS:
                gd = h[d]
                chain[d] = json.loads(gd.attrs["views"])
                median[d] = np.asarray(gd["median_R"][()]) if "median_R" in gd else None
                pairs[d] = []
                for key in sorted(k for k in gd.keys() if k.startswith("pair")):
                    gp = gd[key]
                    rel = Pose(gp["R"][()], gp["t"][()]) if "R" in gp else None
                    pairs[d].append(PairPrior(str(gp.attrs["view_a"]), str(gp.attrs["view_b"]), rel,
                                              int(gp.attrs["num_inliers"]), np.asarray(gp["points3D"][()]),
                                              np.asarray(gp["index_a"][()]), np.asarray(gp["index_b"][()])))
            adjustment = json.loads(h.attrs["adjustment"])
    except (OSError, KeyError, ValueError) as exc:
        raise ReferenceError(f"edge prior file {path} is unreadable ({type(exc).__name__}: {exc}); delete it and "
                             "rerun the precompute to rebuild it") from None
    return EdgePrior(edge, chain, poses, pairs, median, adjustment)
