"""Stage 2 on one candidate edge: coarse position along it, then refinement against the two references around it.

(a) Coarse: the edge's references facing the query's way are ranked by VLAD similarity to the query (no geometry),
    and the best ``coarse_verify`` of them are verified by matching and an essential-matrix RANSAC: the most inliers
    wins. Full geometry never runs against every reference.
(b) Refinement against the best reference and its better neighbour along the edge:
    "pnp": the query's matches to both are lifted to the metric 3D points the precompute triangulated between them
    (or, with ``use_priors`` False, that are triangulated now from the raw metadata poses), and PnP gives the pose;
    "relative": the paper's variant: the relative pose to each reference gives a ray from each towards the query; the
    position is where they meet (regularised towards the coarse position, since on a straight road both rays run along
    it), clamped to the edge's limits.
    "single view" (the pipeline's second pass, when no candidate edge gave a PnP pose): the best-verified
    reference's relative pose gives the query's rotation and its direction from that reference; the distance along
    it comes from the few cloud points the query does see and from the reference's matches on the ground (the plane
    z = 0 of the store's frame: flat within ``single_view_ground_m``): :func:`solvers.scale_along_ray`. It reaches
    the query whose one photo facing its way shares too little with the other photos to carry cloud points.
(c) Scoring: the paper's weighted rotational error of the estimate against the expected rotation: with a compass, a
    level camera facing the compass heading (``camera_rotation(heading)``; the edge's median rotation is not read:
    it would carry the references' pitch and roll, which a query's need not share); without one, the edge's median
    rotation for the direction tried (the paper's score).

Sanity gates, which a spurious PnP on a wrong edge rarely passes: the camera within ``max_height_diff_m`` of the
references' height and within ``max_edge_distance_m`` of the edge (or of another road at a junction whose views
placed it).
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from matchers import Features
from peng_geo.localisation import Correspondences, EdgeEstimate, Query
from peng_geo.localise.config import PipelineConfig
from peng_geo.localise.uncertainty import fix_uncertainty
from peng_geo.references.priors import node_metadata_covariances
from peng_geo.references.store import EdgeCloud, EdgePrior, ReferenceStore
from peng_geo.references.views import View
from peng_geo.retrieval.base import QueryFeatures
from solvers import (Camera, LiftSource, Pose, angle_diff_deg, camera_rotation, estimate_absolute_pose,
                     estimate_relative_pose, intersect_rays, lift_matches, link_by_votes, rotation_mean,
                     scale_along_ray, triangulate_pair, weighted_rotation_error_deg, yaw_pitch_roll_deg)
from solvers.tracks import query_only_tracks, refine_query


@dataclass
class QueryContext:
    """Everything stage 2 needs about one query, and its per-view match cache (a view matched once per query)."""

    query: Query
    camera: Camera
    features: QueryFeatures
    store: ReferenceStore
    matcher: Any
    config: PipelineConfig
    subset_matcher: Any = None
    _matches: dict[str, tuple[Any, int]] = field(default_factory=dict)
    _subset_matches: dict[tuple, Any] = field(default_factory=dict)

    def match(self, view: View) -> tuple[Any, int]:
        """(matches query -> view, verified inlier count) -- cached."""
        hit = self._matches.get(view.name)
        if hit is None:
            m = self.matcher.match_features(self.features.features, self.store.features(view))
            hit = (m, verified_inliers(m, self.camera, view.camera, self.config))
            self._matches[view.name] = hit
        return hit

    def match_subset(self, view: View, keypoints: np.ndarray) -> np.ndarray:
        """Matches (M, 2) = (query keypoint, view keypoint) between the query and only ``keypoints`` (indices) of the
        view -- those with a metric 3D point -- cached."""
        key = (view.name, keypoints.tobytes())
        hit = self._subset_matches.get(key)
        if hit is None:
            f = self.store.features(view)
            sub = Features(f.keypoints[keypoints], f.descriptors[keypoints], f.scores[keypoints], f.image_size)
            # From the view's few hundred descriptors to the query's thousands: the ratio test then compares each
            # against every query feature (as discriminative as full matching), at a fraction of the cost.
            m = (self.subset_matcher or self.matcher).match_features(sub, self.features.features)
            hit = np.column_stack([m.indices[:, 1], keypoints[m.indices[:, 0]]]) if len(m) else np.zeros((0, 2), int)
            self._subset_matches[key] = hit
        return hit


def verified_inliers(matches: Any, cam0: Camera, cam1: Camera, config: PipelineConfig) -> int:
    """Inliers of a fast essential-matrix RANSAC on the matches (0 when it fails)."""
    if len(matches) < config.min_verified_inliers:
        return 0
    rel = estimate_relative_pose(matches.keypoints0, matches.keypoints1, cam0, cam1, method=config.relative_method,
                                 max_error_px=config.verify_max_error_px, max_iterations=config.verify_iterations,
                                 min_inliers=config.min_verified_inliers, seed=0, refine=False)
    return rel.num_inliers if rel.success else 0


def direction_for(store: ReferenceStore, edge: int, heading_deg: float) -> str:
    """"forward" when the query faces from u towards v, else "backward"."""
    e = store.graph.edges[edge]
    return "forward" if float(angle_diff_deg(heading_deg, e.bearing_u_deg)) <= 90.0 else "backward"


def expected_rotation(prior: EdgePrior, direction: str, heading_deg: float | None) -> np.ndarray | None:
    """The rotation a correct estimate should have: a level camera facing the compass heading when there is one,
    else the edge's median rotation for ``direction`` (None when the edge has none)."""
    if heading_deg is not None:
        return camera_rotation(heading_deg)
    return prior.median_rotation.get(direction)


def localise_on_edge(ctx: QueryContext, edge: int, direction: str, near_xy: np.ndarray | None = None,
                     single_view: bool = False) -> EdgeEstimate:
    """Stage 2 on ``edge`` for a query facing ``direction`` (see the module docstring). Never raises for a bad
    match: a failure is an estimate with ``success`` False and its reason. ``timings["stage2_s"]`` is its cost.

    ``near_xy`` (2,): where the query is already known to be (a tracker's prediction): the PnP goes straight to the
    references nearest it, skipping the search among the views most similar in appearance (one PnP instead of
    two). ``single_view``: where the edge cloud gives no PnP pose, try a single-view pose
    (:func:`_single_view_pose`; the pipeline's second pass, when no candidate edge gave a PnP pose)."""
    t0 = time.perf_counter()
    est = _localise_on_edge(ctx, edge, direction, t0, near_xy, single_view)
    return dataclasses.replace(est, timings={**est.timings, "stage2_s": time.perf_counter() - t0})


def _localise_on_edge(ctx: QueryContext, edge: int, direction: str, t0: float,
                      near_xy: np.ndarray | None = None, single_view: bool = False) -> EdgeEstimate:
    cfg, store = ctx.config, ctx.store
    prior = store.edge_prior(edge)
    names = [] if prior is None else prior.chain_views[direction]
    if len(names) < 2:
        return EdgeEstimate(edge, False, reason=f"edge {edge} has {len(names)} reference view(s) facing {direction} "
                            "(2 are needed)")
    views = [store.view(n) for n in names]
    sims = store.index.similarity(ctx.features.vlad, names)
    sims = np.nan_to_num(sims, nan=-1.0)
    if cfg.stage2 == "refine" and cfg.refine == "pnp" and cfg.use_priors:
        return _pnp_search(ctx, edge, direction, prior, views, sims, t0, near_xy, single_view)
    ranked = list(np.argsort(-sims, kind="stable")[:cfg.coarse_verify])
    inliers = {int(k): ctx.match(views[k])[1] for k in ranked}
    best = int(max(ranked, key=lambda k: (inliers[int(k)], sims[k])))
    t_coarse = time.perf_counter() - t0
    base = dict(coarse_node=views[best].node, timings={"coarse_s": t_coarse})
    if inliers[best] < cfg.min_verified_inliers:
        return EdgeEstimate(edge, False, reason=f"no reference of edge {edge} matches the query (best "
                            f"{inliers[best]} verified inliers, {cfg.min_verified_inliers} needed)",
                            num_inliers=inliers[best], **base)
    poses = prior.poses if cfg.use_priors else {v.name: v.pose for v in views}
    coarse_c = poses[names[best]].center
    base["coarse_position"] = coarse_c
    if cfg.stage2 == "coarse":
        heading = ctx.query.heading_deg if ctx.query.heading_deg is not None else views[best].heading_deg
        pose = Pose.from_center(camera_rotation(heading), coarse_c)
        base.update(_coarse_uncertainty(ctx, prior, views, poses, best, heading))
        return _scored(ctx, edge, direction, prior, pose, inliers[best], (names[best],), base, t0)
    neighbours = [k for k in (best - 1, best + 1) if 0 <= k < len(views)]
    nb = max(neighbours, key=lambda k: (inliers.get(k, -1), sims[k]))
    a, b = min(best, nb), max(best, nb)
    t1 = time.perf_counter()
    if cfg.refine == "pnp":
        pose, n_in, reason, uncertainty = _refine_pnp(ctx, views, poses, a, b)
        base.update(uncertainty)
    else:
        pose, n_in, reason = _refine_relative(ctx, edge, views, poses, a, b, coarse_c)
    base["timings"]["refine_s"] = time.perf_counter() - t1
    if pose is None:
        return EdgeEstimate(edge, False, reason=reason, num_inliers=n_in, references=(names[a], names[b]), **base)
    gate = gate_pose(store, edge, pose, poses[names[a]].center[2], cfg)
    if gate:
        return EdgeEstimate(edge, False, reason=gate, num_inliers=n_in, references=(names[a], names[b]), **base)
    return _scored(ctx, edge, direction, prior, pose, n_in, (names[a], names[b]), base, t0)


def _pnp_search(ctx: QueryContext, edge: int, direction: str, prior: EdgePrior, views: list[View], sims: np.ndarray,
                t0: float, near_xy: np.ndarray | None = None, single_view: bool = False) -> EdgeEstimate:
    """Coarse and refined at once, on the edge's consistent cloud: the ``coarse_verify`` views most similar to the
    query and their ``pnp_window`` neighbours along the chain each match the query against only their keypoints that
    observe a cloud point; a query keypoint takes the point most of its matches vote for (a point one query keypoint
    at most), and one PnP solves the pose on them all. The points come from one joint triangulation, so views from
    either side of the query agree (pooling two pair-wise triangulations used to pull the pose towards the worse
    pair's tail)."""
    cfg = ctx.config
    cloud = prior.clouds.get(direction)
    ranked = [int(k) for k in np.argsort(-sims, kind="stable")[:cfg.coarse_verify]]
    base = dict(coarse_node=views[ranked[0]].node, coarse_position=prior.poses[views[ranked[0]].name].center,
                timings={}, pose_method="pnp")
    if cloud is None or len(cloud.points3D) < cfg.min_inliers:
        return EdgeEstimate(edge, False, reason=f"edge {edge} has no usable point cloud facing {direction} "
                            f"({0 if cloud is None else len(cloud.points3D)} points)", **base)
    if near_xy is not None:     # the position is known: the references nearest it, at once
        window = _nearest_views(views, cloud, prior, np.asarray(near_xy, float)[:2], max(cfg.refine_nearest, 2))
    else:
        window = sorted({j for k in ranked for j in range(k - cfg.pnp_window, k + cfg.pnp_window + 1)
                         if 0 <= j < len(views) and views[j].name in cloud.keypoints})
    links = cloud_correspondences(ctx, cloud, [views[j] for j in window])
    pose, n_in, reason, inliers = solve_pnp_inliers(links.pixels, links.points, ctx.camera, cfg)
    refs = tuple(views[j].name for j in window)
    if pose is not None and cfg.refine_nearest > 0 and near_xy is None:
        # Refinement against the references nearest the first estimate (the paper's "two adjacent references"):
        # the views ranked by appearance may all lie ahead of the query, and points seen only from far ahead pin
        # its position along the road poorly.
        near = _nearest_views(views, cloud, prior, pose.center, cfg.refine_nearest)
        if set(near) != set(window):
            near_links = cloud_correspondences(ctx, cloud, [views[j] for j in near])
            pose2, n2, _, inl2 = solve_pnp_inliers(near_links.pixels, near_links.points, ctx.camera, cfg)
            if pose2 is not None:
                pose, n_in, inliers, links, window = pose2, n2, inl2, near_links, near
                refs = tuple(views[j].name for j in near)
    ref_height = prior.poses[views[ranked[0]].name].center[2]
    if pose is not None and single_view:
        gate = gate_pose(ctx.store, edge, pose, ref_height, cfg, tuple(views[j].node for j in window))
        if gate:                # a PnP on too few true links lands off the road: the single view may do better
            pose, reason = None, gate
    placed_by: Correspondences | None = None
    if pose is None and single_view:
        # Too few cloud points for a PnP: a reference photo that faces the query's way may share many matches with
        # it and few with any other reference (so few cloud points): its relative pose gives 5 degrees of freedom,
        # the handful of cloud points the distance along it (solvers.scale_along_ray).
        single = _single_view_pose(ctx, prior, views, sorted(set(ranked) | set(window)), links)
        if single.pose is not None:
            pose, n_in, inliers, window = single.pose, single.n_inliers, single.inliers, single.window
            refs = tuple(views[j].name for j in window)
            base["pose_method"] = "single-view"
            # what placed it: the cloud and ground points that fixed the distance (what its covariance is from:
            # the joint refinement's query-only points were triangulated with this very pose)
            placed_by = Correspondences(single.pixels, single.points)
        else:
            reason = f"{reason}; {single.reason}"
    photos = any(not views[j].is_crop for j in window)
    if pose is not None and (cfg.joint_refinement == "always" or (cfg.joint_refinement == "photos" and photos)):
        pose, structure = joint_refinement(ctx, cloud, prior, [views[j] for j in window], links, inliers, pose)
        if structure is not None:
            base["inliers"] = structure
    base["timings"]["refine_s"] = time.perf_counter() - t0
    if pose is not None:
        used = [views[j] for j in window]
        if placed_by is None:
            placed_by = Correspondences(links.pixels[inliers], links.points[inliers])
        base.setdefault("inliers", placed_by)
        base.update(_uncertainty(ctx, pose, placed_by.pixels, placed_by.points,
                                 [prior.node_covariance[v.node] for v in used],
                                 [prior.poses[v.name].center[:2] for v in used]))
    if pose is None:
        return EdgeEstimate(edge, False, reason=f"no pose on edge {edge} from {len(refs)} reference view(s): {reason}",
                            num_inliers=n_in, references=refs, **base)
    gate = gate_pose(ctx.store, edge, pose, ref_height, cfg, tuple(views[j].node for j in window))
    if gate:
        return EdgeEstimate(edge, False, reason=gate, num_inliers=n_in, references=refs, **base)
    return _scored(ctx, edge, direction, prior, pose, n_in, refs, base, t0)


@dataclass(frozen=True)
class SingleViewPose:
    """A pose from one reference's relative pose plus the distance along it (:func:`_single_view_pose`): the pose
    (None on failure, with ``reason``), the 2D-3D inliers that fixed the distance (mask (N,) of the links), their
    count plus the relative pose's, and the chain indices of the views it stands on (the reference first)."""

    pose: Pose | None
    n_inliers: int = 0
    inliers: np.ndarray | None = None
    window: list[int] = field(default_factory=list)
    reason: str = ""
    pixels: np.ndarray | None = None      # (K, 2) the query pixels of every point that fixed the distance
    points: np.ndarray | None = None      # (K, 3) those points: cloud points and ground points


def _single_view_pose(ctx: QueryContext, prior: EdgePrior, views: list[View], candidates: list[int],
                      links: CloudLinks) -> SingleViewPose:
    """The query's pose from the candidate view (chain index) it verifies best against: their relative pose (the
    query's rotation and the direction from the view's adjusted centre towards it; ``single_view_min_matches``
    inliers at least), placed along that direction (:func:`solvers.scale_along_ray` at ``pnp_max_error_px``, at
    least ``single_view_min_points`` inliers) by metric points: the query's cloud links (``links``, through any
    view) and the view's inlier matches whose rays meet the ground within ``single_view_ground_m``
    (:func:`ground_points`)."""
    cfg = ctx.config
    verified = {j: ctx.match(views[j])[1] for j in candidates}
    best = max(candidates, key=lambda j: (verified[j], -j))
    if verified[best] < cfg.min_verified_inliers:
        return SingleViewPose(None, reason=f"no single view verifies against the query ({verified[best]} inliers, "
                              f"{cfg.min_verified_inliers} needed)")
    ref = prior.poses[views[best].name]
    rel, R, direction = _relative_to_query(ctx, views[best], ref, min_inliers=cfg.min_verified_inliers)
    if not rel.success or rel.num_inliers < cfg.single_view_min_matches:
        why = rel.reason if not rel.success else f"{rel.num_inliers} inliers ({cfg.single_view_min_matches} needed)"
        return SingleViewPose(None, reason=f"relative pose to {views[best].name} for a single-view pose: {why}")
    m, _ = ctx.match(views[best])
    inl = np.asarray(rel.inliers, bool)
    ground = ground_points(views[best].camera, ref, m.keypoints1[inl], cfg.single_view_ground_m)
    ok = np.all(np.isfinite(ground), axis=1)
    pixels = np.concatenate([links.pixels, m.keypoints0[inl][ok]])
    points = np.concatenate([links.points, ground[ok]])
    fit = scale_along_ray(R, ref.center, direction, pixels, points, ctx.camera,
                          max_error_px=cfg.pnp_max_error_px, min_inliers=cfg.single_view_min_points)
    if not fit.success:
        return SingleViewPose(None, reason=f"single view {views[best].name} ({rel.num_inliers} inliers): {fit.reason}")
    window = [best] + [j for j in candidates if j != best]
    return SingleViewPose(fit.pose, fit.num_inliers + rel.num_inliers, fit.inliers[:len(links.pixels)], window,
                          pixels=pixels[fit.inliers], points=points[fit.inliers])


def ground_points(camera: Camera, pose: Pose, pixels: np.ndarray, max_distance_m: float) -> np.ndarray:
    """Where the rays of ``pixels`` (N, 2) of a posed reference meet the ground: the plane z = 0 of the store's frame
    (references are placed at their height above the ground), within ``max_distance_m`` of the reference
    horizontally; (N, 3) with NaN rows for rays that miss it (above the horizon, or farther)."""
    rays = camera.unproject(pixels) @ pose.R                          # camera rays in the world frame (rows)
    C = pose.center
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -C[2] / rays[:, 2]
    X = C + t[:, None] * rays
    far = np.hypot(X[:, 0] - C[0], X[:, 1] - C[1])
    bad = ~(np.isfinite(t) & (t > 0) & (far <= max_distance_m))
    X[bad] = np.nan
    return X


def _nearest_views(views: list[View], cloud: EdgeCloud, prior: EdgePrior, center: np.ndarray, k: int) -> list[int]:
    """Chain indices of the ``k`` views with cloud points whose (adjusted) centres are nearest ``center`` ((2,) or
    (3,): horizontally)."""
    usable = [j for j, v in enumerate(views) if v.name in cloud.keypoints]
    dist = [float(np.linalg.norm(prior.poses[views[j].name].center[:2] - center[:2])) for j in usable]
    return sorted(usable[i] for i in np.argsort(dist, kind="stable")[:k])


def _uncertainty(ctx: QueryContext, pose: Pose, pixels: np.ndarray, points: np.ndarray,
                 node_covariances: list[np.ndarray], reference_xy: list[np.ndarray]) -> dict[str, Any]:
    """An estimate's ``covariance_en`` and ``yaw_sigma_deg`` (:func:`peng_geo.localise.uncertainty.fix_uncertainty`)
    from its PnP inliers and the covariances of the references it stands on."""
    u = fix_uncertainty(pose, pixels, points, ctx.camera, node_covariances, np.asarray(reference_xy))
    return {"covariance_en": u.covariance_en, "yaw_sigma_deg": u.yaw_sigma_deg,
            "reference_covariance_en": u.reference_covariance_en}


def _coarse_uncertainty(ctx: QueryContext, prior: EdgePrior, views: list[View], poses: dict[str, Pose], best: int,
                        heading: float) -> dict[str, Any]:
    """The paper's "1 Pose" answers with the best reference's position: the query lies anywhere within half the
    spacing to its chain neighbours (a uniform spread, variance (spacing / 2)^2 / 3 per axis) of a reference whose
    own covariance it inherits; the yaw is the compass's (or the reference's)."""
    c = poses[views[best].name].center[:2]
    gaps = [float(np.linalg.norm(poses[views[k].name].center[:2] - c)) for k in (best - 1, best + 1)
            if 0 <= k < len(views)]
    half = 0.5 * (max(gaps) if gaps else 10.0)
    node = prior.node_covariance[views[best].node] if ctx.config.use_priors else \
        metadata_uncertainty(ctx.store, [views[best].node])[0]
    yaw_sigma = ctx.query.heading_sigma_deg if ctx.query.heading_deg is not None else math.sqrt(node[2, 2])
    return {"covariance_en": node[:2, :2] + np.eye(2) * half ** 2 / 3.0, "yaw_sigma_deg": float(yaw_sigma),
            "reference_covariance_en": node[:2, :2]}


def metadata_uncertainty(store: ReferenceStore, nodes: list[int]) -> list[np.ndarray]:
    """The covariances (3, 3) of reference nodes placed by their raw metadata, in the order given (the online
    geometry of "2 Pose" and of the hloc-style mode, which use no adjusted priors)."""
    cov = node_metadata_covariances(store.graph, nodes, store.config.priors.accuracy(store.graph))
    return [cov[int(n)] for n in nodes]


@dataclass(frozen=True)
class CloudLinks:
    """The query's links to an edge cloud: per link the query keypoint (N,), its pixel (N, 2), the cloud point
    index (N,) and that point (N, 3)."""

    query_keypoints: np.ndarray
    pixels: np.ndarray
    tracks: np.ndarray
    points: np.ndarray


def cloud_correspondences(ctx: QueryContext, cloud: EdgeCloud, views: list[View]) -> CloudLinks:
    """2D-3D correspondences of the query with ``cloud`` through ``views`` (:class:`CloudLinks`): every match of a
    view keypoint that observes a cloud point votes (:func:`solvers.link_by_votes`): each query keypoint takes the
    point most of its view matches vote for (ties: the first view listed); each point takes the query keypoint with
    most votes."""
    votes = []
    for v in views:
        kps, tracks = cloud.keypoints[v.name], cloud.tracks[v.name]
        m = ctx.match_subset(v, kps)
        if len(m):
            track_of = dict(zip(np.asarray(kps).tolist(), np.asarray(tracks).tolist()))
            votes += [(iq, track_of[iv]) for iq, iv in m.tolist()]
    q_keys, t_ids = link_by_votes(votes)
    q_ids = np.array(q_keys, dtype=np.int64)
    kp = ctx.features.features.keypoints
    return CloudLinks(q_ids, kp[q_ids].reshape(-1, 2).astype(float), t_ids, cloud.points3D[t_ids].reshape(-1, 3))


def joint_refinement(ctx: QueryContext, cloud: EdgeCloud, prior: EdgePrior, near: list[View], links: CloudLinks,
                     inliers: np.ndarray, pose0: Pose) -> tuple[Pose, Correspondences | None]:
    """The maximum-likelihood query pose (``solvers.tracks.refine_query``, the rpe benchmark's ``mle`` path): the
    PnP inliers' cloud points with every reference observation of them, plus query-only tracks - the query's full
    matches to the ``near`` views whose reference keypoint is in no cloud track (the near road beside a reference,
    which the reference ahead no longer sees: what pins the position along the road) - refined jointly with the
    query pose, the reference poses fixed. Returns the pose and the refined points with their query pixels (those
    within ``pnp_max_error_px`` of the pose); ``(pose0, None)`` when the refinement diverges."""
    store, cfg = ctx.store, ctx.config
    keep = np.flatnonzero(inliers)
    keep = keep[np.unique(links.tracks[keep], return_index=True)[1]]
    t_in = links.tracks[keep]
    local = np.full(len(cloud.points3D), -1)
    local[t_in] = np.arange(len(t_in))
    names, track_obs = store.cloud_observations(cloud, local)
    if not len(track_obs):
        return pose0, None
    names += [v.name for v in near if v.name not in names]   # a near view may observe no cloud point (single view)
    views = [(store.view(n).camera, prior.poses[n]) for n in names]
    col = {n: k for k, n in enumerate(names)}
    q = len(views)
    views.append((ctx.camera, pose0))
    linked = set(int(k) for k in links.query_keypoints)
    q_kp = ctx.features.features.keypoints
    groups: dict[int, list] = {}
    ratio, checks = _index_settings(ctx.matcher)
    for v in near:
        in_cloud = set(int(k) for k in cloud.keypoints.get(v.name, ()))
        v_kp = store.features(v).keypoints
        # one search of the view's cached index (a full mutual match rebuilt two KD-trees per call: ~5x the cost)
        m = store.feature_index(v, checks).match(ctx.features.features, ratio)[0][0]
        for iq, iv in m.indices:
            if int(iq) not in linked and int(iv) not in in_cloud:
                groups.setdefault(int(iq), [(q, q_kp[iq])]).append((col[v.name], v_kp[iv]))
    X_new, obs_new = query_only_tracks(list(groups.values()), views, cfg.joint_scale_px)
    refined = refine_query(cloud.points3D[t_in], track_obs, links.pixels[keep], views, q, X_new, obs_new,
                           scale_px=cfg.joint_scale_px)
    pose = refined.pose
    if pose is None or not np.all(np.isfinite(pose.t)) or \
            np.linalg.norm(pose.center - pose0.center) > cfg.joint_max_shift_m:
        return pose0, None
    good = np.all(np.isfinite(refined.points), axis=1) & (refined.query_errors <= cfg.pnp_max_error_px)
    # A query-only point seen at a narrow angle (near the epipole of a camera driving towards its reference) is
    # placed by its reprojection in the query, not in depth: it would mislead the next frame that follows it.
    t = len(t_in)
    good[t:] &= _query_ray_angles_deg(refined.points[t:], obs_new, views, pose.center) >= \
        cfg.triangulation_min_angle_deg
    return pose, Correspondences(refined.query_pixels[good], refined.points[good])


def _query_ray_angles_deg(points: np.ndarray, obs: Any, views: list[tuple[Camera, Pose]],
                          query_center: np.ndarray) -> np.ndarray:
    """Per point (K, 3) the widest angle (degrees) between its ray from ``query_center`` and its ray from a
    reference view observing it (``obs``: point ids 0..K-1 into ``views``; the query's own observation gives 0).
    Not :func:`solvers.bundle.max_ray_angle_deg`, which takes the widest of any two views: two references that see
    a point wide apart do not place it for the query, whose pixel alone links it to the next frame (measured: KITTI
    drive 1.12 / 2.47 / 6.43 cm with that, 1.06 / 2.25 / 6.33 with this)."""
    angles = np.zeros(len(points))
    if not len(points):
        return angles
    centres = np.array([p.center for _, p in views])
    to_q = (points - query_center)[obs.point]
    to_v = points[obs.point] - centres[obs.view]
    norms = np.linalg.norm(to_q, axis=1) * np.linalg.norm(to_v, axis=1)
    ok = np.isfinite(norms) & (norms > 0)       # a point driven to infinity (NaN) keeps angle 0: not kept
    cos = np.einsum("ij,ij->i", to_q[ok], to_v[ok]) / norms[ok]
    np.maximum.at(angles, obs.point[ok], np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return angles


def _index_settings(matcher: Any) -> tuple[float | None, int]:
    """The ratio test and FLANN checks of ``matcher`` (an OpenCV feature matcher's config; else 0.8 and 64) for
    searches of a reference's ``FeatureIndex``."""
    return getattr(matcher.config, "ratio", 0.8), int(getattr(matcher.config, "flann_checks", 64))


def lift_to_3d(sources: list[tuple[np.ndarray, np.ndarray, np.ndarray]], query_keypoints: np.ndarray) -> \
        tuple[np.ndarray, np.ndarray]:
    """2D-3D correspondences of the query through reference views (the kernel's :func:`solvers.lift_matches`).

    ``sources``: per view, (matches (M, 2) = (query keypoint, view keypoint), the view keypoints (P,) that carry a
    point, those points (P, 3)). A query keypoint is used once (its first lifted match). Returns pixels (N, 2) and
    points (N, 3)."""
    lifted = lift_matches([LiftSource(m[:, 0], m[:, 1], kps, X) for m, kps, X in sources])
    pixels = lifted.select([query_keypoints[m[:, 0]] for m, _, _ in sources])
    return pixels.reshape(-1, 2).astype(float), lifted.points


def solve_pnp_inliers(p2d: np.ndarray, p3d: np.ndarray, camera: Camera, cfg: PipelineConfig,
                      max_error_px: float | None = None) -> tuple[Pose | None, int, str, np.ndarray]:
    """PnP with the configured absolute solver, RANSAC at ``max_error_px`` (default ``cfg.pnp_max_error_px``):
    (pose or None, inliers, reason, the inlier mask (N,) of the correspondences)."""
    if len(p2d) < cfg.min_inliers:
        return None, len(p2d), f"{len(p2d)} 2D-3D correspondences ({cfg.min_inliers} needed)", np.zeros(len(p2d), bool)
    res = estimate_absolute_pose(p2d, p3d, camera, method=cfg.absolute_method,
                                 max_error_px=cfg.pnp_max_error_px if max_error_px is None else max_error_px,
                                 min_inliers=cfg.min_inliers, seed=0)
    if not res.success:
        return None, res.num_inliers, f"PnP failed: {res.reason}", np.zeros(len(p2d), bool)
    return res.pose, res.num_inliers, "", np.asarray(res.inliers, bool)


def _scored(ctx: QueryContext, edge: int, direction: str, prior: EdgePrior, pose: Pose, n_inliers: int,
            refs: tuple[str, ...], base: dict, t0: float) -> EdgeEstimate:
    rot_err, confidence = rotation_score(ctx.store, prior, direction, pose, n_inliers, refs, ctx.query, ctx.config)
    return EdgeEstimate(edge, True, pose=pose, num_inliers=int(n_inliers), rotation_error_deg=rot_err,
                        confidence=confidence, references=refs, direction=direction, **base)


def rotation_score(store: ReferenceStore, prior: EdgePrior, direction: str, pose: Pose, n_inliers: int,
                   refs: tuple[str, ...], query: Query, config: PipelineConfig) -> tuple[float, float]:
    """Step (c) of the module docstring: (the weighted rotational error of ``pose`` in degrees, inf without an
    expected rotation; the stage-2 confidence in [0, 1] from it and the inlier count)."""
    R_exp = expected_rotation(prior, direction, query.heading_deg)
    if R_exp is not None and refs and not store.view(refs[0]).is_level:
        # Photo references: nothing says the query is level either, so only its yaw is held against the compass
        # (or the edge's median heading); its pitch and roll are the estimate's own.
        yaw_exp = yaw_pitch_roll_deg(R_exp)[0]
        _, pitch, roll = yaw_pitch_roll_deg(pose.R)
        R_exp = camera_rotation(yaw_exp, pitch, roll)
    rot_err = weighted_rotation_error_deg(pose.R, R_exp) if R_exp is not None else math.inf
    theta = stop_threshold_deg(config, query)
    confidence = n_inliers / (n_inliers + config.accept_inliers) * math.exp(-0.5 * (rot_err / theta) ** 2)
    return float(rot_err), float(confidence)


def stop_threshold_deg(config: PipelineConfig, query: Query) -> float:
    """theta of the stop rule: the paper's 3 degrees assume an exact heading; a compass with sigma adds 2 sigma to the
    yaw term, and without a compass the query may look off the road's direction by up to the allowance."""
    if query.heading_deg is not None:
        return config.max_rotation_error_deg + 2.0 * query.heading_sigma_deg
    return config.max_rotation_error_deg + config.no_compass_yaw_allowance_deg


def gate_pose(store: ReferenceStore, edge: int, pose: Pose, ref_height: float, cfg: PipelineConfig,
              reference_nodes: tuple[int, ...] = ()) -> str:
    """Why ``pose`` is not a camera on ``edge`` (its height off the references' by more than ``max_height_diff_m``,
    or farther than ``max_edge_distance_m`` from the edge), or "" when it passes. ``reference_nodes``: the nodes
    whose views placed it; a junction among them adds its other roads (a junction's photo may look down a road
    other than the edge tried, and a query it places there is on that road)."""
    c = pose.center
    if abs(c[2] - ref_height) > cfg.max_height_diff_m:
        return (f"pose rejected: camera {c[2] - ref_height:+.1f} m above the references' height (more than "
                f"{cfg.max_height_diff_m} m: not a camera on this road)")
    g = store.graph
    roads = {edge} | {e.index for n in reference_nodes if g.is_primary[n] for e in g.edges_at(n)}
    d = min(float(np.linalg.norm(g.project_on_edge(k, c[:2])[0] - c[:2])) for k in sorted(roads))
    if d > cfg.max_edge_distance_m:
        where = f"edge {edge}" if len(roads) == 1 else f"edges {sorted(roads)}"
        return f"pose rejected: {d:.1f} m from {where} (more than {cfg.max_edge_distance_m} m)"
    return ""


def triangulate_views(ctx: QueryContext, va: View, pose_a: Pose, vb: View, pose_b: Pose) -> \
        tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Metric points (M, 3) triangulated now between two reference views placed at the given poses, and the keypoint
    index (M,) of each in a's and in b's features (the online geometry of "2 Pose" and of the hloc-style mode)."""
    cfg = ctx.config
    m = ctx.matcher.match_features(ctx.store.features(va), ctx.store.features(vb))
    X, rows = triangulate_pair(m.keypoints0, m.keypoints1, va.camera, pose_a, vb.camera, pose_b,
                               max_reprojection_error_px=cfg.triangulation_max_error_px,
                               min_triangulation_angle_deg=cfg.triangulation_min_angle_deg,
                               min_depth=cfg.triangulation_min_depth_m)
    return X, m.indices[rows, 0], m.indices[rows, 1]


def _refine_pnp(ctx: QueryContext, views: list[View], poses: dict[str, Pose], a: int, b: int) -> \
        tuple[Pose | None, int, str, dict[str, Any]]:
    """PnP against points triangulated now between views a and b (``use_priors`` False; with the priors,
    :func:`_pnp_search` uses the precomputed points): (pose or None, inliers, reason, its uncertainty fields)."""
    X, idx_a, idx_b = triangulate_views(ctx, views[a], poses[views[a].name], views[b], poses[views[b].name])
    sources = [(ctx.match(views[k])[0].indices, idx, X) for k, idx in ((a, idx_a), (b, idx_b))]
    p2d, p3d = lift_to_3d(sources, ctx.features.features.keypoints)
    pose, n, reason, inliers = solve_pnp_inliers(p2d, p3d, ctx.camera, ctx.config)
    if pose is None:
        return None, n, f"{reason} (references {views[a].name}, {views[b].name})", {}
    return pose, n, "", _uncertainty(ctx, pose, p2d[inliers], p3d[inliers],
                                     metadata_uncertainty(ctx.store, [views[a].node, views[b].node]),
                                     [poses[views[k].name].center[:2] for k in (a, b)])


def _relative_to_query(ctx: QueryContext, view: View, ref: Pose, **options: Any) -> \
        tuple[Any, np.ndarray | None, np.ndarray | None]:
    """The query's relative pose to reference ``view`` placed at ``ref`` (their matches; ``relative_method`` at
    ``relative_max_error_px``; ``options`` for the solver): (the solver's result, the query's world-to-camera
    rotation (3, 3), the unit direction (3,) from the reference's centre towards the query), the last two None when
    it fails."""
    m, _ = ctx.match(view)
    rel = estimate_relative_pose(m.keypoints1, m.keypoints0, view.camera, ctx.camera, method=ctx.config.relative_method,
                                 max_error_px=ctx.config.relative_max_error_px, seed=0, **options)
    if not rel.success:
        return rel, None, None
    return rel, rel.pose.R @ ref.R, ref.R.T @ (-(rel.pose.R.T @ rel.pose.t))


def _refine_relative(ctx: QueryContext, edge: int, views: list[View], poses: dict[str, Pose], a: int, b: int,
                     coarse_c: np.ndarray) -> tuple[Pose | None, int, str]:
    """The paper's "relative" refinement: the relative pose to each of references a and b gives the query's
    rotation and a ray from the reference towards it; the position is where the rays meet
    (:func:`solvers.intersect_rays`, horizontal, pulled towards ``coarse_c`` by
    ``PipelineConfig.relative_prior_weight``), projected onto the edge within its limits as the paper does, at the
    coarse height; the rotation is the chordal mean of the two. (pose or None, summed inliers, reason)."""
    centres, directions, rotations, total = [], [], [], 0
    for k in (a, b):
        ref = poses[views[k].name]
        rel, R, direction = _relative_to_query(ctx, views[k], ref)
        if not rel.success:
            continue
        rotations.append(R)
        centres.append(ref.center)
        directions.append(direction)
        total += rel.num_inliers
    if not rotations:
        return None, 0, f"relative pose to {views[a].name} and {views[b].name} failed"
    C = intersect_rays(np.array(centres), np.array(directions), coarse_c, ctx.config.relative_prior_weight,
                       horizontal=True)
    xy, _ = ctx.store.graph.project_on_edge(edge, C[:2])
    return Pose.from_center(rotation_mean(rotations), np.array([xy[0], xy[1], coarse_c[2]])), total, ""
