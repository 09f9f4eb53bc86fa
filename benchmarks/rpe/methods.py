"""Methods of the relative pose benchmark: matchers (with their caches) x solver paths.

Paths (every one runs on the same cached matches of its matcher):

* ``tri2``: triangulate the matches of the two neighbouring references with their poses (the kernel's
  ``solvers.triangulate_pair`` under :data:`TRIANGULATION`: stage 2's online filters), lift the query's matches
  to BOTH references onto those 3D points (``solvers.lift_matches``, as stage 2's ``lift_to_3d``), then PnP with
  an absolute solver.
* ``tri4``: as ``tri2`` plus the outer pairs (refs[2], refs[0]) and (refs[1], refs[3]); a query keypoint takes its
  point from the nearest pair that has one (farther pairs triangulate worse, so they only fill in: never pooled on an
  equal footing).
* ``rel``: relative pose from each neighbouring reference to the query with a relative solver; each gives the
  query's rotation and the bearing of its centre from that reference; the centre is the least-squares intersection
  of the two bearing rays (``solvers.intersect_rays``, in 3-D, barely pulled towards the references' mean centre:
  :data:`REL_PRIOR_WEIGHT`), the rotation their chordal mean (``solvers.rotation_mean``): the kernel stage 2's
  ``relative`` refinement uses, without its road-specific parts (horizontal rays, the pull towards the coarse
  position, the projection onto the edge). With one reference (Strecha pairs) only the relative pose is evaluated.
* ``mle`` / ``map`` / ``mle-index``: maximum-likelihood tracks and joint refinement / 2D-3D matching / ``mle`` with
  the query matched to every reference by one search in an offline feature index (``benchmarks.rpe.mle``).
* ``baseline`` (matcher ``baseline`` = OpenCV SIFT, brute force, 0.8 ratio, no mutual check):
  ``cv2.triangulatePoints`` from the two references, no filtering, pycolmap absolute pose at its defaults; on
  data with one reference per item (Strecha pairs) ``cv2.findEssentialMat`` (RANSAC, its defaults) +
  ``cv2.recoverPose``.

Timing per query, the same rule for every row: ``match_s`` = the query's feature extraction + every match that
involves the query (online); ``solve_s`` = everything else computed per query (triangulation of the two
references in the tri / baseline paths, chaining, PnP, refinement; or the relative poses and the positioning);
``offline_s`` = work on the references alone that a deployed system precomputes once per reference set:
reference-reference matches, the tracks of ``mle`` / ``map``, the feature index of ``mle-index`` (reference
features are offline everywhere).
"""
from __future__ import annotations

import importlib.util
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.rpe.cache import MatchCache, PairMatches
from benchmarks.rpe.datasets import Item, View
from benchmarks.rpe.metrics import FAILED, PoseErrors, relative_pose_errors
from benchmarks.rpe.tracks import feature_keys
from peng_geo.localise.config import PipelineConfig
from solvers import (ABSOLUTE_METHODS, RELATIVE_METHODS, Camera, LiftSource, Pose, estimate_absolute_pose,
                     estimate_relative_pose, intersect_rays, lift_matches, rotation_error_deg, rotation_mean,
                     triangulate_pair)

PATHS = ("tri2", "tri4", "mle", "mle-index", "map", "map-ba", "rel")
#: Paths built on the references' feature tracks (``benchmarks.rpe.mle``).
TRACK_PATHS = ("mle", "mle-index", "map", "map-ba")
#: Paths that need separable features (a descriptor per keypoint): not applicable to dense matchers.
FEATURE_PATHS = ("mle-index", "map", "map-ba")
#: Paths that end in the joint refinement (their threshold grid and seed solver are ``mle``'s).
REFINED_PATHS = ("mle", "mle-index", "map-ba")
PNP_THRESHOLDS_PX = (1.0, 2.0, 4.0, 8.0)
#: ``mle``'s PnP threshold is also its robust-loss scale and the gate of its query-only tracks: finer values matter.
MLE_THRESHOLDS_PX = (0.5, 1.0, 2.0, 4.0)
#: ``mle`` ends in the same joint refinement whatever PnP seeds it: one seed solver (PoseLib's LO-RANSAC).
MLE_SOLVERS = ("poselib",)
RELATIVE_THRESHOLDS_PX = (0.5, 1.0, 2.0, 4.0)
SOLVER_PACKAGES = {"pycolmap": "pycolmap", "poselib": "poselib"}
#: The tri paths' filters on a reference pair's points (``solvers.triangulate_pair``): the product's own, those of
#: stage 2's online triangulation (``PipelineConfig``'s defaults: 4 px, 1 deg, 0.5 m).
_PRODUCT = PipelineConfig()
TRIANGULATION = {"max_reprojection_error_px": _PRODUCT.triangulation_max_error_px,
                 "min_triangulation_angle_deg": _PRODUCT.triangulation_min_angle_deg,
                 "min_depth": _PRODUCT.triangulation_min_depth_m}
#: The ``rel`` path's pull of the rays' meeting point towards the references' mean centre: only enough to keep
#: (near-)parallel rays solvable; the rays alone decide the position (stage 2's road-specific pull is 1e-2 towards
#: its coarse position: on KITTI, sift, that pull towards refs[0] gives 4.78 m median against 7.1-10.5 m here,
#: i.e. it mostly reports the reference's own position; see ``PipelineConfig.relative_prior_weight``).
REL_PRIOR_WEIGHT = 1e-9


# ---------------------------------------------------------------------------------------------------- matchers
@dataclass(frozen=True)
class MatcherSpec:
    """A row label, the registry name and its config (plain values)."""

    label: str
    name: str
    config: tuple[tuple[str, Any], ...] = ()
    cache_label: str = ""  # the cache files' name ("" = label): specs with identical configs share one cache
    query_config: tuple[tuple[str, Any], ...] = ()  # overrides for the query images only (references offline)
    #: a query-size sweep: fractions of the query's native long side, expanded per data set (``sweep_members``)
    query_scales: tuple[float, ...] = ()
    family: str = ""  # a sweep member: the sweep row it may be reported as ("" = a row of its own)
    query_px: int | None = None  # a sweep member: the query's long side in pixels

    @property
    def cache_name(self) -> str:
        return self.cache_label or self.label

    def sweep_members(self, query_long_side: int) -> list["MatcherSpec"]:
        """The candidates of a sweep spec for queries whose longest side is ``query_long_side`` px, smallest
        first: the query downscaled to each of ``query_scales`` (the references stay at full resolution,
        offline). The full-size candidate is the plain matcher and shares its cache."""
        members = []
        for scale in sorted(self.query_scales):
            px = min(query_long_side, int(round(scale * query_long_side)))
            full = px == query_long_side  # the plain matcher: with the default config, its cache is the plain row's
            members.append(replace(self, label=f"{self.name}-q{px}", query_scales=(), family=self.label,
                                   query_px=px, query_config=() if full else (("resize_max", px),),
                                   cache_label=self.name if full and not self.config else ""))
        return members

    def create(self, query: bool = False) -> Any:
        import matchers
        config = {**dict(self.config), **(dict(self.query_config) if query else {})}   # the query's override
        return matchers.get_matcher(self.name, **config)


BASELINE = MatcherSpec("baseline", "sift", (("matcher", "bf"), ("ratio", 0.8), ("mutual", False)))
#: The baseline's own matches (the same config, the same cache) run through every other path: separates what the
#: paths gain from what the matcher settings (FLANN, mutual check) cost.
SIFT_BF = MatcherSpec("sift-bf", "sift", BASELINE.config, cache_label="baseline")
#: The cheap online front end: references at full resolution (offline), the query downscaled (SIFT's cost is its
#: image pyramid: 0.25x the pixels at half size). Its descriptors still match the full-resolution ones because SIFT
#: is scale-normalised; keypoints are mapped back to the query's own pixels. The size is chosen per (path, solver)
#: on the validation split (``runner.pick_query_size``): the smallest whose validation error is no worse than the
#: baseline's, i.e. the cheapest query that keeps the plain approach's accuracy.
QUERY_SCALES = (0.5, 0.625, 0.75, 1.0)
#: The matchers that get a query-size sweep row (``<name>-qval``): the scale-normalised SIFT family.
QUERY_SWEEP_MATCHERS = ("sift", "rootsift")


def query_sweep(name: str) -> MatcherSpec:
    """The query-size sweep spec of registry matcher ``name`` (its row label ``<name>-qval``)."""
    return MatcherSpec(f"{name}-qval", name, (), query_scales=QUERY_SCALES)


CANDIDATE_MATCHERS = ("sift", "rootsift", "orb", "akaze", "loftr", "disk_lightglue")


def matcher_availability() -> tuple[list[MatcherSpec], dict[str, str]]:
    """(available specs, {unavailable name: reason}) over the candidate matchers and the pointmap adapter."""
    import matchers
    status = matchers.available()
    ok, missing = [], {}
    for name in CANDIDATE_MATCHERS:
        answer = status.get(name, "not registered")
        if answer is True:
            ok.append(MatcherSpec(name, name))
            ok += [SIFT_BF] if name == "sift" else []
            ok += [query_sweep(name)] if name in QUERY_SWEEP_MATCHERS else []
        else:
            missing[name] = str(answer)
    if status.get("mast3r", "not registered") is not True:
        missing["mast3r"] = f"learned pointmap path (MASt3R + PnP) unavailable: {status.get('mast3r')}"
    else:  # its matches (with points3D unused) run through the same geometric paths
        ok.append(MatcherSpec("mast3r", "mast3r"))
    return ok, missing


def solver_availability() -> tuple[dict[str, list[str]], dict[str, str]]:
    """({"absolute": [...], "relative": [...]} usable methods, {unusable method: reason})."""
    usable: dict[str, list[str]] = {"absolute": [], "relative": []}
    missing = {}
    for kind, names in (("absolute", ABSOLUTE_METHODS), ("relative", RELATIVE_METHODS)):
        for name in names:
            package = next((p for prefix, p in SOLVER_PACKAGES.items() if name.startswith(prefix)), None)
            if package and importlib.util.find_spec(package) is None:
                missing[f"{kind}:{name}"] = f"package {package!r} is not installed (pip install {package})"
            else:
                usable[kind].append(name)
    return usable, missing


# ---------------------------------------------------------------------------------------------------- matching
class MatchProvider:
    """Features (FeatureStore) and matches (MatchCache) of one matcher for one data set, computed once."""

    def __init__(self, spec: MatcherSpec, cache_dir: Path) -> None:
        from matchers import FeatureMatcher, FeatureStore
        self.spec = spec
        self.matcher = spec.create()
        self.query_matcher = spec.create(query=True) if spec.query_config else self.matcher
        self.queries: set[str] = set()
        self.feature_based = isinstance(self.matcher, FeatureMatcher)
        self.store = FeatureStore(cache_dir / f"{spec.cache_name}-features.h5")
        self.cache = MatchCache(cache_dir / f"{spec.cache_name}-matches.h5")
        #: online seconds re-measured in this run (``retime_online``), overriding the cached ones
        self.online_extract_s: dict[str, float] = {}
        self.online_match_s: dict[tuple[str, str], float] = {}

    def prepare(self, views: dict[str, View], pairs: list[tuple[str, str]], commit_every: int = 64,
                queries: set[str] | frozenset = frozenset()) -> None:
        """Extract every missing image (``queries`` with the spec's query config) and match every missing pair
        (name0, name1); persists both caches."""
        self.queries = set(queries)
        todo = [p for p in dict.fromkeys(pairs) if p not in self.cache]
        if self.feature_based:
            # queries too: the 2D-3D paths match a query's features to no other image's
            self._extract(list(dict.fromkeys([*(x for p in todo for x in p), *sorted(self.queries)])), views,
                          commit_every)
        for k, (a, b) in enumerate(todo):
            self.cache.put(a, b, self._match(a, b, views))
            if (k + 1) % 256 == 0:
                self.cache.save()
        self.cache.save()

    def _extract(self, names: list[str], views: dict[str, View], commit_every: int) -> None:
        present = set(self.store.names())
        meta = {"matcher": self.matcher.name or self.spec.name, "config": self.matcher.config.to_dict()}
        pending = {}
        for name in names:
            if name in present and name in self.cache.extract_s:
                continue
            start = time.perf_counter()
            pending[name] = self.matcher_for(name).extract(views[name].load())
            self.cache.put_extract_time(name, time.perf_counter() - start)
            if len(pending) >= commit_every:
                self.store.put_many(pending, overwrite=True, meta=meta)
                pending = {}
        if pending:
            self.store.put_many(pending, overwrite=True, meta=meta)

    def _match(self, a: str, b: str, views: dict[str, View]) -> PairMatches:
        if self.feature_based:
            f = self.store.get_many([a, b])
            m = self.matcher.match_features(f[a], f[b])
        else:
            m = self.matcher.match(views[a].load(), views[b].load())
        return PairMatches(m.keypoints0, m.keypoints1, m.scores, m.indices, float(m.timings.get("total_s", m.timings.get("match_s", 0.0))))

    def get(self, a: str, b: str) -> PairMatches:
        return self.cache.pairs[(a, b)]

    def matcher_for(self, name: str) -> Any:
        """The matcher that extracts image ``name``: the query config for queries, else the spec's."""
        return self.query_matcher if name in self.queries else self.matcher

    def extract_s(self, name: str) -> float:
        """Seconds the image's feature extraction took: re-measured in this run where it was, else cached."""
        return self.online_extract_s.get(name, self.cache.extract_s.get(name, 0.0))

    def match_s(self, a: str, b: str) -> float:
        """Seconds the pair's match took: re-measured in this run where it was, else cached."""
        return self.online_match_s.get((a, b), self.get(a, b).match_s)

    def query_features(self, name: str) -> Any:
        """A query's stored features (read outside any clock: online they come straight from the extraction)."""
        return self.store.get_many([name])[name]


def retime_online(items: list[Item], work: list[tuple[MatchProvider, list[str]]], views: dict[str, View]) -> None:
    """Re-measure the online work of every (provider, its paths) on ``items``, interleaved query by query: each
    query image is decoded once (outside the clock: a camera delivers pixels), then every matcher in turn extracts
    it and matches it to the references its paths use. The caches' times were measured whenever each cache was
    built, possibly under a different machine load; measured side by side, no row is favoured by when its cache
    was made. Results replace the cached times in memory (the caches are not rewritten)."""
    from matchers import load_image
    for item in items:
        q = item.query.name
        image = load_image(views[q].load())
        for prov, paths in work:
            if prov.feature_based:
                matcher = prov.matcher_for(q)
                start = time.perf_counter()
                matcher.extract(image)
                prov.online_extract_s[q] = time.perf_counter() - start
            pairs = {p for path in paths if applies(item, path) for p in needed_pairs(item, path) if q in p}
            for a, b in sorted(pairs):
                prov.online_match_s[(a, b)] = prov._match(a, b, views).match_s


def tri_pairs(item: Item, path: str) -> list[tuple[int, int]]:
    """Reference pairs (indices into item.refs) a triangulation path uses, nearest first."""
    pairs = [(0, 1)]
    if path == "tri4":
        n = len(item.refs)
        pairs += [(2, 0)] if n > 2 else []
        pairs += [(1, 3)] if n > 3 else []
    return pairs


def applies(item: Item, path: str) -> bool:
    """Whether ``path`` can run on ``item`` (tri / mle / map need two references; tri4 at least three)."""
    if path == "tri2" or path in TRACK_PATHS:
        return len(item.refs) >= 2
    if path == "tri4":
        return len(item.refs) >= 3
    return len(item.refs) >= 1


def needed_pairs(item: Item, path: str) -> list[tuple[str, str]]:
    """Image-name pairs (query first for query pairs; reference pairs as (refs[a], refs[b])) a path matches."""
    q = item.query.name
    if path == "rel" or (path == "baseline" and len(item.refs) == 1):
        return [(q, r.name) for r in item.refs[:2]]
    if path in TRACK_PATHS:
        from benchmarks.rpe.mle import ref_pairs
        refs = [(item.refs[a].name, item.refs[b].name) for a, b in ref_pairs(item)]
        return [(q, r.name) for r in item.refs] + refs if path == "mle" else refs
    pairs = tri_pairs(item, path)
    used = sorted({i for p in pairs for i in p})
    return [(q, item.refs[i].name) for i in used] + [(item.refs[a].name, item.refs[b].name) for a, b in pairs]


# ---------------------------------------------------------------------------------------------------- solving
@dataclass
class Estimate:
    """A method's answer for one item: query pose (world-to-camera, the method's world; None if failed or not
    estimated), its pose relative to refs[0] (cam_q_from_cam_ref0), the reason for a failure, seconds spent."""

    pose: Pose | None
    rel_to_ref0: Pose | None
    reason: str
    solve_s: float
    match_s: float
    num_points: int = 0
    offline_s: float = 0.0


def triangulate_plain(kp0: np.ndarray, kp1: np.ndarray, cam0: Camera, pose0: Pose, cam1: Camera,
                      pose1: Pose) -> np.ndarray:
    """``cv2.triangulatePoints`` with P = K [R | t], no filtering of any kind: (N, 3) (non-finite where w = 0)."""
    import cv2
    P0 = cam0.K @ np.column_stack([pose0.R, pose0.t])
    P1 = cam1.K @ np.column_stack([pose1.R, pose1.t])
    if len(kp0) == 0:
        return np.zeros((0, 3))
    Xh = cv2.triangulatePoints(P0, P1, np.ascontiguousarray(kp0.T), np.ascontiguousarray(kp1.T))
    with np.errstate(divide="ignore", invalid="ignore"):
        return (Xh[:3] / Xh[3]).T


def chain_points(item: Item, prov: MatchProvider, path: str, plain: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """2D query points (M, 2) and their 3D points (M, 3) from the path's reference pairs, nearest pair first
    (``solvers.lift_matches``: a query keypoint gets at most one point, the first found). ``plain``: the baseline's
    unfiltered ``cv2.triangulatePoints`` instead of the kernel's filtered triangulation."""
    q = item.query.name
    sources, query_pixels = [], []
    for a, b in tri_pairs(item, path):
        ra, rb = item.refs[a], item.refs[b]
        m = prov.get(ra.name, rb.name)
        if plain:
            X = triangulate_plain(m.keypoints0, m.keypoints1, ra.camera, ra.pose, rb.camera, rb.pose)
            rows = np.flatnonzero(np.all(np.isfinite(X), axis=1))
            X = X[rows]
        else:
            X, rows = triangulate_pair(m.keypoints0, m.keypoints1, ra.camera, ra.pose, rb.camera, rb.pose,
                                       **TRIANGULATION)
        for ref, side in ((ra, 0), (rb, 1)):
            pair_keys = feature_keys(m, side)
            mq = prov.get(q, ref.name)
            sources.append(LiftSource(feature_keys(mq, 0), feature_keys(mq, 1), [pair_keys[r] for r in rows], X))
            query_pixels.append(mq.keypoints0)
    lifted = lift_matches(sources)
    return lifted.select(query_pixels).astype(float).reshape(-1, 2), lifted.points


def match_seconds(item: Item, prov: MatchProvider, path: str) -> float:
    """Online: the query's extraction plus every match of the path that involves the query."""
    q = item.query.name
    return prov.extract_s(q) + sum(prov.match_s(a, b) for a, b in needed_pairs(item, path) if q in (a, b))


def offline_seconds(item: Item, prov: MatchProvider, path: str) -> float:
    """Offline: every match of the path between two references."""
    q = item.query.name
    return sum(prov.match_s(a, b) for a, b in needed_pairs(item, path) if q not in (a, b))


def solve_tri(item: Item, prov: MatchProvider, path: str, solver: str, max_error_px: float | None) -> Estimate:
    """Triangulate + PnP (``path`` tri2 / tri4 / baseline); ``max_error_px`` None = the solver's default."""
    start = time.perf_counter()
    plain = path == "baseline"
    p2d, p3d = chain_points(item, prov, "tri2" if plain else path, plain=plain)
    opts = {"seed": 0} if max_error_px is None else {"seed": 0, "max_error_px": max_error_px}
    res = estimate_absolute_pose(p2d, p3d, item.query.camera, solver, **opts)
    solve_s = time.perf_counter() - start
    match_s = match_seconds(item, prov, "tri2" if plain else path)
    off = offline_seconds(item, prov, "tri2" if plain else path)
    return _estimate(item, res.pose if res.success else None, res.reason, solve_s, match_s, len(p2d), off)


def _estimate(item: Item, pose: Pose | None, reason: str, solve_s: float, match_s: float, n: int,
              offline_s: float) -> Estimate:
    """An Estimate of an absolute query pose (None = failed, with ``reason``)."""
    if pose is None:
        return Estimate(None, None, reason, solve_s, match_s, n, offline_s)
    return Estimate(pose, pose @ item.refs[0].pose.inverse(), "", solve_s, match_s, n, offline_s)


def solve_ml_path(item: Item, prov: MatchProvider, path: str, solver: str, threshold: float | None) -> Estimate:
    """``mle`` (tracks, PnP, joint refinement), ``mle-index`` (the same, the query matched by one index search) or
    ``map`` (2D-3D matching, PnP); see ``benchmarks.rpe.mle``. The tracks' and the index's build time is offline
    (memoised per reference set); a ``map`` / ``mle-index`` query's search time is measured here (its query
    features come from the store; their extraction is charged as for every path)."""
    from benchmarks.rpe.mle import ref_model, solve_map, solve_mle, solve_mle_index
    # offline, memoised: outside the clock
    model = ref_model(item, prov, with_descriptors=path in ("map", "map-ba"), with_index=path == "mle-index")
    off = offline_seconds(item, prov, path) + model.build_s(path)
    query = prov.query_features(item.query.name) if path != "mle" and prov.feature_based else None
    start = time.perf_counter()
    if path == "mle":
        pose, reason, n = solve_mle(item, prov, solver, threshold)
        match_s = match_seconds(item, prov, path)
    elif path == "mle-index":
        pose, reason, n, search_s = solve_mle_index(item, prov, query, solver, threshold)
        match_s = prov.extract_s(item.query.name) + search_s
        start += search_s  # the one search is in match_s, not solve_s
    else:
        pose, reason, n, m2d3d = solve_map(item, prov, query, solver, threshold, refine=path == "map-ba")
        match_s = prov.extract_s(item.query.name) + m2d3d
        start += m2d3d  # the 2D-3D match is in match_s, not solve_s
    return _estimate(item, pose, reason, time.perf_counter() - start, match_s, n, off)


def solve_baseline_rel(item: Item, prov: MatchProvider) -> Estimate:
    """The one-reference baseline: ``cv2.findEssentialMat`` (RANSAC, OpenCV's defaults) + ``cv2.recoverPose``
    on the baseline matches (query pixels mapped into the reference's calibration when the two differ)."""
    import cv2
    start = time.perf_counter()
    ref, q = item.refs[0], item.query
    m = prov.get(q.name, ref.name)
    match_s = match_seconds(item, prov, "baseline")
    kq = q.camera.unproject(m.keypoints0) @ ref.camera.K.T  # same rays, the reference's K
    kr = np.ascontiguousarray(m.keypoints1, np.float64)
    kq = np.ascontiguousarray(kq[:, :2], np.float64)
    if len(kr) < 5:
        return Estimate(None, None, f"{len(kr)} matches: the 5-point solver needs 5", 0.0, match_s)
    E, mask = cv2.findEssentialMat(kr, kq, ref.camera.K, method=cv2.RANSAC)
    if E is None or E.shape != (3, 3):
        return Estimate(None, None, "cv2.findEssentialMat found no unique essential matrix", 0.0, match_s)
    _, R, t, _ = cv2.recoverPose(E, kr, kq, ref.camera.K, mask=mask)
    rel = Pose(R, t.ravel())  # x_q = R x_ref + t: cam_q_from_cam_ref
    return Estimate(None, rel, "", time.perf_counter() - start, match_s)


def solve_rel(item: Item, prov: MatchProvider, solver: str, max_error_px: float | None) -> Estimate:
    """Relative pose to refs[0] (and refs[1]) -> query rotation and centre by bearing-ray intersection."""
    start = time.perf_counter()
    q = item.query
    opts = {"seed": 0} if max_error_px is None else {"seed": 0, "max_error_px": max_error_px}
    rels, Rs, centres, dirs, reason = [], [], [], [], ""
    for ref in item.refs[:2]:
        m = prov.get(q.name, ref.name)
        res = estimate_relative_pose(m.keypoints1, m.keypoints0, ref.camera, q.camera, solver, **opts)
        if not res.success:
            reason = res.reason
            break
        rel = res.pose                                    # cam_q_from_cam_ref, |t| = 1
        R_q = rel.R @ ref.pose.R
        rels.append(rel)
        Rs.append(R_q)
        centres.append(ref.pose.center)
        dirs.append(-ref.pose.R.T @ rel.R.T @ rel.t)      # world direction from the reference to the query
    match_s = match_seconds(item, prov, "rel")
    if reason:
        return Estimate(None, None, reason, time.perf_counter() - start, match_s)
    if len(rels) < 2:  # one reference: relative pose only
        return Estimate(None, rels[0], "", time.perf_counter() - start, match_s)
    R = rotation_mean(Rs)
    C = intersect_rays(np.array(centres), np.array(dirs), np.mean(centres, axis=0), REL_PRIOR_WEIGHT)
    return Estimate(Pose.from_center(R, C), rels[0], "", time.perf_counter() - start, match_s)


def errors_of(item: Item, est: Estimate) -> PoseErrors:
    """Position (m), rotation (deg) and relative-pose direction error of an estimate against ground truth."""
    true_rel = item.query.true_pose @ item.refs[0].true_pose.inverse()
    if est.rel_to_ref0 is None:
        return FAILED
    rot_rel, dir_err = relative_pose_errors(est.rel_to_ref0, true_rel)
    if est.pose is None:  # relative pose only
        return PoseErrors(math.inf, rot_rel, dir_err)
    pos = float(np.linalg.norm(est.pose.center - item.query.true_pose.center))
    return PoseErrors(pos, rotation_error_deg(est.pose.R, item.query.true_pose.R), dir_err)


def solve(item: Item, prov: MatchProvider, path: str, solver: str, max_error_px: float | None) -> Estimate:
    """Dispatch one (path, solver) on one item."""
    if path == "rel":
        return solve_rel(item, prov, solver, max_error_px)
    if path == "baseline" and len(item.refs) == 1:
        return solve_baseline_rel(item, prov)
    if path in TRACK_PATHS:
        return solve_ml_path(item, prov, path, solver, max_error_px)
    return solve_tri(item, prov, path, solver, max_error_px)
