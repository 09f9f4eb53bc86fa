"""Pose priors of an edge (the paper's "Pose Priors", computed offline with more RANSAC iterations than online).

For each direction along an edge (facing u -> v, and v -> u) the views of consecutive chain nodes are matched and
their relative pose estimated. The metadata poses of the edge's nodes are then adjusted, all at once, to agree with
those relative poses (rotation and translation direction) and with their own metadata (GNSS position and compass yaw
priors): the adjustment of ``peng-geo refine`` (:class:`peng_geo.references.adjustment.Problem`) on the edge's nodes,
without satellite or spacing ratios (robust least squares on residuals in units of their sigma; the Cauchy loss makes
the pull of a gross outlier such as a relative pose locked onto a repeated facade vanish; relative poses with fewer
than ``adjust_min_inliers`` inliers are left out). Relative geometry cannot remove the offset a drive's positions
share (GNSS errors are correlated along it, and the GNSS prior says so); it removes the scatter between neighbours,
the yaw jitter, and junction nodes disagreeing with the drive. Metric 3D points are then triangulated between
consecutive views with the adjusted poses (per pair, for refinement's spacing ratios), and, what stage 2 localises
against, **one consistent cloud per direction**: the matches of every pair of views up to ``cloud_max_span`` apart
whose frusta overlap (``references.covisibility``) are joined into multi-view tracks and each track is triangulated
once from all its observations by maximum likelihood (``solvers.tracks``), so neighbouring references' points agree.
The edge's median rotation per direction is the rotation of the median adjusted heading (the paper's zeta_r^E).

Panorama crops face along the road, so an edge has a chain per direction (views facing u -> v, and v -> u). A
perspective photo is a fully posed camera that may face anywhere (a facade across the path): it joins both
directions' chains, and which photos share structure is decided by their frustum overlap, not their heading (the
relative pose of a photo is measured with its first covisible successor, ``relative_pairs``). The
level-camera adjustment above applies to level crops only; an edge with tilted photos keeps its metadata poses
(with exact metadata nothing is to adjust; noisy photo metadata is refined by bundle adjustment with priors, see
``adjust_photos``).

**Photos whose GNSS is metres off** (``PriorOptions.image_chain``, metadata sigma >= ``image_chain_min_sigma_m``):
a cloud triangulated from such poses keeps only the matches their errors happen to explain, and an adjustment with
independent per-pose priors stays near them; GNSS errors are also correlated along a capture, which such priors
misread as independent. So the references are made consistent from their images (one adjustment of the store's
relative poses and multi-view tracks, not pycolmap's incremental mapper: the store already holds the matches and
relative poses of exactly the pairs that matter, and an edge is a chain, not an unordered collection): every pair
within ``cloud_max_span`` is matched, whatever the metadata frusta say (``_measure``); the photos are chained along
their relative poses, strongest link first, with baselines from the points a view shares with both its pairs
(``chain_from_images``); the bundle adjustment then runs on the pixels alone (``adjust_photos_from_images``,
COLMAP's Ceres solver) and a horizontal similarity places the result on the GNSS: the GNSS decides where the chain
lies and how long it is, the images how its cameras sit relative to each other. A chain that fits the GNSS worse
than twice its sigma holds a wrong relative pose and is not used (the metadata start is kept, and said in the
edge's ``adjustment`` report).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np

from peng_geo.errors import ReferenceStoreError
from peng_geo.geo import horizontal_similarity, wrap_deg
from peng_geo.graph.model import CityGraph
from peng_geo.imagery import camera_rotation
from peng_geo.references.adjustment import AdjustOptions, Problem
from peng_geo.references.covisibility import frustum_overlap
# The edge file's value types and its reading and writing (read_edge_prior / write_edge_prior re-exported here).
from peng_geo.references.edge_prior import (DIRECTIONS, EdgeCloud, EdgePrior, PairPrior,  # noqa: F401
                                            read_edge_prior, write_edge_prior)
from peng_geo.references.observations import MetadataAccuracy, RelativeObservation
from peng_geo.references.store import PriorOptions, ReferenceStore
from peng_geo.references.views import View, closest_view
from solvers import Pose, estimate_relative_pose, triangulate
from solvers.tracks import PairLinks, build_tracks


@dataclass(frozen=True)
class _Measured:
    """The matches of two consecutive views (photos: covisible successors) facing ``direction``, and their relative
    pose where RANSAC found one (``observation``, the one relative-observation type, None where it failed): what the
    edge's triangulation and chaining need besides the observation, the views themselves and their matches."""

    direction: str
    view_a: View
    view_b: View
    observation: RelativeObservation | None
    kpts_a: np.ndarray      # (M, 2) pixels in a, one row per match
    kpts_b: np.ndarray      # (M, 2) pixels in b
    index: np.ndarray       # (M, 2) keypoint indices of the matches

    @property
    def relative(self) -> Pose | None:
        """The relative pose cam_b-from-cam_a (|t| = 1), None where RANSAC failed."""
        return None if self.observation is None else self.observation.pose

    @property
    def inliers(self) -> int:
        return 0 if self.observation is None else self.observation.inliers


def chain_headings(store: ReferenceStore, edge: int) -> list[tuple[int, float]]:
    """(node, forward heading) along ``edge`` from u to v; the forward heading faces towards v."""
    g = store.graph
    e = g.edges[edge]
    out = [(e.u, e.bearing_u_deg)]
    for node, along in zip(e.secondary, e.offsets_m):
        out.append((node, g.edge_direction_deg(edge, along)))
    out.append((e.v, (e.bearing_v_deg + 180.0) % 360.0 if math.isfinite(e.bearing_v_deg) else math.nan))
    return out


def chain_views(store: ReferenceStore, edge: int, direction: str, trust_frusta: bool = True) -> list[View]:
    """The views along ``edge`` usable by a query facing ``direction``, in chain order u -> v: per node its crop
    facing that way (within ``PriorOptions.view_heading_tolerance_deg`` of the road), and its photos whatever they
    face (see the module docstring); a photo whose metadata frustum overlaps no other view of the chain is left out
    (it cannot be triangulated), unless ``trust_frusta`` is False (photos chained from their images: their metadata
    frusta are not to be trusted)."""
    flip = 0.0 if direction == "forward" else 180.0
    tolerance = store.config.priors.view_heading_tolerance_deg
    views: list[View] = []
    for node, heading in chain_headings(store, edge):
        node_views = store.views_of(node)
        photos = [v for v in node_views if not v.is_crop]
        crops = [v for v in node_views if v.is_crop]
        picked = list(photos)
        if crops and math.isfinite(heading):
            v = closest_view(crops, (heading + flip) % 360.0, max_diff_deg=tolerance)
            if v is not None:
                picked.append(v)
        for v in picked:
            if all(w.name != v.name for w in views):
                views.append(v)
    if any(not v.is_crop for v in views) and trust_frusta:
        min_overlap = store.config.priors.min_covisibility
        views = [v for v in views if any(w is not v and frustum_overlap(v.camera, v.pose, w.camera, w.pose)
                                         >= min_overlap for w in views)]
    return views


def covisible_pairs(views: list[View], max_span: int, min_overlap: float) -> list[tuple[int, int]]:
    """Pairs (i, j), i < j <= i + max_span, of chain views whose frusta overlap at least ``min_overlap``; consecutive
    crops of panoramas are always paired (they face the same way along the road)."""
    out = []
    for i in range(len(views)):
        for j in range(i + 1, min(len(views), i + max_span + 1)):
            a, b = views[i], views[j]
            if (j == i + 1 and a.is_crop and b.is_crop) or \
                    frustum_overlap(a.camera, a.pose, b.camera, b.pose) >= min_overlap:
                out.append((i, j))
    return out


def relative_pairs(pairs: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """The pairs whose relative pose is measured (for the level-camera adjustment and ``peng-geo refine``): each view
    with its first covisible successor. Along a panorama chain that is the next view; along a photo chain, whose
    photos face either way or the side, the next photo that sees the same scene (a pair facing apart has no relative
    pose to find, and its RANSAC would only spend its full iteration budget on outliers)."""
    first: dict[int, int] = {}
    for i, j in pairs:
        first.setdefault(i, j)
    return sorted(first.items())


def _measure(store: ReferenceStore, matcher: Any, edge: int, by_images: bool) -> \
        tuple[dict[str, list[View]], list[_Measured], dict[tuple[str, str], Any]]:
    """Per direction the chain views and the relative poses of ``relative_pairs``; and the matches of every covisible
    pair (for the edge's cloud), each pair matched once even when it serves both directions.

    Photos whose metadata is metres off (``by_images``: :func:`_chained_from_images`) cannot be paired by their metadata frusta (a
    flipped compass, 5 m of GNSS): every pair within ``cloud_max_span`` is matched, and the relative pose of each
    with at least twice ``adjust_min_inliers`` matches is estimated (a pair facing apart has few, and its RANSAC
    would spend its whole budget on outliers)."""
    opts = store.config.priors
    views_by_dir, measured, matches = {}, [], {}

    def match(va: View, vb: View) -> Any:
        key = (va.name, vb.name)
        if key not in matches:
            matches[key] = matcher.match_features(store.features(va), store.features(vb))
        return matches[key]

    relatives: dict[tuple[str, str], Any] = {}
    for direction in DIRECTIONS:
        views = chain_views(store, edge, direction, trust_frusta=not by_images)
        views_by_dir[direction] = views
        pairs = covisible_pairs(views, opts.cloud_max_span, 0.0 if by_images else opts.min_covisibility)
        measure = set(pairs if by_images else relative_pairs(pairs))
        for i, j in pairs:
            va, vb = views[i], views[j]
            m = match(va, vb)
            if (i, j) not in measure or (by_images and len(m.keypoints0) < 2 * opts.adjust_min_inliers):
                continue
            if (va.name, vb.name) not in relatives:
                relatives[(va.name, vb.name)] = estimate_relative_pose(
                    m.keypoints0, m.keypoints1, va.camera, vb.camera, method=opts.relative_method,
                    max_error_px=opts.max_error_px, max_iterations=opts.max_iterations, min_inliers=opts.min_inliers,
                    seed=0)
            rel = relatives[(va.name, vb.name)]
            # Every match is kept for triangulation: its reprojection error under the (adjusted) known poses is
            # the check, and it keeps points that the 1-pixel epipolar RANSAC threshold would drop.
            obs = RelativeObservation.from_pose(va, vb, rel.pose, rel.num_inliers, "edge") if rel.success else None
            measured.append(_Measured(direction, va, vb, obs, m.keypoints0, m.keypoints1, m.indices))
    return views_by_dir, measured, matches


def build_cloud(views: list[View], poses: dict[str, Pose], matches: dict[tuple[str, str], Any],
                max_error_px: float, min_angle_deg: float) -> EdgeCloud | None:
    """The consistent cloud of ``views`` from the matches of their covisible pairs (module docstring); None when
    fewer than two views or no point survives."""
    if len(views) < 2:
        return None
    col = {v.name: k for k, v in enumerate(views)}
    links = [PairLinks(col[a], col[b], m.indices[:, 0], m.indices[:, 1], m.keypoints0, m.keypoints1)
             for (a, b), m in matches.items() if a in col and b in col and len(m)]
    if not links:
        return None
    tm = build_tracks(links, [(v.camera, poses[v.name]) for v in views], max_error_px, min_angle_deg)
    ids = np.flatnonzero(tm.valid)
    if len(ids) == 0:
        return None
    compact = np.full(len(tm.valid), -1)
    compact[ids] = np.arange(len(ids))
    keep = tm.kept & tm.valid[tm.obs.point]
    keys = np.array(tm.obs_key, dtype=np.int64)
    keypoints, tracks = {}, {}
    for k, v in enumerate(views):
        mine = keep & (tm.obs.view == k)
        if mine.any():
            keypoints[v.name] = keys[mine]
            tracks[v.name] = compact[tm.obs.point[mine]]
    pairs = tuple((views[p.a].name, views[p.b].name) for p in links)
    return EdgeCloud(tm.points[ids], keypoints, tracks, pairs)


def _adjusted_pose(view: View, correction: np.ndarray) -> Pose:
    """The view's pose with its node's correction (dx, dy metres, dyaw degrees) applied."""
    C = view.pose.center + np.array([correction[0], correction[1], 0.0])
    return Pose.from_center(camera_rotation(view.heading_deg + correction[2]), C)


#: Function evaluations per pass of an edge's adjustment (see :func:`adjust_edge`).
EDGE_MAX_EVALUATIONS = 1000


def edge_adjust_options(accuracy: MetadataAccuracy) -> AdjustOptions:
    """The options of the per-edge adjustment: refine's (the same relative-pose accuracy, robust loss and GNSS
    correlation along a drive) with the edge's metadata accuracy, and without what an edge does not have: satellite
    registrations, and spacing ratios (measured from the points this adjustment's poses triangulate). Refine's
    graduated floors loosen the relative poses instead of the satellite's (``graduate_relative``): a node whose
    stored position is metres off is pulled in by its pairs while they are loose, before a wrong observation that its
    offset happens to fit can outvote the right one (``peng_geo.references.adjustment``)."""
    return AdjustOptions(gnss_sigma_m=accuracy.position_sigma_m, yaw_sigma_deg=accuracy.yaw_sigma_deg,
                         use_satellite=False, use_scale=False, graduate_relative=True)


def adjust_edge(store: ReferenceStore, views: list[View], measured: list[_Measured]) -> \
        tuple[dict[int, np.ndarray], dict[int, np.ndarray], dict[str, Any]]:
    """Per node of the edge, the correction (3,) = (dx, dy metres, dyaw degrees) that best explains the relative
    poses with at least ``adjust_min_inliers`` inliers and the metadata priors: refine's adjustment
    (:class:`~peng_geo.references.adjustment.Problem`) on the edge's nodes, with :func:`edge_adjust_options`; and
    the covariance (3, 3) of each node's adjusted (x, y, yaw) (the solution's marginal; the metadata's own,
    :func:`metadata_covariance`, where nothing was adjusted). Every view is level (the problem's cameras are). Exact
    metadata (a zero sigma) is not adjusted."""
    opts = store.config.priors
    accuracy = opts.accuracy(store.graph)
    nodes = sorted({v.node for v in views})
    usable = [m.observation for m in measured if m.observation is not None and m.inliers >= opts.adjust_min_inliers]
    info: dict[str, Any] = {"nodes": len(nodes), "relative_poses": len(usable), "adjusted": False}
    zero = {n: np.zeros(3) for n in nodes}
    unadjusted = node_metadata_covariances(store.graph, nodes, accuracy)
    if not opts.adjust or not usable or accuracy.exact:
        return zero, unadjusted, info
    height = {v.node: float(v.pose.center[2]) for v in views}     # a node's views share its camera centre
    problem = Problem(store.graph, None, {}, usable, np.array([height[n] for n in nodes]),
                      edge_adjust_options(accuracy), nodes=nodes)
    # An edge's problem is small (3 unknowns per node); metres-off metadata (the hard city's 3 m) can need several
    # hundred evaluations in the last pass, and refine's 100 left 4 of the hard demo's 49 edges at their metadata
    # poses (their clouds then metres off, and refine's spacing ratios from them wrong: 13 nodes 3-7 m off).
    problem.max_nfev = EDGE_MAX_EVALUATIONS
    sol = problem.solve()
    shift = np.hypot(sol.dxy[:, 0], sol.dxy[:, 1])
    # A pass that stops at its evaluation limit with a lower cost than the metadata's is still the better fit.
    better = sol.info["success"] or sol.info["cost_after"] < sol.info["cost_before"]
    info.update(adjusted=bool(better), converged=sol.info["success"], evaluations=sol.info["nfev"],
                cost_before=sol.info["cost_before"], cost_after=sol.info["cost_after"], max_shift_m=float(shift.max()),
                max_yaw_deg=float(np.abs(sol.dyaw).max()))
    if not better:
        return zero, unadjusted, info
    corrections = {n: np.array([*sol.dxy[k], sol.dyaw[k]]) for k, n in enumerate(nodes)}
    if declared_node_covariances(store.graph) is not None:
        # A refined city's per-node sigmas already hold the relative evidence this adjustment uses again (refine
        # adjusted every node with it), and this problem's prior is their median: its marginal would count that
        # evidence twice and lose what refine knows per node (mid-block nodes far from a good tile are 3-4x less
        # certain than junctions). Measured on the refined demo: truths inside 2.486 x refine's sigma, 97.9 %.
        return corrections, unadjusted, info
    return corrections, {n: sol.covariance[k] for k, n in enumerate(nodes)}, info


def metadata_covariance(accuracy: MetadataAccuracy) -> np.ndarray:
    """The covariance (3, 3) of a reference's (x, y, yaw) as its metadata states it (zero for exact metadata)."""
    return np.diag([accuracy.position_sigma_m ** 2, accuracy.position_sigma_m ** 2, accuracy.yaw_sigma_deg ** 2])


def declared_node_covariances(graph: CityGraph) -> np.ndarray | None:
    """Per node the covariance (N, 3, 3) of its (x, y m, yaw deg) where the graph declares it (a refined city:
    refine's marginals, ``metadata["refine"]["covariance"]``; a refined city older than that declares only
    ``sigma_xy_m`` / ``sigma_yaw_deg``, the larger semi-axis, read as an isotropic covariance: the cautious reading),
    else None."""
    refined = graph.metadata.get("refine")
    if not isinstance(refined, dict) or "sigma_xy_m" not in refined:
        return None
    n = graph.num_nodes
    if "covariance" in refined:
        cov = np.asarray(refined["covariance"], float)
        if cov.shape != (n, 3, 3) or not np.all(np.isfinite(cov)):
            raise ReferenceStoreError(f"graph metadata refine.covariance holds {cov.shape} values for {n} nodes "
                                      "(or non-finite ones); rerun `peng-geo refine`")
        return cov
    s_xy, s_yaw = np.asarray(refined["sigma_xy_m"], float), np.asarray(refined["sigma_yaw_deg"], float)
    if s_xy.shape != (n,) or s_yaw.shape != (n,):
        raise ReferenceStoreError(f"graph metadata refine.sigma_xy_m / sigma_yaw_deg hold {s_xy.shape} / "
                                  f"{s_yaw.shape} values for {n} nodes")
    cov = np.zeros((n, 3, 3))
    cov[:, 0, 0] = cov[:, 1, 1] = s_xy ** 2
    cov[:, 2, 2] = s_yaw ** 2
    return cov


def node_metadata_covariances(graph: CityGraph, nodes: Iterable[int], accuracy: MetadataAccuracy) -> \
        dict[int, np.ndarray]:
    """Per node of ``nodes`` the covariance (3, 3) of its (x, y, yaw) as the metadata states it: its own where the
    graph declares per-node covariances (:func:`declared_node_covariances`, read once), else
    :func:`metadata_covariance`."""
    declared = declared_node_covariances(graph)
    if declared is None:
        return {int(n): metadata_covariance(accuracy) for n in nodes}
    return {int(n): declared[n] for n in nodes}


def compute_edge_prior(store: ReferenceStore, matcher: Any, edge: int) -> EdgePrior:
    """Measure, adjust and triangulate one edge (see the module docstring)."""
    opts = store.config.priors
    by_images = _chained_from_images(store, edge)
    views_by_dir, measured, matches = _measure(store, matcher, edge, by_images)
    all_views = {v.name: v for vs in views_by_dir.values() for v in vs}
    level = all(v.is_level for v in all_views.values())
    if level:
        corrections, covariances, info = adjust_edge(store, list(all_views.values()), measured)
        poses = {name: _adjusted_pose(v, corrections.get(v.node, np.zeros(3))) for name, v in all_views.items()}
    else:   # tilted photos: the level-camera model does not apply; bundle adjustment with priors below
        # ... and their uncertainty is the metadata's: the photo bundle adjustment's own is not propagated
        corrections, info = {}, {"nodes": len({v.node for v in all_views.values()}), "adjusted": False}
        covariances = node_metadata_covariances(store.graph, {v.node for v in all_views.values()},
                                                opts.accuracy(store.graph))
        poses = {name: v.pose for name, v in all_views.items()}
    if by_images:   # photos only (never all level)
        # Metres-off GNSS: a cloud triangulated from it keeps only the matches its errors happen to explain, and the
        # adjustment then stays near it (forward motion trades a camera's error along the road for its points'
        # depths). Poses chained from the images' own relative poses start it where the images agree.
        chained, chain_info = chain_from_images(list(all_views.values()), measured, poses, opts.adjust_min_inliers,
                                                opts.accuracy(store.graph).position_sigma_m)
        poses = {**poses, **chained}
        info["image_chain"] = chain_info
    clouds = _clouds(views_by_dir, poses, matches, opts)
    if not level and opts.bundle_adjust:
        # Metres-off metadata keeps only the matches its poses happen to explain; each pass adjusts poses and cloud
        # together, and the cloud rebuilt with the adjusted poses gains the matches they now explain. Chained from
        # the images, the poses are adjusted from the pixels alone and placed on the GNSS afterwards.
        adjust = adjust_photos_from_images if info.get("image_chain", {}).get("used") else adjust_photos
        for k in range(opts.ba_passes):
            poses, ba_info = adjust(store, views_by_dir, poses, clouds)
            if not ba_info.get("adjusted"):
                break
            before = _cloud_size(clouds)
            clouds = _clouds(views_by_dir, poses, matches, opts)
            after = _cloud_size(clouds)
            info.update(ba_info, passes=k + 1, cloud_points=after)
            if after < 1.1 * before and adjust is adjust_photos:
                break
    pairs: dict[str, list[PairPrior]] = {d: [] for d in DIRECTIONS}
    for m in measured:
        pa, pb = poses[m.view_a.name], poses[m.view_b.name]
        X, valid = triangulate(m.kpts_a, m.kpts_b, m.view_a.camera, pa, m.view_b.camera, pb,
                               max_reprojection_error_px=opts.triangulation_max_error_px,
                               min_triangulation_angle_deg=opts.min_triangulation_angle_deg, min_depth=0.5,
                               refine_iterations=opts.triangulation_refine_iterations)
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
    return EdgePrior(edge, {d: [v.name for v in views_by_dir[d]] for d in DIRECTIONS}, poses, pairs, median, info,
                     clouds, covariances)


def _chained_from_images(store: ReferenceStore, edge: int) -> bool:
    """Whether the edge's photos are chained from their images (``PriorOptions.image_chain``): photos, adjusted, and
    metadata at least ``image_chain_min_sigma_m`` off."""
    opts = store.config.priors
    views = [v for node, _ in chain_headings(store, edge) for v in store.views_of(node)]
    return (opts.bundle_adjust and opts.image_chain and bool(views) and not all(v.is_level for v in views)
            and opts.accuracy(store.graph).position_sigma_m >= opts.image_chain_min_sigma_m)


#: Chained (or image-adjusted) poses that fit the metadata worse than this many of its sigmas (RMS) are rejected.
CHAIN_MAX_FIT_SIGMAS = 2.0


def chain_from_images(views: list[View], measured: list[_Measured], poses: dict[str, Pose],
                      min_inliers: int, max_sigma_m: float = math.inf) -> tuple[dict[str, Pose], dict[str, Any]]:
    """Poses of the views chained along their measured relative poses, placed on the metadata by a similarity fit.

    From the first view of the largest connected set, each measured pair (a, b) places b: ``R_b = R_ab R_a`` and
    ``C_b = C_a + s R_a^T d`` with d the images' direction to b (unit, a's frame). The baseline s comes from the
    images too: the points the shared view sees in both of its pairs give the ratio of the two baselines
    (:func:`_baseline_ratio`: their depths in units of each baseline), so the chain's shape is the images' alone;
    where no ratio is measured (too few shared points) the metadata's distance is used. The chain is then scaled,
    turned about the vertical and shifted to fit the metadata positions (least squares): the GNSS decides where
    the chain lies and how long it is, the images how its cameras sit relative to each other. Views outside the set
    keep their metadata pose. A chain that fits the metadata worse than CHAIN_MAX_FIT_SIGMAS x ``max_sigma_m``
    (RMS) holds a wrong relative pose and is not used. Returns ({view: pose}, a summary).
    """
    links = list({(m.view_a.name, m.view_b.name): m for m in measured
                  if m.relative is not None and m.inliers >= min_inliers}.values())
    placed, from_images = _chain(_start_of_largest_set([v.name for v in views], links), links, poses)
    if len(placed) < 3:
        return {}, {"used": False, "reason": f"only {len(placed)} views linked by relative poses (3 needed)"}
    out, scale, residual = _placed_on_metadata(placed, poses)
    rms = float(np.sqrt(np.mean(residual ** 2)))
    if rms > CHAIN_MAX_FIT_SIGMAS * max_sigma_m:
        return {}, {"used": False, "reason": f"the chained poses fit the metadata to {rms:.2f} m RMS, more than "
                                             f"{CHAIN_MAX_FIT_SIGMAS:g} x its {max_sigma_m:g} m sigma: a wrong "
                                             "relative pose; the metadata start is kept"}
    return out, {"used": True, "views": len(out), "links": len(links), "baselines_from_images": from_images,
                 "scale": scale, "fit_rms_m": rms, "fit_max_m": float(residual.max())}


def _placed_on_metadata(shaped: dict[str, Pose], metadata: dict[str, Pose]) -> tuple[dict[str, Pose], float,
                                                                                     np.ndarray]:
    """``shaped`` (poses whose relative placement is the images') scaled, turned about the vertical and shifted to
    fit their ``metadata`` poses' centres (:func:`_fit_about_vertical`). Returns (the placed poses, the scale, the
    (N,) residual distances to the metadata centres)."""
    names = list(shaped)
    meta_c = np.stack([metadata[n].center for n in names])
    scale, Rz, shift = _fit_about_vertical(np.stack([shaped[n].center for n in names]), meta_c)
    out = {n: Pose.from_center(shaped[n].R @ Rz.T, scale * (Rz @ shaped[n].center) + shift) for n in names}
    return out, float(scale), np.linalg.norm(np.stack([out[n].center for n in names]) - meta_c, axis=1)


def _start_of_largest_set(names: list[str], links: list[_Measured]) -> str:
    """The first view (in chain order) of the largest set of views the links connect."""
    root = {n: n for n in names}

    def find(n: str) -> str:
        while root[n] != n:
            root[n] = root[root[n]]
            n = root[n]
        return n
    for m in links:
        root[find(m.view_a.name)] = find(m.view_b.name)
    sizes: dict[str, int] = {}
    for n in names:
        sizes[find(n)] = sizes.get(find(n), 0) + 1
    return next(n for n in names if sizes[find(n)] == max(sizes.values()))


def _chain(start: str, links: list[_Measured], poses: dict[str, Pose]) -> tuple[dict[str, Pose], int]:
    """Place every view reachable from ``start`` through ``links`` (``start`` at its metadata pose), always by the
    link with most inliers that reaches an unplaced view (Prim's order: a weak pair across the chain never places a
    view a strong neighbour can); returns the poses and how many baselines came from the images' ratios."""
    placed = {start: poses[start]}
    arrived: dict[str, tuple[_Measured, float]] = {}   # view -> (the link that placed it, that link's baseline)
    depths: dict[int, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
    from_images = 0
    while True:
        frontier = [m for m in links if (m.view_a.name in placed) != (m.view_b.name in placed)]
        if not frontier:
            break
        m = max(frontier, key=lambda q: q.inliers)
        a, b = m.view_a.name, m.view_b.name
        known, new = (a, b) if a in placed else (b, a)
        baseline = float(np.linalg.norm(poses[b].center - poses[a].center))
        if known in arrived:
            prev, prev_base = arrived[known]
            ratio = _baseline_ratio(prev, m, known, depths)
            if ratio is not None:
                baseline, from_images = prev_base * ratio, from_images + 1
        R_ab, t_ab = m.relative.R, m.relative.t          # x_b = R_ab x_a + t_ab, |t_ab| = 1
        if known == a:
            pa = placed[a]
            placed[b] = Pose.from_center(R_ab @ pa.R, pa.center + baseline * (pa.R.T @ (-R_ab.T @ t_ab)))
        else:
            pb = placed[b]
            placed[a] = Pose.from_center(R_ab.T @ pb.R, pb.center + baseline * (pb.R.T @ t_ab))
        arrived[new] = (m, baseline)
    return placed, from_images


#: A baseline ratio needs at least this many points seen by the shared view in both pairs.
MIN_RATIO_POINTS = 8   # a median of 8 log-ratios is still far better than a GNSS distance metres off


def _baseline_ratio(first: _Measured, second: _Measured, shared: str,
                    cache: dict[int, dict[str, tuple[np.ndarray, np.ndarray]]]) -> float | None:
    """|baseline of second| / |baseline of first|, two links that share view ``shared``: a point the shared view
    sees in both has depth d1 in units of the first baseline and d2 in units of the second, so the ratio is d1/d2
    (median over the shared points). None with fewer than MIN_RATIO_POINTS."""
    k1, d1 = _unit_depths(first, shared, cache)
    k2, d2 = _unit_depths(second, shared, cache)
    _, i1, i2 = np.intersect1d(k1, k2, return_indices=True)
    if len(i1) < MIN_RATIO_POINTS:
        return None
    return float(np.exp(np.median(np.log(d1[i1] / d2[i2]))))


def _unit_depths(m: _Measured, view: str, cache: dict) -> tuple[np.ndarray, np.ndarray]:
    """(keypoint indices in ``view``, depths in ``view``'s frame in units of the pair's baseline) of the pair's
    matches triangulated with its relative pose (camera a at the origin, |t| = 1); unique keypoints only."""
    per_link = cache.setdefault(id(m), {})
    if view not in per_link:
        rel = m.relative
        X, ok = triangulate(m.kpts_a, m.kpts_b, m.view_a.camera, Pose(np.eye(3), np.zeros(3)), m.view_b.camera,
                            rel, max_reprojection_error_px=2.0, min_triangulation_angle_deg=0.5, min_depth=0.01)
        side = 0 if view == m.view_a.name else 1
        depth = X[:, 2] if side == 0 else (X @ rel.R.T + rel.t)[:, 2]
        keys, d = m.index[ok, side], depth[ok]
        _, first = np.unique(keys, return_index=True)
        per_link[view] = (keys[first], d[first])
    return per_link[view]


def _fit_about_vertical(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """The scale, rotation about z (3, 3) and shift (3,) minimising |scale Rz src + shift - dst|^2 over (N, 3)
    points: the horizontal similarity (:func:`peng_geo.geo.horizontal_similarity`); the heights follow the scale."""
    scale, R2, _ = horizontal_similarity(src[:, :2], dst[:, :2])
    Rz = np.eye(3)
    Rz[:2, :2] = R2
    return scale, Rz, dst.mean(0) - scale * (Rz @ src.mean(0))


def _cloud_size(clouds: dict[str, EdgeCloud | None]) -> int:
    return max((len(c.points3D) for c in clouds.values() if c is not None), default=0)


def _clouds(views_by_dir: dict[str, list[View]], poses: dict[str, Pose], matches: dict, opts: Any) -> \
        dict[str, EdgeCloud | None]:
    """One cloud per direction (shared when both directions hold the same views, as photo edges do)."""
    clouds: dict[str, EdgeCloud | None] = {}
    for d in DIRECTIONS:
        names = [v.name for v in views_by_dir[d]]
        same = next((o for o in clouds if [v.name for v in views_by_dir[o]] == names), None)
        clouds[d] = clouds[same] if same is not None else build_cloud(
            views_by_dir[d], poses, matches, opts.triangulation_max_error_px, opts.cloud_min_angle_deg)
    return clouds


def adjust_photos(store: ReferenceStore, views_by_dir: dict[str, list[View]], poses: dict[str, Pose],
                  clouds: dict[str, EdgeCloud | None]) -> tuple[dict[str, Pose], dict[str, Any]]:
    """Bundle adjustment of the edge's photo references and their cloud, the metadata as priors
    (``solvers.bundle_adjust_with_priors``): positions with the GNSS sigma, headings with the compass sigma, pitch
    and roll with theirs (:func:`tilt_sigmas_deg`), each floored (``ba_min_center_sigma_m``,
    ``ba_min_rotation_sigma_deg``) because no metadata is exact: "exact" positions from a survey still carry
    centimetres, and an INS rotation can be half a degree off (measured on KITTI: 0.2-0.8
    deg between the ground-truth and the images' relative rotations over its first 16 frames). Returns the refined
    poses (every other pose unchanged) and a summary."""
    from solvers import PosePriors, bundle_adjust_with_priors, rotation_error_deg

    opts = store.config.priors
    accuracy = opts.accuracy(store.graph)
    sigma_xy = max(accuracy.position_sigma_m, opts.ba_min_center_sigma_m)
    sigma_rot = max(accuracy.yaw_sigma_deg, opts.ba_min_rotation_sigma_deg)
    problem = _cloud_problem(store, views_by_dir, poses, clouds, min_views=2)
    if problem is None:
        return poses, {"adjusted": False, "reason": "no cloud to adjust"}
    cloud, views, names, obs, cams, before = problem
    tilt = np.maximum(tilt_sigmas_deg(store.graph, opts, [views[n].node for n in names]),
                      opts.ba_min_rotation_sigma_deg)
    priors = PosePriors(np.stack([views[n].pose.center for n in names]), np.stack([views[n].pose.R for n in names]),
                        sigma_xy, sigma_rot, tilt)
    X, refined, err = bundle_adjust_with_priors(cloud.points3D, obs, cams, priors, scale_px=1.0)
    out = dict(poses)
    out.update({n: p for n, p in zip(names, refined)})
    shifts = [float(np.linalg.norm(p.center - views[n].pose.center)) for n, p in zip(names, refined)]
    turns = [rotation_error_deg(p.R, views[n].pose.R) for n, p in zip(names, refined)]
    return out, {"adjusted": True, "method": "bundle adjustment with pose priors", "views": len(names),
                 "points": len(X), "sigma_center_m": sigma_xy, "sigma_rotation_deg": sigma_rot,
                 "sigma_tilt_deg_median": float(np.median(tilt)),
                 "median_error_px_before": float(np.median(before)), "median_error_px_after": float(np.median(err)),
                 "max_shift_m": float(max(shifts)), "max_rotation_deg": float(max(turns))}


def tilt_sigmas_deg(graph: CityGraph, opts: PriorOptions, nodes: list[int]) -> np.ndarray:
    """The pitch and roll sigma (degrees) of each node's photo (K,): as configured
    (``PriorOptions.attitude_sigma_deg``), else its camera's own (``NodeCamera.attitude_sigma_deg``: e.g. refine's
    estimate from its lines), else the graph's declared ``attitude_sigma_deg``, else the yaw's."""
    if opts.attitude_sigma_deg is not None:
        return np.full(len(nodes), float(opts.attitude_sigma_deg))
    accuracy = opts.accuracy(graph)
    own = [graph.cameras[n].attitude_sigma_deg if graph.cameras[n] is not None else None for n in nodes]
    return np.array([accuracy.tilt_sigma_deg if s is None else s for s in own], float)


def adjust_photos_from_images(store: ReferenceStore, views_by_dir: dict[str, list[View]], poses: dict[str, Pose],
                              clouds: dict[str, EdgeCloud | None]) -> tuple[dict[str, Pose], dict[str, Any]]:
    """Bundle adjustment of the edge's photos from their pixels alone (``solvers.bundle_adjust_images``), then the
    horizontal similarity that fits the adjusted centres to the metadata positions (as :func:`chain_from_images`):
    for GNSS metres off and correlated along the capture, independent per-pose priors would bend the chain towards
    each fix's error; a similarity lets the GNSS place and scale the chain and the images shape it."""
    from solvers import bundle_adjust_images

    problem = _cloud_problem(store, views_by_dir, poses, clouds, min_views=3)
    if problem is None:
        return poses, {"adjusted": False, "reason": "no cloud of three views to adjust"}
    cloud, views, names, obs, cams, before = problem
    _, refined, err = bundle_adjust_images(cloud.points3D, obs, cams, loss_scale_px=1.0)
    placed, scale, residual = _placed_on_metadata(dict(zip(names, refined)), {n: views[n].pose for n in names})
    rms, sigma = float(np.sqrt(np.mean(residual ** 2))), store.config.priors.accuracy(store.graph).position_sigma_m
    if rms > CHAIN_MAX_FIT_SIGMAS * sigma:
        return poses, {"adjusted": False, "reason": f"the adjusted poses fit the metadata to {rms:.2f} m RMS (more "
                                                    f"than {CHAIN_MAX_FIT_SIGMAS:g} x {sigma:g} m): not used"}
    return {**poses, **placed}, {"adjusted": True,
                                 "method": "bundle adjustment from the images, similarity fit to the metadata",
                                 "views": len(names), "points": len(cloud.points3D),
                                 "median_error_px_before": float(np.median(before)),
                                 "median_error_px_after": float(np.median(err)), "fit_rms_m": rms,
                                 "fit_scale": scale}


def _cloud_problem(store: ReferenceStore, views_by_dir: dict[str, list[View]], poses: dict[str, Pose],
                   clouds: dict[str, EdgeCloud | None], min_views: int):
    """The edge's largest cloud as a bundle-adjustment problem: (cloud, {view name: view}, the cloud's view names,
    its observations, [(camera, pose)] per name, (M,) pixel errors under ``poses``); None when no cloud spans
    ``min_views`` views."""
    from solvers.bundle import project_observations

    cloud = max((c for c in clouds.values() if c is not None), key=lambda c: len(c.points3D), default=None)
    if cloud is None or len(cloud.keypoints) < min_views:
        return None
    views = {v.name: v for vs in views_by_dir.values() for v in vs}
    names, obs = store.cloud_observations(cloud)
    cams = [(views[n].camera, poses[n]) for n in names]
    return cloud, views, names, obs, cams, np.linalg.norm(project_observations(cloud.points3D, obs, cams), axis=1)


def angle_diff_signed(a: np.ndarray, b: float) -> np.ndarray:
    """a - b wrapped to [-180, 180) degrees."""
    return wrap_deg(np.asarray(a) - b)
