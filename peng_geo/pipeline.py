"""PEnG end to end: ``PEnG(city).localise(image, heading=...) -> Localisation``.

    query -> local features + VLAD (once)
          -> stage 1: back end scores junctions -> top-k above theta_c (``retrieval``)
          -> compass: edges at those junctions that agree with the heading, either way (``localise.compass``)
          -> stage 2, edge by edge: coarse position, refinement, rotational score (``localise.edge``); stop at the first
             accepted estimate, else keep the one with the best fused confidence
          -> fusion: stage-1 confidence of the edge x stage-2 confidence -> the fix's confidence

``mode="hloc"`` is the peer a user would pick instead, inside the same pipeline: retrieval over every reference view,
the top few verified by matching, PnP against the best and its neighbour, no graph search.

Every query gets a :class:`~peng_geo.localisation.Localisation`; anything that goes wrong with one query (an unreadable
image, no matches, no candidate, a heading that matches no edge) is a failed result with its reason, never an
exception that loses the rest of a batch. Failures come in two kinds, told apart by type:

* **expected** (:data:`peng_geo.errors.EXPECTED_ERRORS`: a ``PengGeoError``, a solver's or matcher's input error): the
  query is hard or malformed; the result's ``reason`` says why.
* **unexpected** (any other exception: a bug, e.g. a numpy ``ValueError`` or a ``ZeroDivisionError``): the result's
  ``reason`` is ``internal error: <Type>: <message>`` and its ``error_traceback`` holds the traceback, so that one bug
  neither loses the batch nor passes for a hard query. With ``strict=True`` (what the test suite uses, through
  ``$PENG_GEO_STRICT``) it is raised instead.
"""
from __future__ import annotations

import math
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

import matchers
from peng_geo.errors import (EXPECTED_ERRORS, ImageError, PengGeoError, QueryError, RetrievalError,
                             strict_from_env)
from peng_geo.geo import angle_diff_deg
from peng_geo.localisation import (Candidate, EdgeEstimate, GnssFix, Localisation, Query, Truth, failed)
from peng_geo.localise.compass import CandidateEdge, candidate_edges
from peng_geo.localise.config import PipelineConfig
from peng_geo.localise.follow import FollowedPoints, flow_image, follow_on_edge
from peng_geo.localise.edge import (QueryContext, direction_for, lift_to_3d, localise_on_edge, metadata_uncertainty,
                                    solve_pnp_inliers, stop_threshold_deg, triangulate_views)
from peng_geo.localise.uncertainty import fix_uncertainty
from peng_geo.references.store import ReferenceStore
from peng_geo.retrieval import QueryFeatures, get_backend, select_candidates
from solvers import Camera, Pose

MIN_QUERY_SIDE = 32
"""Smallest query width and height, in pixels. SIFT's descriptor spans 16 x 16 px at the finest scale and its
detector skips a 5 px border, so a side under 32 px leaves room for a handful of keypoints at most: too few for the
PnP of stage 2, which needs a dozen spread over the image. Such a query fails with "too small", before matching.

Oversized queries are refused, not downscaled: above ``matchers.MAX_IMAGE_PIXELS`` (64 MP, or
``$PENG_GEO_MAX_IMAGE_PIXELS``) the failed result names the size and the limit; the image is never decoded."""


@dataclass
class SharedCache:
    """Work that several pipelines may share on the same queries (e.g. the demo's back ends): query features and
    per-(query, edge, direction, stage-2 settings) estimates. Cached estimates keep the timings measured when they
    were computed, so reported latencies are those of a single pipeline."""

    features: dict[str, tuple[QueryFeatures, float, int, int]] = field(default_factory=dict)  # + extract s, w, h
    estimates: dict[tuple, EdgeEstimate] = field(default_factory=dict)
    contexts: dict[tuple, dict] = field(default_factory=dict)


class PEnG:
    """The PEnG localiser over one city's precomputed reference store.

    >>> peng = PEnG("runs/demo")                                  # opens runs/demo/refstore (peng-geo precompute)
    >>> fix = peng.localise("q.jpg", heading=87.0, camera=Camera.from_fov(90, 640, 480))
    >>> fix.success, fix.lat, fix.lon, fix.yaw_deg, fix.confidence, fix.reason

    ``strict``: raise an unexpected exception (a bug) instead of returning it as a failed result with its traceback
    (None: :func:`strict_from_env`). Expected failures are failed results either way.
    """

    def __init__(self, city: str | Path | ReferenceStore, config: PipelineConfig | None = None,
                 store_dir: str | Path | None = None, cache: SharedCache | None = None,
                 strict: bool | None = None) -> None:
        self.strict = strict_from_env() if strict is None else bool(strict)
        self.store = city if isinstance(city, ReferenceStore) else ReferenceStore.open(city, store_dir)
        self.config = config or PipelineConfig()
        self.matcher = self.store.config.make_matcher()
        self.subset_matcher = _brute_force_variant(self.matcher)
        self.large_query_matcher = _capped_variant(self.matcher, self.config.query_max_side_px)
        self.cache = cache
        self.backend = None
        if self.config.mode == "graph":
            self.backend = get_backend(self.config.retrieval, **self.config.retrieval_config)
            self.backend.prepare(self.store)
        self._stage2_key = self.config.stage2_key()
        self._last_image: tuple[str, np.ndarray] | None = None     # (query key, RGB) of the last image loaded

    # ------------------------------------------------------------------ public API
    def localise(self, image: Any, *, heading: float | None = None, heading_sigma_deg: float = 5.0,
                 camera: Camera | None = None, gnss: GnssFix | None = None, query_id: str = "query",
                 truth: Truth | None = None) -> Localisation:
        """Localise one image (an RGB array or a path). See :class:`~peng_geo.localisation.Query` for the inputs."""
        try:
            query = Query(image=image, camera=camera, heading_deg=heading, heading_sigma_deg=heading_sigma_deg,
                          gnss=gnss, id=query_id, truth=truth)
        except PengGeoError as exc:
            return failed(query_id, str(exc))
        return self.localise_query(query)

    def localise_batch(self, queries: Iterable[Query], progress: bool = False) -> Iterator[Localisation]:
        """Localise many queries, yielding each result as it is ready; a bad query yields a failed result (and a bug
        one with its traceback, unless ``strict``: :meth:`localise_query`)."""
        from tqdm import tqdm
        items = list(queries) if progress else queries
        for q in tqdm(items, desc="localise", disable=not progress, unit="query"):
            yield self.localise_query(q)

    def track(self, frames: Iterable[Any], options: Any = None) -> Iterator[Localisation]:
        """Localise a sequence of frames (:class:`peng_geo.sequential.Frame`: a query and the odometry since the
        previous frame) with a filter on the graph, yielding one :class:`Localisation` per frame as it is ready
        (``tracking`` says whether the frame was fixed, bridged by the prediction, or lost). ``options``: a
        :class:`peng_geo.sequential.TrackerOptions`. See :mod:`peng_geo.sequential`."""
        from peng_geo.sequential import Tracker
        return Tracker(self, options).track(frames)

    def stage1(self, query: Query) -> tuple[Any, list[Candidate]]:
        """Stage 1 alone: the back end's NodeScores and the selected candidates (for recall@k evaluations)."""
        if self.backend is None:
            raise RetrievalError("stage 1 needs mode='graph'")
        ctx, _ = self._context(query)
        scores = self.backend.score(query, ctx.features)
        return scores, select_candidates(scores, self.config.top_k, self.config.min_confidence)

    def localise_query(self, query: Query) -> Localisation:
        """Localise one query; always a result. An expected failure (:data:`~peng_geo.errors.EXPECTED_ERRORS`) is a
        failed result with its reason; an unexpected exception is raised when ``strict``, else a failed result whose
        reason names its type and whose ``error_traceback`` holds its traceback."""
        start = time.perf_counter()
        try:
            return self._localise(query, start)
        except Exception as exc:
            return self._failure(query, exc, start)

    def _failure(self, query: Query, exc: Exception, start: float) -> Localisation:
        """The failed result of an exception raised while localising ``query`` (called from an ``except``): an
        expected one (:data:`~peng_geo.errors.EXPECTED_ERRORS`: a malformed query or a graph corner case) with its
        reason; an unexpected one (a bug) re-raised when ``strict``, else kept with its traceback, so one query
        cannot lose the batch."""
        total = {"total_s": time.perf_counter() - start}
        if isinstance(exc, EXPECTED_ERRORS):
            return failed(query.id, f"{type(exc).__name__}: {exc}", timings=total)
        if self.strict:
            raise exc
        return failed(getattr(query, "id", "query"), f"internal error: {type(exc).__name__}: {exc}", timings=total,
                      error_traceback=traceback.format_exc())

    def _localise(self, query: Query, start: float) -> Localisation:
        """:meth:`localise_query` without its handlers: features, then graph search or the hloc-style peer."""
        try:
            ctx, extract_s = self._context(query)
        except PengGeoError as exc:
            return failed(query.id, f"query image: {exc}", timings={"total_s": time.perf_counter() - start})
        if self.config.mode == "hloc":
            result = self._hloc(ctx)
        else:
            result = self._graph(ctx)
        timings = {"extract_s": extract_s, **result.timings}
        timings["total_s"] = extract_s + timings.get("stage1_s", 0.0) + timings.get("stage2_s", 0.0)
        assumed = self._intrinsics_assumed(query)
        if self.backend is not None:
            assumed += self.backend.assumptions(query)
        if self._downscaled(ctx.camera.width, ctx.camera.height):
            assumed += (f"query features: extracted from the {ctx.camera.width}x{ctx.camera.height} image downscaled to "
                        f"{self.config.query_max_side_px} px on its long side (PipelineConfig.query_max_side_px, which "
                        "bounds the memory of one query; keypoints are in the image's own pixels)",)
        return _with(result, timings=timings, assumed=assumed)

    def _intrinsics_assumed(self, query: Query) -> tuple[str, ...]:
        """The assumption made for a query without intrinsics (none when it has them)."""
        return () if query.camera is not None else (
            f"query intrinsics: a horizontal FOV of {self.config.default_hfov_deg:g} deg with the principal point at "
            "the centre (PipelineConfig.default_hfov_deg; give the query's camera, or fx/fy/cx/cy or fov in a "
            "query metadata CSV)",)

    def _downscaled(self, width: int, height: int) -> bool:
        """Whether a query of this size has its features extracted at ``query_max_side_px`` instead of full size."""
        return self.large_query_matcher is not self.matcher and max(width, height) > self.config.query_max_side_px

    # ------------------------------------------------------------------ shared steps
    def _context(self, query: Query) -> tuple[QueryContext, float]:
        key = f"{_query_key(query)}@{self.config.query_max_side_px}"     # features depend on the extraction cap
        cached = self.cache.features.get(key) if self.cache is not None else None
        if cached is None:
            t = time.perf_counter()
            rgb = self._load(query)
            feats = (self.large_query_matcher if self._downscaled(*rgb.shape[1::-1]) else self.matcher).extract(rgb)
            qf = QueryFeatures(feats, self.store.index.encode(feats.descriptors.astype(np.float32)))
            cached = (qf, time.perf_counter() - t, rgb.shape[1], rgb.shape[0])
            if self.cache is not None:
                self.cache.features[key] = cached
        qf, extract_s, w, h = cached
        camera = self._camera(query, w, h)
        ctx = QueryContext(query, camera, qf, self.store, self.matcher, self.config, self.subset_matcher)
        if self.cache is not None:   # query-to-view matches are the same for every pipeline with these settings
            verify = (self.config.verify_max_error_px, self.config.verify_iterations, self.config.min_verified_inliers)
            ctx._matches = self.cache.contexts.setdefault((key, str(self.store.root), verify), {})
        return ctx, extract_s

    def _load(self, query: Query) -> np.ndarray:
        """The query's image (H, W, 3) uint8 RGB, kept as the last image loaded (what :meth:`followable` reads)."""
        try:
            # an array or a path, checked either way against the size limits (the pixel limit in force, at least
            # MIN_QUERY_SIDE) before any matching (a file from its header, before it is decoded): a failed result
            # then names the real problem
            rgb = matchers.load_image(query.image, min_side=MIN_QUERY_SIDE)
        except matchers.MatcherError as exc:
            raise ImageError(str(exc)) from None
        self._last_image = (_query_key(query), rgb)
        return rgb

    def _camera(self, query: Query, width: int, height: int) -> Camera:
        """The query's camera (its own, else ``default_hfov_deg`` centred), checked against its image's size."""
        camera = query.camera if query.camera is not None else \
            Camera.from_fov(self.config.default_hfov_deg, width, height)
        if camera.size != (width, height):
            raise QueryError(f"query {query.id}: camera is {camera.size[0]}x{camera.size[1]} but the image is "
                             f"{width}x{height}")
        return camera

    def _estimate(self, ctx: QueryContext, edge: int, direction: str, near_xy: np.ndarray | None = None,
                  single_view: bool = False) -> EdgeEstimate:
        if near_xy is not None:        # a tracker's hint: another estimate than the search's (not shared)
            return localise_on_edge(ctx, edge, direction, near_xy, single_view)
        key = (_query_key(ctx.query), edge, direction, single_view, self._stage2_key)
        if self.cache is not None and key in self.cache.estimates:
            return self.cache.estimates[key]
        est = localise_on_edge(ctx, edge, direction, single_view=single_view)
        if self.cache is not None:
            self.cache.estimates[key] = est
        return est

    # ------------------------------------------------------------------ graph mode (PEnG)
    def _graph(self, ctx: QueryContext) -> Localisation:
        cfg, query, g = self.config, ctx.query, self.store.graph
        t1 = time.perf_counter()
        try:
            scores = self.backend.score(query, ctx.features)
        except RetrievalError as exc:
            return failed(query.id, str(exc), timings={"stage1_s": time.perf_counter() - t1})
        candidates = tuple(select_candidates(scores, cfg.top_k, cfg.min_confidence))
        edges = candidate_edges(g, list(candidates), query.heading_deg, cfg.heading_tolerance_deg,
                                scores.edge_scores, cfg.max_edges,
                                photo_headings=self.store.photo_headings if self.store.has_photo_views else None)
        stage1_s = time.perf_counter() - t1
        timings = {"stage1_s": stage1_s}
        if not candidates:
            return failed(query.id, f"stage 1 ({cfg.retrieval}) gave no candidate junction", timings=timings)
        if cfg.stage2 == "none":   # "CVGL only": the best junction is the answer
            return self._fix(query, candidates, (), None, g.xy[candidates[0].node], candidates[0].confidence,
                             query.heading_deg, timings)
        if not edges:
            return failed(query.id, f"no edge at the {len(candidates)} candidate junction(s) agrees with the heading "
                          f"{query.heading_deg:.1f} deg within {cfg.heading_tolerance_deg} deg",
                          candidates=candidates, timings=timings)
        return self._stage2(ctx, candidates, edges, timings)

    def _stage2(self, ctx: QueryContext, candidates: tuple[Candidate, ...], edges: list[CandidateEdge],
                timings: dict, near_xy: np.ndarray | None = None) -> Localisation:
        """Stage 2 on ``edges`` in order (each facing the way(s) the compass allows): stop at the first accepted
        estimate, else keep the successful one with the best fused confidence. When no edge gives a pose and
        ``single_view_fallback`` is on, a second pass tries every edge again allowing single-view poses
        (:func:`peng_geo.localise.edge.localise_on_edge`); its estimates are the ones reported. ``near_xy``: see
        :func:`peng_geo.localise.edge.localise_on_edge`."""
        cfg, query = self.config, ctx.query
        t2 = time.perf_counter()
        tried, chosen, measured_s = self._stage2_pass(ctx, edges, near_xy, single_view=False)
        if cfg.single_view_fallback and not any(e.success for e in tried):
            tried, chosen, second_s = self._stage2_pass(ctx, edges, near_xy, single_view=True)
            measured_s += second_s
        timings["stage2_s"] = measured_s if self.cache is not None else time.perf_counter() - t2
        successes = [e for e in tried if e.success]
        if chosen is None and successes:
            chosen = max(successes, key=lambda e: e.fused_confidence)
        if chosen is None:
            reasons = "; ".join(f"edge {e.edge}: {e.reason}" for e in tried[:4])
            return failed(query.id, f"stage 2 found no pose on {len(tried)} candidate edge(s): {reasons}",
                          candidates=candidates, estimates=tuple(tried), timings=timings)
        return self._fix(query, candidates, tuple(tried), chosen, chosen.pose.center, chosen.fused_confidence,
                         None, timings, pose=chosen.pose)

    def _stage2_pass(self, ctx: QueryContext, edges: list[CandidateEdge], near_xy: np.ndarray | None,
                     single_view: bool) -> tuple[list[EdgeEstimate], EdgeEstimate | None, float]:
        """One pass of :meth:`_stage2` over ``edges`` and their directions, stopping at the first accepted
        estimate: (the estimates tried, the accepted one or None, their measured stage-2 seconds)."""
        tried: list[EdgeEstimate] = []
        measured_s = 0.0
        for ce in edges:
            for direction in self._directions(ce.edge, ctx.query):
                est = _fused(self._estimate(ctx, ce.edge, direction, near_xy, single_view), ce)
                measured_s += est.timings["stage2_s"]
                tried.append(est)
                if _accepted(est, self.config, ctx.query):
                    return tried, est, measured_s
        return tried, None, measured_s

    def localise_on_edges(self, query: Query, edges: Iterable[CandidateEdge],
                          near_xy: np.ndarray | None = None) -> Localisation:
        """Stage 2 alone on ``edges`` (in the order given; each edge's ``confidence`` stands in for stage 1's), for
        a caller that already knows where the query is likely to be (a tracker's prediction: :mod:`peng_geo
        .sequential`); with ``near_xy`` (2,), the predicted position, each edge's PnP goes straight to the
        references nearest it. Features, the compass's choice of direction, acceptance and failures as in
        :meth:`localise_query`; ``timings`` has no ``stage1_s``."""
        start = time.perf_counter()
        edges = list(edges)
        try:
            try:
                ctx, extract_s = self._context(query)
            except PengGeoError as exc:
                return failed(query.id, f"query image: {exc}", timings={"total_s": time.perf_counter() - start})
            if not edges:
                return failed(query.id, "no edge to try", timings={"extract_s": extract_s, "total_s": extract_s})
            result = self._stage2(ctx, (), edges, {}, near_xy)
            timings = {"extract_s": extract_s, **result.timings}
            timings["total_s"] = extract_s + timings.get("stage2_s", 0.0)
            return _with(result, timings=timings)
        except Exception as exc:
            return self._failure(query, exc, start)

    def followable(self, query: Query, fix: Localisation) -> FollowedPoints | None:
        """What the next frame of a sequence can follow from ``fix``, the result of this query (:meth:`follow`):
        the correspondences its chosen estimate stands on (``EdgeEstimate.inliers``) and the query's flow image;
        None when the fix has none (a failure, or a stage-2 path without an edge cloud)."""
        chosen = next((e for e in fix.estimates if e.success and e.pose is fix.pose and e.inliers is not None
                       and e.direction), None) if fix.success and fix.pose is not None else None
        if chosen is None or len(chosen.inliers) < self.config.min_inliers:
            return None
        key = _query_key(query)
        rgb = self._last_image[1] if self._last_image is not None and self._last_image[0] == key else \
            self._load(query)
        return FollowedPoints.from_estimate(chosen, flow_image(rgb), query.id)

    def follow(self, query: Query, previous: FollowedPoints, predicted: Pose) -> \
            tuple[Localisation, FollowedPoints | None]:
        """Stage 2 for a frame whose pose is predicted (``predicted``, e.g. :func:`peng_geo.localise.follow
        .predicted_pose` of a tracker's dead reckoning): ``previous``'s points followed into ``query``'s image by
        optical flow and PnP on them (:mod:`peng_geo.localise.follow`; no feature extraction, no stage 1). Returns
        the fix (a failed result with its reason when too few points follow or a gate rejects the pose;
        ``timings["stage2_s"]`` the flow and PnP, ``extract_s`` the image's decoding) and what the next frame can
        follow (None on failure). Never raises for a bad image: as :meth:`localise_query`."""
        start = time.perf_counter()
        try:
            rgb = self._load(query)
            camera = self._camera(query, rgb.shape[1], rgb.shape[0])
            decode_s = time.perf_counter() - start
            est, following = follow_on_edge(self.store, previous, flow_image(rgb), camera, predicted, query,
                                            self.config)
            timings = {"extract_s": decode_s, "stage2_s": est.timings["stage2_s"]}
            timings["total_s"] = time.perf_counter() - start
            assumed = self._intrinsics_assumed(query)
            if not est.success:
                return failed(query.id, f"following the previous frame's points: {est.reason}", estimates=(est,),
                              timings=timings, assumed=assumed), None
            fix = self._fix(query, (), (est,), est, est.pose.center, est.confidence, None, timings, pose=est.pose)
            return _with(fix, assumed=assumed), following
        except Exception as exc:
            return self._failure(query, exc, start), None

    def _directions(self, edge: int, query: Query) -> list[str]:
        """The way(s) the query may face along ``edge``: the compass decides; without one, both are tried."""
        if query.heading_deg is None:
            return ["forward", "backward"]
        return [direction_for(self.store, edge, query.heading_deg)]

    def _fix(self, query: Query, candidates: tuple[Candidate, ...], estimates: tuple[EdgeEstimate, ...],
             chosen: EdgeEstimate | None, position: np.ndarray, confidence: float, yaw: float | None,
             timings: dict, pose: Pose | None = None, uncertainty: EdgeEstimate | None = None) -> Localisation:
        """The fix; its covariance and yaw sigma are those of ``uncertainty`` (default: ``chosen``), when given."""
        g = self.store.graph
        source = uncertainty if uncertainty is not None else chosen
        xy = np.asarray(position, float)
        lat, lon = g.frame.to_latlon(xy[:2])
        if pose is not None:
            forward = pose.R[2]
            yaw = float(np.degrees(np.arctan2(forward[0], forward[1])) % 360.0)
        pos3 = xy if xy.shape == (3,) else np.array([xy[0], xy[1], self.store.camera_height_m])
        return Localisation(query.id, True, position=pos3, lat=float(lat), lon=float(lon),
                            yaw_deg=math.nan if yaw is None else float(yaw), pose=pose, confidence=float(confidence),
                            edge=None if chosen is None else chosen.edge, candidates=candidates, estimates=estimates,
                            timings=timings, covariance_en=None if source is None else source.covariance_en,
                            yaw_sigma_deg=math.nan if source is None else source.yaw_sigma_deg,
                            reference_covariance_en=None if source is None else source.reference_covariance_en,
                            pose_method="" if chosen is None else chosen.pose_method)

    # ------------------------------------------------------------------ hloc-style mode (the peer)
    def _hloc(self, ctx: QueryContext) -> Localisation:
        cfg, query, store = self.config, ctx.query, self.store
        t1 = time.perf_counter()
        sims = store.similarities(ctx.features.vlad, query.heading_deg if cfg.hloc_use_heading else None)
        top = [store.index.names[i] for i in np.argsort(-sims)[:cfg.hloc_top_k]]
        views = [store.view(n) for n in top]
        verified = [(ctx.match(v)[1], k) for k, v in enumerate(views)]
        timings = {"stage1_s": time.perf_counter() - t1}
        t2 = time.perf_counter()
        n_best, k_best = max(verified)
        if n_best < cfg.min_verified_inliers:
            return failed(query.id, f"hloc: no retrieved reference verifies (best {n_best} inliers)",
                          timings={**timings, "stage2_s": time.perf_counter() - t2})
        best = views[k_best]
        partner = self._hloc_partner(ctx, best, views, verified)
        if partner is None:
            return failed(query.id, f"hloc: no neighbour of {best.name} within {cfg.hloc_neighbour_m} m to "
                          "triangulate with", timings={**timings, "stage2_s": time.perf_counter() - t2})
        X, idx_best, idx_partner = triangulate_views(ctx, best, best.pose, partner, partner.pose)
        sources = [(ctx.match(best)[0].indices, idx_best, X), (ctx.match(partner)[0].indices, idx_partner, X)]
        p2d, p3d = lift_to_3d(sources, ctx.features.features.keypoints)
        pose, n_in, reason, inliers = solve_pnp_inliers(p2d, p3d, ctx.camera, cfg)
        if pose is None:
            timings["stage2_s"] = time.perf_counter() - t2
            return failed(query.id, f"hloc: {reason}", timings=timings)
        u = fix_uncertainty(pose, p2d[inliers], p3d[inliers], ctx.camera,   # references by their raw metadata
                            metadata_uncertainty(store, [best.node, partner.node]),
                            np.array([best.pose.center[:2], partner.pose.center[:2]]))
        timings["stage2_s"] = time.perf_counter() - t2
        conf = n_in / (n_in + cfg.accept_inliers)
        est = EdgeEstimate(-1, True, pose=pose, num_inliers=n_in, confidence=conf, fused_confidence=conf,
                           references=(best.name, partner.name), covariance_en=u.covariance_en,
                           yaw_sigma_deg=u.yaw_sigma_deg, reference_covariance_en=u.reference_covariance_en)
        return self._fix(query, (), (est,), None, pose.center, conf, None, timings, pose=pose, uncertainty=est)

    def _hloc_partner(self, ctx: QueryContext, best: Any, views: list, verified: list) -> Any:
        """The best-verified other retrieved view within ``hloc_neighbour_m`` of the best, else the nearest view of
        another node facing the same way."""
        cfg = self.config
        near = [(n, views[k]) for n, k in sorted(verified, reverse=True)
                if views[k].node != best.node and np.linalg.norm(views[k].pose.center - best.pose.center)
                <= cfg.hloc_neighbour_m
                and float(angle_diff_deg(views[k].heading_deg, best.heading_deg)) <= cfg.hloc_partner_heading_deg]
        if near and near[0][0] >= cfg.min_verified_inliers:
            return near[0][1]
        g = self.store.graph
        d = np.linalg.norm(g.xy - g.xy[best.node], axis=1)
        for j in np.argsort(d)[1:8]:
            if d[j] > cfg.hloc_neighbour_m:
                break
            for v in self.store.views_of(int(j)):
                if float(angle_diff_deg(v.heading_deg, best.heading_deg)) <= cfg.hloc_partner_heading_deg:
                    return v
        return None


def _brute_force_variant(matcher: Any) -> Any:
    """The same matcher with brute-force search, for matching against a few hundred descriptors (a FLANN index costs
    more to build than such a search); the matcher itself where it has no such option."""
    if getattr(matcher.config, "matcher", None) == "flann":
        return matcher.with_options(matcher="bf")
    return matcher


def _capped_variant(matcher: Any, max_side: int | None) -> Any:
    """The same matcher extracting at most ``max_side`` px on the long side (keypoints still in the original pixels);
    the matcher itself without a cap, or where its own ``resize_max`` is already at most that."""
    own = matcher.config.resize_max
    if max_side is None or (own is not None and own <= max_side):
        return matcher
    return matcher.with_options(resize_max=int(max_side))


def _accepted(est: EdgeEstimate, cfg: PipelineConfig, query: Query) -> bool:
    """Whether ``est`` ends the search over candidate edges. A single-view pose never does: it stands on one
    reference's relative pose and a few points, so the second pass compares every edge's (by fused confidence)
    rather than taking the first."""
    if not est.success or est.pose_method == "single-view":
        return False
    if cfg.stage2 == "coarse":
        return est.num_inliers >= cfg.accept_inliers
    return est.num_inliers >= cfg.accept_inliers and est.rotation_error_deg <= stop_threshold_deg(cfg, query)


def _fused(est: EdgeEstimate, ce: CandidateEdge) -> EdgeEstimate:
    """Fusion of both stages' confidences: the product (both in [0, 1], read as independent evidence)."""
    return _with(est, fused_confidence=float(est.confidence * ce.confidence))


def _with(obj: Any, **changes: Any) -> Any:
    import dataclasses
    return dataclasses.replace(obj, **changes)


def _query_key(query: Query) -> str:
    img = query.image
    if isinstance(img, np.ndarray):
        return f"{query.id}#array{id(img)}"
    return f"{query.id}#{Path(img)}"


__all__ = ["PEnG", "PipelineConfig", "SharedCache", "MIN_QUERY_SIDE"]
