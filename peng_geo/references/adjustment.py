"""The pose adjustment of the references: one robust least-squares problem (``scipy.optimize.least_squares``), solved
per edge by the precompute (:func:`peng_geo.references.priors.adjust_edge`: the edge's nodes, its relative poses, no
satellite) and over the whole city by ``peng-geo refine`` (:mod:`peng_geo.refine.core`: every node, the satellite
registrations, the relative poses along edges and across junctions, the spacing ratios).

Unknowns: per node, the correction (dx, dy metres east/north, dyaw degrees) of its stored position and yaw. Residuals,
each in units of its own standard deviation:

* **GNSS prior** (quadratic): the corrections of the secondary nodes along an edge form one drive, whose GNSS error
  is a Gauss-Markov process (correlation length ``gnss_correlation_m``): the exact whitening of that prior is the first
  node's correction over sigma and every next node's innovation ``(d_k - rho d_(k-1)) / (sigma sqrt(1 - rho^2))``
  with ``rho = exp(-step / correlation)``. Junction nodes get independent priors. ``gnss_correlation_m = 0`` makes every
  node independent. The sigma is the metadata's (:class:`~peng_geo.references.observations.MetadataAccuracy`).
* **Compass prior** (quadratic): dyaw / sigma_yaw per node.
* **Satellite** (robust, optional): the registered camera position (whitened with its 2 x 2 covariance) and, where
  measured, its yaw correction.
* **Relative poses** (robust): per observation, the rotation error of the predicted relative rotation (3 components,
  degrees) and the difference of the predicted and measured unit directions (3 components); each view's rotation is
  its yaw (the unknown) with its own fixed pitch and roll: level for panorama crops, the photo's for a photo
  (``Problem(view_tilts_deg=...)``, refine passes the tilt phase 1a read from the lines); sigmas from
  :class:`~peng_geo.references.observations.RelativeAccuracy`, growing when fewer inliers support a pose.
* **Scale ratios** (robust, optional): per consecutive triplet (a, b, c) of an edge, ``log|C_c - C_b| - log|C_b -
  C_a|`` against the measured log ratio, over its sigma times ``scale_sigma_factor``; the metric link along a straight
  road that the directions cannot give (see :mod:`peng_geo.refine.relative`).

The robust rows use a Cauchy loss with scale ``robust_scale`` (in sigmas): an outlier's pull fades instead of growing,
so a wrong tile or a wrong relative pose loses to the rest; the priors stay quadratic. The Cauchy loss is not convex,
and from the stored positions every good satellite fix (metres away, centimetres sigma) would look like an outlier, so
the solve is graduated: passes with the satellite sigmas floored at ``graduated_floors`` (metres; twice that in degrees
for yaw), each starting from the last, the final one with the measured sigmas. The edge problem has no satellite; its
gross errors are stored positions metres off, and from there the wrong one of a pair's two observations (a facade
mismatch) can fit the stored poses better than the right one, which the Cauchy loss then drops at full strength,
leaving the node off (the demo's edge 0). With ``graduate_relative`` the same floors loosen the relative poses: the
rotation sigma floored at twice the floor in degrees, the direction sigma at the floor over the pair's stored
baseline (radians), as the scale ratios' are; the loose passes pull the node in along its other pairs first.
(Loosening adds no pull on a row already far in the Cauchy tail: a single node metres off with consistent
observations ends where one pass does.) Per-node standard deviations
come from the inverse of J^T J at the solution (the Jacobian of the loss-weighted residuals), marginal 3 x 3 blocks.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Mapping, Protocol, Sequence

import numpy as np
from scipy import sparse

from peng_geo.errors import RefineError
from peng_geo.graph.model import CityGraph
from peng_geo.references.observations import (MetadataAccuracy, RelativeAccuracy, RelativeObservation,
                                              ScaleObservation)
from solvers import camera_rotation


class Registration(Protocol):
    """What the adjustment reads of a satellite registration (``peng_geo.refine.satellite.RegistrationResult``):
    the camera's offset (2,) metres from its tile's centre, its covariance (2, 2) m^2, and the yaw correction
    (degrees) with its sigma (NaN where not measured)."""

    offset_m: np.ndarray
    cov_m2: np.ndarray
    dyaw_deg: float
    sigma_yaw_deg: float


@dataclass(frozen=True)
class AdjustOptions:
    """Sigmas and the robust loss of the adjustment. ``None`` metadata sigmas (``gnss_sigma_m``, ``yaw_sigma_deg``)
    come from the graph (:meth:`MetadataAccuracy.resolve`); ``relative`` is the accuracy of a relative pose."""

    gnss_sigma_m: float | None = None
    yaw_sigma_deg: float | None = None
    gnss_correlation_m: float = 60.0
    relative: RelativeAccuracy = field(default_factory=RelativeAccuracy)
    robust_scale: float = 2.0
    use_satellite: bool = True
    use_relative: bool = True
    use_satellite_yaw: bool = True
    use_scale: bool = True
    scale_sigma_factor: float = 1.5   # the per-point spread understates the error (points share a pose pair)
    graduated_floors: tuple[float, ...] = (0.6, 0.2, 0.0)   # satellite sigma floors (m; x 2 in deg for yaw) per pass
    graduate_relative: bool = False   # the floors also loosen the relative poses (the edge problem: no satellite)

    def __post_init__(self) -> None:
        if not self.graduated_floors or self.graduated_floors[-1] != 0.0 or min(self.graduated_floors) < 0:
            raise RefineError(f"graduated_floors must be >= 0 and end with 0, got {self.graduated_floors!r}")
        for name, v in (("relative.rotation_sigma_deg", self.relative.rotation_sigma_deg),
                        ("relative.direction_sigma_deg", self.relative.direction_sigma_deg),
                        ("robust_scale", self.robust_scale), ("scale_sigma_factor", self.scale_sigma_factor)):
            if not float(v) > 0:
                raise RefineError(f"adjust option {name} must be > 0, got {v!r}")
        for name in ("gnss_sigma_m", "yaw_sigma_deg"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise RefineError(f"adjust option {name} must be a number > 0 (or None), got {v!r}")
        if not self.gnss_correlation_m >= 0 or self.relative.reference_inliers < 1:
            raise RefineError("gnss_correlation_m must be >= 0 and relative.reference_inliers >= 1")

    def accuracy(self, graph: CityGraph) -> MetadataAccuracy:
        """The metadata accuracy of ``graph``'s references under these options."""
        return MetadataAccuracy.resolve(graph.metadata, self.gnss_sigma_m, self.yaw_sigma_deg)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class Solution:
    """Per unknown node (N, in the problem's ``nodes`` order): corrections ``dxy`` (N, 2) metres and ``dyaw`` (N,)
    degrees, standard deviations ``sigma_xy`` (N,) metres (the larger semi-axis of the 2 x 2 covariance) and
    ``sigma_yaw`` (N,) degrees, and the full marginal covariance of each node's (dx, dy, dyaw) ``covariance``
    (N, 3, 3; m^2, m deg, deg^2); per observation the robust weight in [0, 1] (``satellite_weight`` (N,), NaN where
    none was used; ``relative_weight`` (K,); ``scale_weight`` (S,)); and solver information."""

    dxy: np.ndarray
    dyaw: np.ndarray
    sigma_xy: np.ndarray
    sigma_yaw: np.ndarray
    covariance: np.ndarray
    satellite_weight: np.ndarray
    relative_weight: np.ndarray
    scale_weight: np.ndarray
    info: dict[str, Any]


def _rotations(yaw_deg: np.ndarray) -> np.ndarray:
    """camera_rotation(yaw) for many yaws at once (level cameras): (K, 3, 3)."""
    y = np.radians(yaw_deg)
    c, s = np.cos(y), np.sin(y)
    R = np.zeros((len(y), 3, 3))
    R[:, 0, 0], R[:, 0, 1] = c, -s
    R[:, 1, 2] = -1.0
    R[:, 2, 0], R[:, 2, 1] = s, c
    return R


def _tilts(pitch_roll_deg: list[tuple[float, float]]) -> np.ndarray:
    """Per view the camera-frame rotation (K, 3, 3) that tilts a level camera by its (pitch, roll):
    ``camera_rotation(yaw, pitch, roll) = T @ camera_rotation(yaw)`` for every yaw (pitch turns about the camera's x
    axis, roll about its z axis, both after the yaw). The identity, exactly, for a level view (its entries are 0 and
    1: panorama cities' problem is unchanged to the bit)."""
    level = camera_rotation(0.0)
    return np.array([camera_rotation(0.0, p, r) @ level.T for p, r in pitch_roll_deg]).reshape(-1, 3, 3)


def gnss_prior_operator(graph: CityGraph, correlation_m: float) -> sparse.csr_matrix:
    """The whitening (N, N) of the GNSS prior (times sigma): rows r with ``r @ d / sigma`` standard normal."""
    n = graph.num_nodes
    rows, cols, vals = list(range(n)), list(range(n)), [1.0] * n
    if correlation_m > 0:
        for e in graph.edges:
            sec = list(e.secondary)
            for k in range(1, len(sec)):
                rho = math.exp(-max(e.offsets_m[k] - e.offsets_m[k - 1], 0.0) / correlation_m)
                scale = 1.0 / math.sqrt(max(1.0 - rho * rho, 1e-6))
                vals[sec[k]] = scale
                rows.append(sec[k])
                cols.append(sec[k - 1])
                vals.append(-rho * scale)
    return sparse.csr_matrix((vals, (rows, cols)), shape=(n, n))


class Problem:
    """The adjustment problem of ``graph``'s nodes (see the module docstring): every node (the city), or only
    ``nodes`` (one edge's; the others are not unknowns, and every observation must be between listed nodes). The
    unknowns' order and every per-node array of the :class:`Solution` follow ``nodes`` (graph order when None).

    ``tile_xy`` (graph N, 2): the local position each node's tile is centred on; ``registrations``: graph node ->
    accepted registration; ``camera_height_m``: the cameras' height, one for all or one per unknown node (n,);
    ``scales``: the spacing ratios (used when ``opts.use_relative`` and ``opts.use_scale``); ``view_tilts_deg``:
    view name -> (pitch, roll) degrees of a view that is not level (a photo), held fixed: its relative poses are
    predicted with its camera's own tilt (a view not listed is a level camera; taken as level, a photo pitched a few
    degrees makes every relative pose it is in look tens of sigmas off, and the robust loss drops them all)."""

    def __init__(self, graph: CityGraph, tile_xy: np.ndarray | None, registrations: Mapping[int, Registration],
                 observations: list[RelativeObservation], camera_height_m: float | np.ndarray, opts: AdjustOptions,
                 scales: list[ScaleObservation] | None = None, nodes: Sequence[int] | None = None,
                 view_tilts_deg: Mapping[str, tuple[float, float]] | None = None) -> None:
        self.graph, self.opts = graph, opts
        self.nodes = np.arange(graph.num_nodes) if nodes is None else np.asarray(nodes, int)
        col = np.full(graph.num_nodes, -1)          # graph node -> unknown's index (-1: not an unknown)
        col[self.nodes] = np.arange(len(self.nodes))
        self.n = len(self.nodes)
        self.xy = graph.xy[self.nodes]
        self.h = np.broadcast_to(np.asarray(camera_height_m, float), (self.n,))
        accuracy = opts.accuracy(graph)
        self.s_xy, self.s_yaw = accuracy.position_sigma_m, accuracy.yaw_sigma_deg
        W = gnss_prior_operator(graph, opts.gnss_correlation_m)
        if nodes is not None:     # an edge's nodes: its drive's correlation kept, nothing links it to other edges
            W = W[self.nodes][:, self.nodes]
        self.W = W / self.s_xy
        sat = np.array(sorted(registrations) if opts.use_satellite else [], dtype=int)
        regs = [registrations[i] for i in sat]
        self.sat_nodes = col[sat]
        self.sat_target = np.array([tile_xy[i] + r.offset_m for i, r in zip(sat, regs)]).reshape(-1, 2)
        # Whitening L^T with L L^T = inverse covariance, so that |L^T e|^2 is the Mahalanobis distance.
        self.sat_cov = np.array([r.cov_m2 for r in regs]).reshape(-1, 2, 2)
        self.sat_white = self._whitening(0.0)
        yaw_ok = [opts.use_satellite_yaw and math.isfinite(r.sigma_yaw_deg) for r in regs]
        self.yaw_nodes = self.sat_nodes[np.array(yaw_ok, bool)] if len(regs) else np.zeros(0, int)
        self.yaw_target = np.array([r.dyaw_deg for r, ok in zip(regs, yaw_ok) if ok])
        self.yaw_sigma0 = np.array([r.sigma_yaw_deg for r, ok in zip(regs, yaw_ok) if ok])
        self.yaw_sigma = self.yaw_sigma0.copy()
        obs = observations if opts.use_relative else []
        self.obs = obs
        self.a = col[np.array([o.node_a for o in obs], int)]
        self.b = col[np.array([o.node_b for o in obs], int)]
        self.ha = np.array([o.heading_a for o in obs], float)
        self.hb = np.array([o.heading_b for o in obs], float)
        tilts = view_tilts_deg or {}
        self.Ta = _tilts([tilts.get(o.view_a, (0.0, 0.0)) for o in obs])
        self.Tb = _tilts([tilts.get(o.view_b, (0.0, 0.0)) for o in obs])
        self.Rm = np.array([o.R for o in obs]).reshape(-1, 3, 3)
        self.dm = np.array([o.direction for o in obs]).reshape(-1, 3)
        self.rot_sigma0, self.dir_sigma0 = opts.relative.sigmas(np.array([o.inliers for o in obs], float))
        self.rot_sigma, self.dir_sigma = self.rot_sigma0.copy(), self.dir_sigma0.copy()
        self.baseline = np.maximum(np.linalg.norm(self.xy[self.b] - self.xy[self.a], axis=1), 1.0)
        self.scales = list(scales or []) if opts.use_relative and opts.use_scale else []
        self.abc = col[np.array([(o.node_a, o.node_b, o.node_c) for o in self.scales], int).reshape(-1, 3)]
        self.log_ratio = np.array([o.log_ratio for o in self.scales], float)
        self.ratio_sigma0 = np.array([o.sigma for o in self.scales], float) * opts.scale_sigma_factor
        self.ratio_sigma = self.ratio_sigma0.copy()
        a, b, cc = (self.xy[self.abc[:, k]] for k in range(3))
        self.spacing = np.maximum(0.5 * (np.linalg.norm(b - a, axis=1) + np.linalg.norm(cc - b, axis=1)), 1.0)
        self.n_prior = 3 * self.n
        self.max_nfev, self.verbose = 100, 0

    def _whitening(self, floor_m: float) -> np.ndarray:
        """L^T (K, 2, 2) with L L^T = (cov + floor^2 I)^-1, so that |L^T e|^2 is the Mahalanobis distance."""
        cov = self.sat_cov + np.eye(2) * floor_m ** 2
        return np.array([np.linalg.cholesky(np.linalg.inv(c)).T for c in cov]).reshape(-1, 2, 2)

    def set_floor(self, floor_m: float) -> None:
        """Floor the satellite sigmas (one pass of the graduated solve), and the scale ratios' as the same distance
        over the triplet's spacing: at full strength from metre-off positions, the ratios would fold a chain onto
        one end (a local minimum) before the tiles have pulled it into place. With ``opts.graduate_relative`` the
        relative poses too (the rotation's as the yaw's, the direction's as the floor over the pair's stored
        baseline; see the module docstring)."""
        self.sat_white = self._whitening(floor_m)
        self.yaw_sigma = np.hypot(self.yaw_sigma0, 2.0 * floor_m)
        self.ratio_sigma = np.hypot(self.ratio_sigma0, floor_m / self.spacing)
        if self.opts.graduate_relative:
            self.rot_sigma = np.hypot(self.rot_sigma0, 2.0 * floor_m)
            self.dir_sigma = np.hypot(self.dir_sigma0, floor_m / self.baseline)

    # ------------------------------------------------------------------ residuals
    def residuals(self, x: np.ndarray) -> np.ndarray:
        """All residuals (M,) for the stacked corrections x (3 N,) = [dx, dy, dyaw] per node; the first
        ``n_prior`` rows are the quadratic priors."""
        c = x.reshape(-1, 3)
        parts = [self.W @ c[:, 0], self.W @ c[:, 1], c[:, 2] / self.s_yaw]
        if len(self.sat_nodes):
            e = self.xy[self.sat_nodes] + c[self.sat_nodes, :2] - self.sat_target
            parts.append(np.einsum("kij,kj->ki", self.sat_white, e).ravel())
        if len(self.yaw_nodes):
            parts.append((c[self.yaw_nodes, 2] - self.yaw_target) / self.yaw_sigma)
        if len(self.obs):
            parts.append(self._relative(c).ravel())
        if len(self.scales):
            parts.append(self._scale(c))
        return np.concatenate(parts)

    def _scale(self, c: np.ndarray) -> np.ndarray:
        """(S,): predicted minus measured log spacing ratio per triplet, over its sigma."""
        xy = self.xy + c[:, :2]
        a, b, cc = xy[self.abc[:, 0]], xy[self.abc[:, 1]], xy[self.abc[:, 2]]
        ab = np.maximum(np.linalg.norm(b - a, axis=1), 1e-6)
        bc = np.maximum(np.linalg.norm(cc - b, axis=1), 1e-6)
        return (np.log(bc / ab) - self.log_ratio) / self.ratio_sigma

    def _relative(self, c: np.ndarray) -> np.ndarray:
        """(K, 6): rotation error (degrees / sigma) and direction difference (/ sigma) per observation."""
        Ra = self.Ta @ _rotations(self.ha + c[self.a, 2])
        Rb = self.Tb @ _rotations(self.hb + c[self.b, 2])
        pred = np.einsum("kij,klj->kil", Rb, Ra)                 # R_b R_a^T
        E = np.einsum("kij,klj->kil", self.Rm, pred)             # R_m pred^T: identity when they agree
        rot = np.degrees(0.5 * np.stack([E[:, 2, 1] - E[:, 1, 2], E[:, 0, 2] - E[:, 2, 0],
                                         E[:, 1, 0] - E[:, 0, 1]], axis=1)) / self.rot_sigma[:, None]
        Ca = np.column_stack([self.xy[self.a] + c[self.a, :2], self.h[self.a]])
        Cb = np.column_stack([self.xy[self.b] + c[self.b, :2], self.h[self.b]])
        d = np.einsum("kij,kj->ki", Ra, Cb - Ca)
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
        return np.hstack([rot, (d - self.dm) / self.dir_sigma[:, None]])

    def sparsity(self) -> sparse.csr_matrix:
        """Which unknowns each residual row depends on (M, 3 N)."""
        n, rows, cols = self.n, [], []
        W = self.W.tocoo()
        for comp in (0, 1):
            rows += (W.row + comp * n).tolist()
            cols += (3 * W.col + comp).tolist()
        rows += list(range(2 * n, 3 * n))
        cols += [3 * i + 2 for i in range(n)]
        r = 3 * n
        for i in self.sat_nodes:
            for k in range(2):
                rows += [r + k, r + k]
                cols += [3 * i, 3 * i + 1]
            r += 2
        for i in self.yaw_nodes:
            rows.append(r)
            cols.append(3 * i + 2)
            r += 1
        for a, b in zip(self.a, self.b):
            for k in range(6):
                for node in (a, b):
                    rows += [r + k] * 3
                    cols += [3 * node, 3 * node + 1, 3 * node + 2]
            r += 6
        for triplet in self.abc:
            for node in triplet:
                rows += [r, r]
                cols += [3 * node, 3 * node + 1]
            r += 1
        return sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(r, 3 * n))

    def loss(self, z: np.ndarray) -> np.ndarray:
        """scipy's callable loss (3, M) on z = residual^2: quadratic for the priors, Cauchy for the evidence."""
        c2 = self.opts.robust_scale ** 2
        out = np.empty((3, len(z)))
        out[0], out[1], out[2] = z, 1.0, 0.0
        e = z[self.n_prior:]
        out[0, self.n_prior:] = c2 * np.log1p(e / c2)
        out[1, self.n_prior:] = 1.0 / (1.0 + e / c2)
        out[2, self.n_prior:] = -1.0 / (c2 * (1.0 + e / c2) ** 2)
        return out

    # ------------------------------------------------------------------ solving
    def solve(self) -> Solution:
        """The graduated robust solve; BLAS held to one thread: lsmr's work is thousands of vector norms and dots,
        which multi-threaded OpenBLAS runs 5x slower on a busy 2-core machine (manhattan: 99 s against 21 s)."""
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1, user_api="blas"):
            return self._solve()

    def _solve(self) -> Solution:
        from scipy.optimize import least_squares

        x0 = np.zeros(3 * self.n)
        scale = np.tile([self.s_xy, self.s_xy, self.s_yaw], self.n)
        x, nfev, sparsity = x0, 0, self.sparsity()
        for floor in self.opts.graduated_floors:
            self.set_floor(floor)
            sol = least_squares(self.residuals, x, jac_sparsity=sparsity, loss=self.loss, x_scale=scale,
                                method="trf", tr_solver="lsmr", tr_options={"atol": 1e-12, "btol": 1e-12},
                                max_nfev=self.max_nfev, verbose=self.verbose)
            x, nfev = sol.x, nfev + sol.nfev
            if sol.status < 0:
                break
        c = sol.x.reshape(-1, 3)
        r = self.residuals(sol.x)
        weight = self.loss(r ** 2)[1]
        covariance = marginal_covariances(sparse.csr_matrix(sol.jac), self.n)
        sigma_xy, sigma_yaw = sigmas_of(covariance)
        sat_w = np.full(self.n, np.nan)
        k0 = self.n_prior
        if len(self.sat_nodes):
            w = weight[k0: k0 + 2 * len(self.sat_nodes)].reshape(-1, 2).min(axis=1)
            sat_w[self.sat_nodes] = w
            k0 += 2 * len(self.sat_nodes)
        k0 += len(self.yaw_nodes)
        rel_w = weight[k0: k0 + 6 * len(self.obs)].reshape(-1, 6).min(axis=1)
        scale_w = weight[k0 + 6 * len(self.obs):]
        info = {"success": bool(sol.success), "message": str(sol.message), "nfev": int(nfev),
                "cost_before": float(0.5 * np.sum(self.loss(self.residuals(x0) ** 2)[0])),
                "cost_after": float(sol.cost), "unknowns": int(3 * self.n), "residuals": int(len(r)),
                "satellite_nodes": int(len(self.sat_nodes)), "relative_observations": int(len(self.obs)),
                "scale_observations": int(len(self.scales))}
        if sol.status < 0:
            raise RefineError(f"the joint adjustment did not converge ({sol.message}); rerun with --no-relative or "
                              "check the inputs")
        return Solution(c[:, :2].copy(), c[:, 2].copy(), sigma_xy, sigma_yaw, covariance, sat_w, rel_w, scale_w, info)


def marginal_covariances(J: sparse.csr_matrix, n: int, batch: int = 256) -> np.ndarray:
    """Per node the marginal covariance (n, 3, 3) of its (dx, dy, dyaw) from (J^T J)^-1 (J: (M, 3 n), rows whitened,
    so the inverse is the covariance itself), its diagonal 3 x 3 blocks found by sparse LU solves in batches of
    columns. With a robust loss, ``least_squares``' ``jac`` carries the loss's weights (its Gauss-Newton Hessian)."""
    from scipy.sparse.linalg import splu

    H = (J.T @ J).tocsc()
    H = H + sparse.identity(H.shape[0], format="csc") * 1e-12 * max(float(H.diagonal().max()), 1.0)
    lu = splu(H)
    out = np.empty((n, 3, 3))
    for start in range(0, n, batch):
        nodes = np.arange(start, min(start + batch, n))
        cols = (3 * nodes[:, None] + np.arange(3)).ravel()
        rhs = np.zeros((3 * n, len(cols)))
        rhs[cols, np.arange(len(cols))] = 1.0
        sol = lu.solve(rhs)
        for k, node in enumerate(nodes):
            block = sol[3 * node: 3 * node + 3, 3 * k: 3 * k + 3]
            out[node] = 0.5 * (block + block.T)
    return out


def sigmas_of(covariance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per node the position sigma (larger semi-axis, metres) and yaw sigma (degrees) of marginal covariances
    (n, 3, 3)."""
    s_xy = np.sqrt(np.maximum(np.linalg.eigvalsh(covariance[:, :2, :2])[:, -1], 0.0))
    s_yaw = np.sqrt(np.maximum(covariance[:, 2, 2], 0.0))
    return s_xy, s_yaw

