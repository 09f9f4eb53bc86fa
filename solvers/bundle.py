"""Maximum-likelihood structure with known cameras: multi-view triangulation of tracks, and a joint refinement of
3D points with at most one free camera pose (the query) while every other pose is held fixed.

Both minimise the (robust) sum of squared pixel reprojection errors over every observation by Levenberg-Marquardt
with the points eliminated (each point touches only its own observations, the free pose its view's: the normal
equations are block-arrowhead), so a few thousand points cost milliseconds. Under Gaussian pixel
noise this is the maximum-likelihood estimate: a point seen by far-apart views is pinned by all its rays, one
seen by two close views mostly along their baseline, without any hand-chosen weights per view pair.

Observations are flat arrays: ``point`` (M,) index into the points, ``view`` (M,) index into ``views`` (a list of
(Camera, Pose) with world-to-camera poses), ``pixels`` (M, 2) in OpenCV pixel convention.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from solvers.camera import Camera
from solvers.errors import SolverInputError
from solvers.pose import Pose, rotation_error_deg

View = tuple[Camera, Pose]


@dataclass(frozen=True)
class Observations:
    """M observations: ``point`` (M,) int, ``view`` (M,) int, ``pixels`` (M, 2) float."""

    point: np.ndarray
    view: np.ndarray
    pixels: np.ndarray

    def __post_init__(self) -> None:
        point = np.asarray(self.point, dtype=np.int64).reshape(-1)
        view = np.asarray(self.view, dtype=np.int64).reshape(-1)
        pixels = np.asarray(self.pixels, dtype=float).reshape(-1, 2)
        if not (len(point) == len(view) == len(pixels)):
            raise SolverInputError(f"point, view and pixels must have the same length, got {len(point)}, "
                                   f"{len(view)}, {len(pixels)}")
        object.__setattr__(self, "point", point)
        object.__setattr__(self, "view", view)
        object.__setattr__(self, "pixels", pixels)

    def __len__(self) -> int:
        return len(self.point)

    def subset(self, keep: np.ndarray) -> "Observations":
        """The observations where the boolean mask (M,) ``keep`` is true."""
        return Observations(self.point[keep], self.view[keep], self.pixels[keep])


def _stack_views(views: list[View]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(V, 4) fx fy cx cy, (V, 3, 3) R, (V, 3) t."""
    intr = np.array([[c.fx, c.fy, c.cx, c.cy] for c, _ in views], float)
    return intr, np.stack([p.R for _, p in views]), np.stack([p.t for _, p in views])


def project_observations(points: np.ndarray, obs: Observations, views: list[View]) -> np.ndarray:
    """Pixel residuals (M, 2) = projection - observed; inf for points behind their camera."""
    intr, R, t = _stack_views(views)
    return _residuals(points, obs, intr, R, t)


def _residuals(points: np.ndarray, obs: Observations, intr: np.ndarray, R: np.ndarray,
               t: np.ndarray, clamp: bool = False) -> np.ndarray:
    Xc = np.einsum("mij,mj->mi", R[obs.view], points[obs.point]) + t[obs.view]
    z = Xc[:, 2]
    if clamp:  # inside the optimiser: a point crossing z = 0 gets a large finite residual, not a division by zero
        z = np.maximum(z, 1e-6)
    else:
        z = np.where(z > 0, z, np.nan)
    k = intr[obs.view]
    uv = np.stack([k[:, 0] * Xc[:, 0] / z + k[:, 2], k[:, 1] * Xc[:, 1] / z + k[:, 3]], axis=1)
    r = uv - obs.pixels
    return r if clamp else np.where(np.isfinite(r), r, np.inf)


def _skew(v: np.ndarray) -> np.ndarray:
    """(M, 3) vectors -> (M, 3, 3) cross-product matrices."""
    out = np.zeros((len(v), 3, 3))
    out[:, 0, 1], out[:, 0, 2], out[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    out[:, 1, 0], out[:, 2, 0], out[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return out


class _InverseDepth:
    """Points as (alpha, beta, rho) in an anchor view a: camera-frame point (alpha, beta, 1) / rho, so in any view v
    the projected ray is h = R_v Y + rho t_v with Y = R_a^T ((alpha, beta, 1) - rho t_a) (the pixel is invariant to
    the positive scale rho). A point far away has rho -> 0 instead of a coordinate -> infinity: the problem stays
    well conditioned along the viewing ray, where Euclidean parameters make the optimiser crawl (measured: 50
    evaluations left the query pose short of the optimum that took ~400 to reach)."""

    def __init__(self, obs: Observations, anchor: np.ndarray, R: np.ndarray, t: np.ndarray) -> None:
        self.obs, self.anchor = obs, anchor
        Ra, ta = R[anchor], t[anchor]  # (N, 3, 3), (N, 3)
        self.RaT = np.transpose(Ra, (0, 2, 1))
        self.RaT_ta = np.einsum("nij,nj->ni", self.RaT, ta)

    def from_points(self, X: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N, 3) parameters (rho clamped positive)."""
        Xa = np.einsum("nij,nj->ni", R[self.anchor], X) + t[self.anchor]
        z = np.maximum(Xa[:, 2], 1e-9)
        return np.stack([Xa[:, 0] / z, Xa[:, 1] / z, 1.0 / z], axis=1)

    def to_points(self, p: np.ndarray) -> np.ndarray:
        """(N, 3) parameters -> world points (N, 3) (rho <= 0: at or beyond infinity, NaN)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            Xa = np.c_[p[:, :2], np.ones(len(p))] / np.where(p[:, 2:] > 0, p[:, 2:], np.nan)
        return np.einsum("nij,nj->ni", self.RaT, Xa) - self.RaT_ta

    def rays(self, p: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per observation: Y (M, 3) and h (M, 3) = R_v Y + rho t_v."""
        o = self.obs
        Y = np.einsum("mij,mj->mi", self.RaT[o.point], np.c_[p[o.point, :2], np.ones(len(o))]) \
            - p[o.point, 2:] * self.RaT_ta[o.point]
        h = np.einsum("mij,mj->mi", R[o.view], Y) + p[o.point, 2:] * t[o.view]
        return Y, h


def _project_h(h: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (M, 2) of rays h (M, 3) (z clamped positive: a point crossing a camera's plane gets a large finite
    residual) and d pixel / d h (M, 2, 3)."""
    z = np.maximum(h[:, 2], 1e-9)
    uv = np.stack([k[:, 0] * h[:, 0] / z + k[:, 2], k[:, 1] * h[:, 1] / z + k[:, 3]], axis=1)
    D = np.zeros((len(h), 2, 3))
    D[:, 0, 0], D[:, 0, 2] = k[:, 0] / z, -k[:, 0] * h[:, 0] / z**2
    D[:, 1, 1], D[:, 1, 2] = k[:, 1] / z, -k[:, 1] * h[:, 1] / z**2
    return uv, D


def _anchors(obs: Observations, n_points: int, free_view: int | None) -> np.ndarray:
    """Per point, the view of its first observation in a fixed view (SolverInputError if it has none)."""
    fixed = obs.view != free_view if free_view is not None else np.ones(len(obs), bool)
    anchor = np.full(n_points, -1)
    idx = np.flatnonzero(fixed)[::-1]  # reversed: the first observation is written last
    anchor[obs.point[idx]] = obs.view[idx]
    if np.any(anchor < 0):
        raise SolverInputError("every point needs an observation in a view whose pose is fixed")
    return anchor


#: Robust losses (scipy's conventions: cost = 0.5 * scale^2 * sum rho(z), z = (r / scale)^2 per residual):
#: rho and its derivative, the iteratively reweighted least-squares weight.
_LOSSES = {
    "linear": (lambda z: z, lambda z: np.ones_like(z)),
    "soft_l1": (lambda z: 2.0 * (np.sqrt(1.0 + z) - 1.0), lambda z: 1.0 / np.sqrt(1.0 + z)),
    "huber": (lambda z: np.where(z <= 1.0, z, 2.0 * np.sqrt(z) - 1.0),
              lambda z: np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1.0)))),
    "cauchy": (lambda z: np.log1p(z), lambda z: 1.0 / (1.0 + z)),
}


def _sum_blocks(index: np.ndarray, blocks: np.ndarray, n: int) -> np.ndarray:
    """Sum (M, a, b) blocks into (n, a, b) by ``index`` (M,)."""
    flat = blocks.reshape(len(blocks), -1)
    out = np.zeros((n, flat.shape[1]))
    for c in range(flat.shape[1]):  # one bincount per entry: much faster than np.add.at on (M, a, b)
        out[:, c] = np.bincount(index, weights=flat[:, c], minlength=n)
    return out.reshape((n,) + blocks.shape[1:])


def refine_structure(points: np.ndarray, obs: Observations, views: list[View], free_view: int | None = None,
                     loss: str = "soft_l1", scale_px: float = 1.0,
                     max_nfev: int = 50) -> tuple[np.ndarray, Pose | None, np.ndarray]:
    """Jointly refine points (N, 3) and, if ``free_view`` is given, that view's pose; other poses stay fixed.

    Points are parametrised by inverse depth in their first fixed view (see ``_InverseDepth``), the free pose by
    a rotation applied on the left and its translation; the Jacobian is analytic. The solver is Levenberg-
    Marquardt on the normal equations with the points eliminated (Schur complement: each point's 3x3 block is
    independent of the others, so a step costs one batched 3x3 inversion and one 6x6 solve, not an iterative
    sparse solve; 5-10x faster than ``scipy.optimize.least_squares`` with lsmr on the same problems), and the
    robust loss by iteratively reweighted least squares (same minimiser as scipy's loss of that name).

    Args:
        points: (N, 3) initial world points, each in front of its anchor view and with an observation in a fixed
            view. obs: the M observations. views: (Camera, world-to-camera Pose) per view index (the free view's
            pose is the initial value).
        free_view: index of the one view whose pose is estimated too (None: structure only).
        loss, scale_px: robust loss (``linear``, ``soft_l1``, ``huber``, ``cauchy``; scipy's definitions) and its
            soft inlier scale in pixels. ``soft_l1`` (convex) by default: the non-convex ones can lock a pose
            that starts with most residuals above the scale.
        max_nfev: cap on residual evaluations (accepted or rejected steps).

    Returns:
        refined points (N, 3) (NaN for a point driven to or past infinity), the free view's refined pose (None
        without one), per-observation pixel error (M,) (inf for a point behind a camera).
    """
    points = np.asarray(points, float).reshape(-1, 3)
    if loss not in _LOSSES:
        raise SolverInputError(f"loss must be one of {sorted(_LOSSES)}, got {loss!r}")
    if not scale_px > 0:
        raise SolverInputError(f"scale_px must be positive, got {scale_px!r}")
    if len(obs) == 0 or len(points) == 0:
        return points, (views[free_view][1] if free_view is not None else None), np.zeros(len(obs))
    if obs.point.max() >= len(points) or obs.view.max() >= len(views):
        raise SolverInputError("observation indices exceed the points or views given")
    intr, R, t = _stack_views(views)
    param = _InverseDepth(obs, _anchors(obs, len(points), free_view), R, t)
    p, R, t = _levenberg_marquardt(param, param.from_points(points, R, t), R.copy(), t.copy(), intr[obs.view],
                                   obs.pixels, free_view, _LOSSES[loss], float(scale_px), int(max_nfev))
    X = param.to_points(p)
    pose = Pose(R[free_view], t[free_view]) if free_view is not None else None
    errors = np.linalg.norm(_residuals(np.nan_to_num(X, nan=0.0), obs, intr, R, t), axis=1)
    errors[~np.all(np.isfinite(X), axis=1)[obs.point]] = np.inf
    return X, pose, errors


def _levenberg_marquardt(param: _InverseDepth, p: np.ndarray, R: np.ndarray, t: np.ndarray, k: np.ndarray,
                         pixels: np.ndarray, free_view: int | None, loss: tuple, scale: float,
                         max_nfev: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Minimise the robust reprojection cost over point parameters p (N, 3) and the free view's (R, t) rows of
    R (V, 3, 3), t (V, 3) -> (p, R, t). Schur-complement LM with IRLS weights (see ``refine_structure``)."""
    rho, weight = loss
    o = param.obs
    n = len(p)
    mine = np.flatnonzero(o.view == free_view) if free_view is not None else np.zeros(0, int)

    def cost(r: np.ndarray) -> float:
        return 0.5 * scale**2 * float(np.sum(rho((r / scale) ** 2)))

    def residuals(p: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        Y, h = param.rays(p, R, t)
        uv, D = _project_h(h, k)
        return uv - pixels, Y, D

    r, Y, D = residuals(p, R, t)
    current = cost(r)
    lam, evaluations = 1e-4, 1
    dY = np.concatenate([param.RaT[o.point][:, :, :2], -param.RaT_ta[o.point][:, :, None]], axis=2)  # (M, 3, 3)
    while evaluations < max_nfev:
        w = weight((r / scale) ** 2)                                 # (M, 2) IRLS weights
        dh = R[o.view] @ dY
        dh[:, :, 2] += t[o.view]
        Jp = D @ dh                                                  # (M, 2, 3) d residual / d point
        WJp = Jp * w[:, :, None]
        WJpT = WJp.transpose(0, 2, 1)
        Hpp = _sum_blocks(o.point, WJpT @ Jp, n)
        gp = _sum_blocks(o.point, (WJpT @ r[:, :, None])[:, :, 0], n)
        if len(mine):
            RY = np.einsum("ij,mj->mi", R[free_view], Y[mine])
            Jc = np.concatenate([-D[mine] @ _skew(RY), D[mine] * p[o.point[mine], 2][:, None, None]], axis=2)
            WJc = Jc * w[mine][:, :, None]
            Hcc = np.einsum("mai,maj->ij", WJc, Jc)
            gc = np.einsum("mai,ma->i", WJc, r[mine])
            Hpc = _sum_blocks(o.point[mine], WJpT[mine] @ Jc, n)                          # (N, 3, 6)
        while evaluations < max_nfev:
            App = Hpp + lam * (Hpp * np.eye(3)) + 1e-12 * np.eye(3)
            App_inv = np.linalg.inv(App)
            if len(mine):
                Acc = Hcc + lam * np.diag(np.diag(Hcc)) + 1e-12 * np.eye(6)
                HpcT_Ainv = Hpc.transpose(0, 2, 1) @ App_inv          # (N, 6, 3)
                S = Acc - (HpcT_Ainv @ Hpc).sum(axis=0)
                b = -gc + (HpcT_Ainv @ gp[:, :, None]).sum(axis=0)[:, 0]
                dc = np.linalg.solve(S, b)
                dp = -(App_inv @ (gp + Hpc @ dc)[:, :, None])[:, :, 0]
            else:
                dc, dp = np.zeros(6), -(App_inv @ gp[:, :, None])[:, :, 0]
            p_new, R_new, t_new = p + dp, R, t
            if len(mine):
                R_new, t_new = R.copy(), t.copy()
                R_new[free_view] = Rotation.from_rotvec(dc[:3]).as_matrix() @ R[free_view]
                t_new[free_view] = t[free_view] + dc[3:]
            r_new, Y_new, D_new = residuals(p_new, R_new, t_new)
            evaluations += 1
            trial = cost(r_new)
            if trial < current:
                break
            lam = min(lam * 10.0, 1e12)
        else:
            break  # out of evaluations without a better step
        converged = current - trial <= 1e-8 * current  # scipy's default ftol
        p, R, t, r, Y, D, current = p_new, R_new, t_new, r_new, Y_new, D_new, trial
        lam = max(lam / 10.0, 1e-12)
        if converged:
            break
    return p, R, t


def triangulate_tracks(obs: Observations, views: list[View], n_points: int) -> np.ndarray:
    """Linear (DLT) triangulation of every track from all its observations: (n_points, 3), NaN where a track has
    fewer than two observations or its system is degenerate. Solved in a frame centred on the cameras (as
    ``solvers.triangulate``: conditions the system)."""
    intr, R, t = _stack_views(views)
    centre = np.mean([p.center for _, p in views], axis=0)
    P = np.concatenate([R, (t + np.einsum("vij,j->vi", R, centre))[:, :, None]], axis=2)  # (V, 3, 4)
    n = (obs.pixels - intr[obs.view][:, 2:]) / intr[obs.view][:, :2]  # normalised coordinates (M, 2)
    rows = np.concatenate([n[:, :1] * P[obs.view, 2] - P[obs.view, 0],
                           n[:, 1:] * P[obs.view, 2] - P[obs.view, 1]], axis=0)  # (2M, 4)
    owner = np.concatenate([obs.point, obs.point])
    counts = np.bincount(obs.point, minlength=n_points)
    X = np.full((n_points, 3), np.nan)
    order = np.argsort(owner, kind="stable")
    starts = np.concatenate([[0], np.cumsum(2 * counts)])
    for k in np.unique(counts[counts >= 2]):  # one batched SVD per track length
        ids = np.flatnonzero(counts == k)
        idx = starts[ids][:, None] + np.arange(2 * k)[None, :]
        A = rows[order[idx]]  # (T, 2k, 4)
        h = np.linalg.svd(A)[2][:, -1, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            X[ids] = h[:, :3] / h[:, 3:] + centre
    return X


def max_ray_angle_deg(points: np.ndarray, obs: Observations, views: list[View]) -> np.ndarray:
    """Per point (N,), the largest angle between any two of its observing views' rays (0 with one view)."""
    centres = np.stack([p.center for _, p in views])
    rays = centres[obs.view] - points[obs.point]
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    best = np.zeros(len(points))
    for v in np.unique(obs.view):  # the angle of every ray against view v's ray of the same point, if any
        mine = obs.view == v
        ref = np.full((len(points), 3), np.nan)
        ref[obs.point[mine]] = rays[mine]
        cos = np.einsum("mi,mi->m", rays, ref[obs.point])
        ang = np.degrees(np.arccos(np.clip(np.nan_to_num(cos, nan=1.0), -1.0, 1.0)))
        np.maximum.at(best, obs.point, ang)
    return best


def triangulate_ml(obs: Observations, views: list[View], n_points: int, max_error_px: float = 4.0,
                   min_angle_deg: float = 1.0, scale_px: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tracks -> maximum-likelihood points with fixed views: DLT, robust joint refinement, then per-observation
    outlier removal (error > ``max_error_px``) and a check of what is left.

    Returns:
        points (n_points, 3) with NaN rows for rejected tracks; valid (n_points,) bool; kept (M,) bool, the
        observations that support a valid point (a track keeps >= 2 observations within the error, in front of
        every camera, with a ray angle >= ``min_angle_deg``).
    """
    X = triangulate_tracks(obs, views, n_points)
    ok_init = np.all(np.isfinite(X), axis=1)
    use = ok_init[obs.point]
    kept = np.zeros(len(obs), bool)
    valid = np.zeros(n_points, bool)
    if not use.any():
        return np.full((n_points, 3), np.nan), valid, kept
    ids = np.flatnonzero(ok_init)  # refine only the tracks DLT could place (compact indices)
    compact = np.full(n_points, -1)
    compact[ids] = np.arange(len(ids))
    sub = obs.subset(use)
    Xr, _, err = refine_structure(X[ids], Observations(compact[sub.point], sub.view, sub.pixels), views, None,
                                  scale_px=scale_px)
    X1 = np.full((n_points, 3), np.nan)
    X1[ids] = Xr
    good = np.isfinite(err) & (err <= max_error_px)
    kept[np.flatnonzero(use)[good]] = True
    support = np.bincount(obs.point[kept], minlength=n_points)
    angle = max_ray_angle_deg(X1, obs.subset(kept), views) if kept.any() else np.zeros(n_points)
    valid = ok_init & (support >= 2) & (angle >= min_angle_deg) & np.all(np.isfinite(X1), axis=1)
    kept &= valid[obs.point]
    return np.where(valid[:, None], X1, np.nan), valid, kept


@dataclass(frozen=True)
class PosePriors:
    """Metadata as priors on the poses of a bundle adjustment: per view a centre (3,) and a world-to-camera rotation
    (3, 3) with 1-sigma errors ``sigma_center_m`` (per axis, metres) and ``sigma_rotation_deg`` (the heading: the
    rotation about the world's vertical, z). ``sigma_tilt_deg`` the tilt's (rotations about the horizontal axes:
    pitch and roll), one value or one per view (V,); None: ``sigma_rotation_deg`` too. Why apart: a compass and an
    accelerometer (or a photo's vertical lines) are different sensors, a degree apart in accuracy."""

    centers: np.ndarray          # (V, 3)
    rotations: np.ndarray        # (V, 3, 3)
    sigma_center_m: float
    sigma_rotation_deg: float
    sigma_tilt_deg: np.ndarray | float | None = None

    def __post_init__(self) -> None:
        tilt = self.tilt_sigmas_deg(len(np.asarray(self.centers).reshape(-1, 3)))
        if not (self.sigma_center_m > 0 and self.sigma_rotation_deg > 0 and np.all(tilt > 0)):
            raise SolverInputError(f"prior sigmas must be positive, got {self.sigma_center_m} m, "
                                   f"{self.sigma_rotation_deg} deg, tilt {self.sigma_tilt_deg} deg")

    def tilt_sigmas_deg(self, n_views: int) -> np.ndarray:
        """The tilt sigma of every view (V,), degrees."""
        tilt = self.sigma_rotation_deg if self.sigma_tilt_deg is None else self.sigma_tilt_deg
        out = np.full(n_views, float(tilt)) if np.ndim(tilt) == 0 else np.asarray(tilt, float).reshape(-1)
        if len(out) != n_views:
            raise SolverInputError(f"sigma_tilt_deg has {len(out)} values for {n_views} views")
        return out


def bundle_adjust_images(points: np.ndarray, obs: Observations, views: list[View], loss_scale_px: float = 1.0,
                         max_iterations: int = 100) -> tuple[np.ndarray, list[Pose], np.ndarray]:
    """Refine every view's pose and every point from the pixels alone (COLMAP's Ceres bundle adjustment: a joint
    Schur-complement solve, Cauchy loss of scale ``loss_scale_px``), the gauge held by the first two views (the first
    view's pose and its distance to the second): the shape the images agree on, in the frame and scale the initial
    poses give it; place it afterwards (e.g. a similarity fit to GNSS). Unlike :func:`bundle_adjust_with_priors`
    (block coordinate descent, which converges slowly along a chain's low-frequency drift) it removes a drift of
    degrees in one solve. Intrinsics are held.

    Returns refined points (N, 3), poses (V,), per-observation pixel error (M,) (inf behind a camera).
    """
    from threadpoolctl import threadpool_limits

    from solvers._pycolmap import bundle_adjust

    if len(views) < 2:
        raise SolverInputError(f"bundle_adjust_images needs at least two views, got {len(views)}")
    with threadpool_limits(limits=1, user_api="blas"):
        points_out, rt = bundle_adjust(np.asarray(points, float), obs.point, obs.view, obs.pixels,
                                       [c for c, _ in views], [(p.R, p.t) for _, p in views], loss_scale_px,
                                       max_iterations)
    poses = [Pose(R, t) for R, t in rt]
    intr, R, t = _stack_views([(c, p) for (c, _), p in zip(views, poses)])
    errors = np.linalg.norm(_residuals(points_out, obs, intr, R, t), axis=1)
    return points_out, poses, errors


def bundle_adjust_with_priors(points: np.ndarray, obs: Observations, views: list[View], priors: PosePriors,
                              scale_px: float = 1.0, loss: str = "huber", rounds: int = 8,
                              tolerance_deg: float = 1e-3) -> tuple[np.ndarray, list[Pose], np.ndarray]:
    """Refine every view's pose and every point: robust pixel reprojection errors (in units of ``scale_px``) plus
    the poses' deviations from their metadata in units of its sigmas (``PosePriors``). The priors fix the gauge
    (no view is held), so the structure keeps the metadata's metric frame while the images decide what the metadata
    gets wrong beyond its stated accuracy (e.g. an INS rotation off by half a degree).

    Solved by block coordinate descent, which converges to the joint minimum: all poses together with the points
    held (``scipy.optimize.least_squares``, analytic Jacobian, a dense problem of 6 unknowns per view), then every
    point with the poses held (:func:`refine_structure`, exact per point), until no rotation moves by more than
    ``tolerance_deg``. (One joint trust-region problem over poses and points stalled: its steps were dominated by
    the far points' ill-conditioned depths, and it stopped on ``ftol`` with the poses unmoved, measured.)

    BLAS is held to one thread: the poses step's dense SVD of a tall Jacobian (~8000 x 90) took 0.5-1.7 s with
    multi-threaded OpenBLAS on a busy 2-core machine (precompute's workers) against 0.06 s on one thread.

    Returns refined points (N, 3), poses (V,), per-observation pixel error (M,) (inf behind a camera).
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        return _bundle_adjust_with_priors(points, obs, views, priors, scale_px, loss, rounds, tolerance_deg)


def _bundle_adjust_with_priors(points: np.ndarray, obs: Observations, views: list[View], priors: PosePriors,
                               scale_px: float, loss: str, rounds: int,
                               tolerance_deg: float) -> tuple[np.ndarray, list[Pose], np.ndarray]:
    points = np.asarray(points, float).reshape(-1, 3).copy()
    poses = [p for _, p in views]
    cams = [c for c, _ in views]
    seen = np.flatnonzero(np.bincount(obs.point, minlength=len(points)) > 0)   # points without observations stay
    compact = np.full(len(points), -1)
    compact[seen] = np.arange(len(seen))
    local = Observations(compact[obs.point], obs.view, obs.pixels)
    for _ in range(rounds):
        new = _adjust_poses(points, obs, cams, poses, priors, scale_px, loss)
        moved = max(rotation_error_deg(a.R, b.R) for a, b in zip(new, poses))
        poses = new
        refined, _, _ = refine_structure(points[seen], local, list(zip(cams, poses)), None, loss="soft_l1",
                                         scale_px=scale_px)
        ok = np.all(np.isfinite(refined), axis=1)
        points[seen[ok]] = refined[ok]
        if moved < tolerance_deg:
            break
    intr, R, t = _stack_views(list(zip(cams, poses)))
    errors = np.linalg.norm(_residuals(points, obs, intr, R, t), axis=1)
    return points, poses, errors


def _adjust_poses(points: np.ndarray, obs: Observations, cams: list, poses: list[Pose], priors: PosePriors,
                  scale_px: float, loss: str) -> list[Pose]:
    """Every pose at once with the points held: pixel residuals plus the metadata priors (see the caller)."""
    from scipy.optimize import least_squares

    n_v, m = len(poses), len(obs)
    intr = np.array([[c.fx, c.fy, c.cx, c.cy] for c in cams], float)
    R0 = np.stack([p.R for p in poses])
    C0 = np.stack([p.center for p in poses])
    prior_R = np.asarray(priors.rotations, float).reshape(n_v, 3, 3)
    prior_C = np.asarray(priors.centers, float).reshape(n_v, 3)
    s_c = float(priors.sigma_center_m)
    # The rotation prior in the world frame: Rp^T rotvec(R Rp^T) is the world-axis rotation taking the prior to R,
    # its x, y the tilt and its z the heading, each in units of its own sigma (per view (V, 3), radians).
    tilt = priors.tilt_sigmas_deg(n_v)
    s_rot = np.radians(np.column_stack([tilt, tilt, np.full(n_v, priors.sigma_rotation_deg)]))
    to_world = np.transpose(prior_R, (0, 2, 1))
    X = points[obs.point]

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cam = x.reshape(n_v, 6)
        return np.einsum("vij,vjk->vik", Rotation.from_rotvec(cam[:, :3]).as_matrix(), R0), C0 + cam[:, 3:]

    def residuals(x: np.ndarray) -> np.ndarray:
        R, C = unpack(x)
        t = -np.einsum("vij,vj->vi", R, C)
        r_px = _residuals(points, obs, intr, R, t, clamp=True).ravel() / scale_px
        r_c = ((C - prior_C) / s_c).ravel()
        w_cam = Rotation.from_matrix(np.einsum("vij,vkj->vik", R, prior_R)).as_rotvec()
        r_r = (np.einsum("vij,vj->vi", to_world, w_cam) / s_rot).ravel()
        return np.concatenate([r_px, r_c, r_r])

    def jacobian(x: np.ndarray) -> np.ndarray:
        """d pixel / d (rotation increment, centre) with the small-angle rotation derivative d Xc / d w = -[Xc]x
        (increments stay near a milliradian); the centre priors' derivatives are their inverse sigmas, the rotation
        priors' the world-frame rotation Rp^T scaled by theirs."""
        R, C = unpack(x)
        Rv = R[obs.view]
        Xc = np.einsum("mij,mj->mi", Rv, X - C[obs.view])
        z = np.maximum(Xc[:, 2], 1e-6)
        k = intr[obs.view]
        dpi = np.zeros((m, 2, 3))
        dpi[:, 0, 0], dpi[:, 0, 2] = k[:, 0] / z, -k[:, 0] * Xc[:, 0] / z ** 2
        dpi[:, 1, 1], dpi[:, 1, 2] = k[:, 1] / z, -k[:, 1] * Xc[:, 1] / z ** 2
        dpi /= scale_px
        J = np.zeros((2 * m + 6 * n_v, 6 * n_v))
        d_w = -np.einsum("mij,mjk->mik", dpi, _skew(Xc))
        d_C = -np.einsum("mij,mjk->mik", dpi, Rv)
        rows = 2 * np.arange(m)
        for a in range(2):
            for b in range(3):
                J[rows + a, 6 * obs.view + b] = d_w[:, a, b]
                J[rows + a, 6 * obs.view + 3 + b] = d_C[:, a, b]
        for v in range(n_v):
            for b in range(3):
                J[2 * m + 3 * v + b, 6 * v + 3 + b] = 1.0 / s_c
            J[2 * m + 3 * n_v + 3 * v: 2 * m + 3 * n_v + 3 * v + 3, 6 * v: 6 * v + 3] = to_world[v] / s_rot[v][:, None]
        return J

    sol = least_squares(residuals, np.zeros(6 * n_v), jac=jacobian, loss=loss, f_scale=1.0, method="trf",
                        x_scale=np.tile([1e-3] * 3 + [1e-2] * 3, n_v), max_nfev=100)
    R, C = unpack(sol.x)
    return [Pose.from_center(R[v], C[v]) for v in range(n_v)]
