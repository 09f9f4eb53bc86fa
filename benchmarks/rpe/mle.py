"""The maximum-likelihood paths of the relative pose benchmark (see ``methods`` for the others).

* ``mle``: offline, the references' tracks (every cached reference pair) triangulated from all their observations
  at once (``solvers.bundle.triangulate_ml``, no angle filter: the joint refinement weights a poorly
  triangulated point by its own rays instead of dropping it); online, the query's matches to every reference link
  its keypoints to tracks, PnP gives an initial pose, the query keypoints matched to references but to no track
  become query + reference tracks triangulated with that pose, and one robust joint refinement of the query pose
  and every involved point (reference poses fixed) over all their observations gives the estimate.
* ``map``: 2D-3D matching. Offline, the same tracks with one descriptor each (``tracks.track_descriptors``) and a
  FLANN index over them (``matchers.FeatureIndex``); online, the query's features are searched in it once (ratio
  test, one-to-one), then PnP. This is the fast path: nothing online depends on the number of references.
* ``mle-index``: ``mle`` with the query's matches to every reference found by ONE search in a FLANN index of all
  the references' features (``matchers.FeatureIndex``, built offline with the tracks) instead of one match per
  reference: the online cost of ``map`` (one search) with the evidence of ``mle`` (query-reference matches, so the
  query-only tracks too). Per reference the index applies the matcher's ratio test; one-to-one replaces the mutual
  check (see ``matchers.index``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from benchmarks.rpe.datasets import Item
from benchmarks.rpe.tracks import TrackMap, feature_keys, build_tracks, link_query, track_descriptors
from matchers import FeatureIndex, Features
from solvers import Pose, estimate_absolute_pose
from solvers.bundle import Observations
from solvers.tracks import query_only_tracks, refine_query_pose

#: Reference pairs (indices into item.refs) whose matches build the tracks: the near pair, then each outer
#: reference with the near reference beside it (see ``ref_pairs``).
NEAR_PAIR = (0, 1)
#: Tracks are kept when every kept observation is within this (pixels) after their own refinement.
TRACK_MAX_ERROR_PX = 8.0


@dataclass
class RefModel:
    """Offline state of one reference set: tracks, their descriptors (``map`` only), the references' feature
    index (``mle-index`` only), and the seconds each took to build (the reference matches' own time is counted by
    the caller)."""

    tracks: TrackMap
    tracks_s: float
    desc_ids: np.ndarray | None = None
    descriptors: np.ndarray | None = None
    descriptors_s: float = 0.0
    track_index: FeatureIndex | None = None
    index: FeatureIndex | None = None

    def build_s(self, path: str) -> float:
        """Offline seconds of what ``path`` uses: the tracks, plus the descriptors or the index (whichever paths
        built them first: the same figure for every path, whatever order they ran in)."""
        extra = {"map": self.descriptors_s, "map-ba": self.descriptors_s,
                 "mle-index": self.index.build_s if self.index is not None else 0.0}
        return self.tracks_s + extra.get(path, 0.0)


def ref_pairs(item: Item) -> list[tuple[int, int]]:
    """(0, 1), then (k, j) for every outer reference k with j the nearer of refs[0] / refs[1] (a loader may put an
    outer reference beyond either end). These are the pairs the ``tri4`` path matches too, where they coincide."""
    pairs = [NEAR_PAIR]
    near = [item.refs[0].pose.center, item.refs[1].pose.center]
    for k in range(2, len(item.refs)):
        c = item.refs[k].pose.center
        j = int(np.argmin([np.linalg.norm(c - n) for n in near]))
        pairs.append((k, j) if j == 0 else (j, k))
    return pairs


def ref_model(item: Item, prov, with_descriptors: bool, with_index: bool = False) -> RefModel:
    """The item's reference tracks (+ the tracks' descriptors, + the references' feature index), each built once
    per reference set and matcher (memoised on the provider)."""
    memo = prov.__dict__.setdefault("_ref_models", {})
    key = tuple(r.name for r in item.refs)
    model = memo.get(key)
    if model is None:
        start = time.perf_counter()
        views = [(r.camera, r.pose) for r in item.refs]
        pairs = [(a, b, prov.get(item.refs[a].name, item.refs[b].name)) for a, b in ref_pairs(item)]
        model = RefModel(build_tracks(pairs, views, TRACK_MAX_ERROR_PX, 0.0), time.perf_counter() - start)
        memo[key] = model
    need_descriptors = with_descriptors and model.descriptors is None and prov.feature_based
    need_index = with_index and model.index is None and prov.feature_based
    start = time.perf_counter()  # the descriptors' time includes reading the features, as it always did
    if need_descriptors or need_index:
        feats = prov.store.get_many([r.name for r in item.refs])
    if need_descriptors:
        model.desc_ids, model.descriptors = track_descriptors(
            model.tracks, {v: feats[r.name].descriptors for v, r in enumerate(item.refs)})
        if len(model.desc_ids):
            size = feats[item.refs[0].name].image_size
            model.track_index = FeatureIndex([Features(np.zeros((len(model.desc_ids), 2)), model.descriptors,
                                                       np.ones(len(model.desc_ids)), size)])
        model.descriptors_s = time.perf_counter() - start
    if need_index:
        model.index = FeatureIndex([feats[r.name] for r in item.refs])
    return model


def _query_only_tracks(qm: list[tuple[int, object]], linked: set, in_track: dict, n_refs: int, views: list,
                       max_error_px: float) -> tuple[np.ndarray, Observations]:
    """Query keypoints matched to references but to no track: one track per query feature (the query plus every
    reference keypoint it matched that is in no reference track: a pixel already in a track must not enter the
    likelihood twice, e.g. through a query feature that lost its track to a better-voted one), triangulated with
    the PnP pose by the product's :func:`solvers.tracks.query_only_tracks`. ``in_track``: (reference view, feature
    key) -> track. Returns points (K, 3) and their observations (point ids 0..K-1)."""
    groups: dict = {}
    for v, m in qm:
        for qk, rk, pq, pr in zip(feature_keys(m, 0), feature_keys(m, 1), m.keypoints0, m.keypoints1):
            if qk not in linked and (v, rk) not in in_track:
                groups.setdefault(qk, [(n_refs, pq)]).append((v, pr))
    return query_only_tracks(list(groups.values()), views, max_error_px)


def joint_refine(item: Item, model: RefModel, q_px: np.ndarray, q_track: np.ndarray, q_keys: list, pose0: Pose,
                 inliers: np.ndarray, qm: list, scale_px: float) -> Pose:
    """The ML query pose: PnP inliers' tracks (all their reference observations + the query's) plus the
    query-only tracks, refined jointly with the query pose under a soft-L1 loss of scale ``scale_px``
    (the product's :func:`solvers.tracks.refine_query_pose`, which stage 2 uses too)."""
    tm, n = model.tracks, len(item.refs)
    views = [(r.camera, r.pose) for r in item.refs] + [(item.query.camera, pose0)]
    inliers = np.flatnonzero(inliers)
    inliers = inliers[np.unique(q_track[inliers], return_index=True)[1]]  # a track observed once by the query
    t_in = q_track[inliers]
    local = np.full(len(tm.valid), -1)
    local[t_in] = np.arange(len(t_in))
    sel = tm.kept & (local[tm.obs.point] >= 0)
    X_new, obs_new = _query_only_tracks(qm, set(q_keys), tm.feature_track, n, views, scale_px) if qm else \
        (np.zeros((0, 3)), Observations([], [], np.zeros((0, 2))))
    track_obs = Observations(local[tm.obs.point[sel]], tm.obs.view[sel], tm.obs.pixels[sel])
    return refine_query_pose(tm.points[t_in], track_obs, q_px[inliers], views, n, X_new, obs_new, scale_px=scale_px)


def _ratio(prov) -> float | None:
    """The matcher's own ratio-test threshold, which the index searches apply too."""
    return getattr(prov.matcher.config, "ratio", 0.8)


def solve_mle(item: Item, prov, solver: str, threshold: float | None) -> tuple[Pose | None, str, int]:
    """``mle`` online part -> (pose or None, failure reason, correspondences)."""
    model = ref_model(item, prov, with_descriptors=False)
    qm = [(v, prov.get(item.query.name, r.name)) for v, r in enumerate(item.refs)]
    return _solve_linked(item, model, qm, solver, threshold)


def solve_mle_index(item: Item, prov, query, solver: str,
                    threshold: float | None) -> tuple[Pose | None, str, int, float]:
    """``mle-index`` online part (``query``: the query's Features) -> (pose or None, failure reason,
    correspondences, seconds of the one search)."""
    model = ref_model(item, prov, with_descriptors=False, with_index=True)
    if model.index is None:
        return None, f"{prov.spec.label} has no separable features to index", 0, 0.0
    per_ref, search_s = model.index.match(query, ratio=_ratio(prov))
    qm = [(v, m) for v, m in enumerate(per_ref)]
    return (*_solve_linked(item, model, qm, solver, threshold), search_s)


def _solve_linked(item: Item, model: RefModel, qm: list, solver: str,
                  threshold: float | None) -> tuple[Pose | None, str, int]:
    """The query's matches to the references ``qm`` [(reference view, matches)] -> tracks, PnP, joint
    refinement -> (pose or None, failure reason, correspondences)."""
    q_px, q_track, q_keys = link_query(model.tracks, qm)
    thr = 1.0 if threshold is None else threshold
    res = estimate_absolute_pose(q_px, model.tracks.points[q_track], item.query.camera, solver, seed=0,
                                 max_error_px=thr)
    if not res.success:
        return None, res.reason, len(q_px)
    return joint_refine(item, model, q_px, q_track, q_keys, res.pose, res.inliers, qm, thr), "", len(q_px)


def match_to_map(q, prov, model: RefModel) -> tuple[np.ndarray, np.ndarray, float]:
    """2D-3D matching of the query's features ``q`` against the tracks' descriptors, one search in their offline
    index (the matcher's ratio test, one-to-one; as ``mle-index`` searches the references' features) -> query
    pixels (K, 2), track ids (K,), seconds."""
    if model.track_index is None:
        return np.zeros((0, 2)), np.zeros(0, int), 0.0
    (m,), seconds = model.track_index.match(q, ratio=_ratio(prov))
    return m.keypoints0, model.desc_ids[m.indices[:, 1]], seconds


def solve_map(item: Item, prov, query, solver: str, threshold: float | None,
              refine: bool = False) -> tuple[Pose | None, str, int, float]:
    """``map`` (``refine``: ``map-ba``) online part (``query``: the query's Features) -> (pose or None, reason,
    correspondences, 2D-3D match seconds). ``map-ba`` adds the joint refinement of the inliers' tracks and the
    query pose (no query-only tracks: this path has no query-reference matches)."""
    model = ref_model(item, prov, with_descriptors=True)
    q_px, q_track, match_s = match_to_map(query, prov, model)
    opts = {"seed": 0} if threshold is None else {"seed": 0, "max_error_px": threshold}
    res = estimate_absolute_pose(q_px, model.tracks.points[q_track].reshape(-1, 3), item.query.camera, solver,
                                 **opts)
    if not res.success:
        return None, res.reason, len(q_px), match_s
    if not refine:
        return res.pose, "", len(q_px), match_s
    scale = opts.get("max_error_px", 1.0)
    pose = joint_refine(item, model, q_px, q_track, [], res.pose, res.inliers, [], scale)
    return pose, "", len(q_px), match_s
