"""Feature tracks across posed views and their maximum-likelihood 3D points: one consistent structure.

A track is a connected component of pairwise matches (a feature of one view matched to a feature of another, and so
on). It becomes one 3D point triangulated from *all* its observations at once (:func:`solvers.bundle.triangulate_ml`),
so a point seen by four views is one point pinned by four rays, not four pair-wise copies that disagree where the
poses do. A track holding two different features of one view is inconsistent and dropped.

Features are named by keys: any hashable per view (a keypoint index for sparse matchers, a rounded pixel for dense
ones). Knows nothing of images or cities.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Hashable, Sequence

import numpy as np

from solvers.bundle import Observations, View, triangulate_ml


@dataclass(frozen=True)
class PairLinks:
    """Matches between view ``a`` and view ``b``: per match the feature key and pixel (OpenCV) on each side."""

    a: int
    b: int
    keys_a: Sequence[Hashable]
    keys_b: Sequence[Hashable]
    pixels_a: np.ndarray     # (M, 2)
    pixels_b: np.ndarray     # (M, 2)


class _UnionFind:
    def __init__(self) -> None:
        self.parent: dict = {}

    def find(self, a: tuple) -> tuple:
        self.parent.setdefault(a, a)
        while self.parent[a] != a:
            self.parent[a] = self.parent[self.parent[a]]  # path halving
            a = self.parent[a]
        return a

    def union(self, a: tuple, b: tuple) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[rb] = ra


@dataclass
class TrackMap:
    """Tracks and their points.

    ``obs`` (M observations, view = index into the views), ``obs_key`` (M,) the feature key of each observation,
    ``points`` (T, 3) NaN where invalid, ``valid`` (T,), ``kept`` (M,) the observations that support a valid point
    (within the reprojection limit), ``feature_track`` {(view, key): track} for valid tracks."""

    obs: Observations
    obs_key: list
    points: np.ndarray
    valid: np.ndarray
    kept: np.ndarray
    feature_track: dict

    @property
    def num_valid(self) -> int:
        return int(self.valid.sum())


def build_tracks(pairs: Sequence[PairLinks], views: list[View], max_error_px: float = 4.0,
                 min_angle_deg: float = 1.0) -> TrackMap:
    """Tracks from pairwise matches of posed ``views`` ((Camera, world-to-camera Pose) each) and their ML points."""
    uf = _UnionFind()
    pixel: dict = {}
    for p in pairs:
        for ka, kb, pa, pb in zip(p.keys_a, p.keys_b, p.pixels_a, p.pixels_b):
            uf.union((p.a, ka), (p.b, kb))
            pixel[(p.a, ka)], pixel[(p.b, kb)] = pa, pb
    members: dict = {}
    for node in pixel:
        members.setdefault(uf.find(node), []).append(node)
    feature_track, point, view, px, keys = {}, [], [], [], []
    n_tracks = 0
    for nodes in members.values():
        seen_views = [v for v, _ in nodes]
        if len(set(seen_views)) != len(seen_views):  # two features of one image in one track: inconsistent
            continue
        t = n_tracks
        n_tracks += 1
        for v, k in nodes:
            feature_track[(v, k)] = t
            point.append(t)
            view.append(v)
            px.append(pixel[(v, k)])
            keys.append(k)
    obs = Observations(np.array(point, int), np.array(view, int), np.array(px, float).reshape(-1, 2))
    X, valid, kept = triangulate_ml(obs, views, n_tracks, max_error_px, min_angle_deg)
    feature_track = {fk: t for fk, t in feature_track.items() if valid[t]}
    return TrackMap(obs, keys, X, valid, kept, feature_track)


__all__ = ["PairLinks", "TrackMap", "build_tracks"]


def query_only_tracks(groups: Sequence[Sequence[tuple[int, np.ndarray]]], views: list[View],
                      max_error_px: float) -> tuple[np.ndarray, Observations]:
    """New tracks seen by the query and references but in no existing track (e.g. the road beside a reference that
    its neighbour ahead has already passed: exactly the near points that fix a query's position along the road).
    ``groups``: per track its observations [(view index, pixel (2,))] (the query's included, its pose in ``views``
    being the current estimate). Triangulated from all observations; kept where every one is within
    ``max_error_px``. Returns points (K, 3) and their observations (point ids 0..K-1)."""
    from solvers.bundle import project_observations, triangulate_tracks

    groups = [g for g in groups if len(g) >= 2]
    if not groups:
        return np.zeros((0, 3)), Observations([], [], np.zeros((0, 2)))
    obs = Observations([i for i, g in enumerate(groups) for _ in g], [v for g in groups for v, _ in g],
                       np.array([p for g in groups for _, p in g], float))
    X = triangulate_tracks(obs, views, len(groups))
    ok = np.all(np.isfinite(X), axis=1)
    err = np.linalg.norm(project_observations(np.where(ok[:, None], X, 0.0), obs, views), axis=1)
    bad = np.zeros(len(groups), bool)
    np.logical_or.at(bad, obs.point, ~(err <= max_error_px))
    ok &= ~bad
    new_id = np.cumsum(ok) - 1
    keep = ok[obs.point]
    return X[ok], Observations(new_id[obs.point[keep]], obs.view[keep], obs.pixels[keep])


@dataclass(frozen=True)
class QueryRefinement:
    """What :func:`refine_query` gives: the query's refined ``pose`` (None when the refinement gave none), the
    refined ``points`` (T + K, 3): the T given points then the K query-only ones (NaN for a point driven to
    infinity), each one's pixel in the query ``query_pixels`` (T + K, 2) and its reprojection error there under the
    refined pose ``query_errors`` (T + K,; inf where it cannot be projected)."""

    pose: "Pose | None"
    points: np.ndarray
    query_pixels: np.ndarray
    query_errors: np.ndarray


def refine_query(points: np.ndarray, track_obs: Observations, query_px: np.ndarray, views: list[View],
                 query_view: int, extra_points: np.ndarray | None = None, extra_obs: Observations | None = None,
                 scale_px: float = 1.0) -> QueryRefinement:
    """The maximum-likelihood pose of the query (view ``query_view`` of ``views``, its pose the initial estimate)
    and the structure it stands on: the points (T, 3) it observes at ``query_px`` (T, 2) with every reference
    observation of them (``track_obs``: point ids 0..T-1, reference view indices), plus query-only tracks
    (``extra_points`` / ``extra_obs`` from :func:`query_only_tracks`, point ids 0..K-1, the query's observation
    among each one's), refined jointly with the query pose under a soft-L1 loss of scale ``scale_px``; reference
    poses fixed. A point poorly triangulated by the references (far ahead of a forward-moving camera) is then
    weighted by its rays, not taken as exact."""
    from solvers.bundle import refine_structure

    t = len(points)
    extra_points = np.zeros((0, 3)) if extra_points is None else extra_points
    extra_obs = extra_obs if extra_obs is not None else Observations([], [], np.zeros((0, 2)))
    query_px = np.asarray(query_px, float).reshape(-1, 2)
    obs = Observations(np.concatenate([track_obs.point, np.arange(t), extra_obs.point + t]),
                       np.concatenate([track_obs.view, np.full(t, query_view), extra_obs.view]),
                       np.concatenate([track_obs.pixels, query_px, extra_obs.pixels]))
    X, pose, errors = refine_structure(np.concatenate([points, extra_points]), obs, views, free_view=query_view,
                                       scale_px=scale_px)
    in_query = np.flatnonzero(obs.view == query_view)        # one per point: the query sees every one
    pixels = np.full((len(X), 2), np.nan)
    err = np.full(len(X), np.inf)
    pixels[obs.point[in_query]] = obs.pixels[in_query]
    err[obs.point[in_query]] = errors[in_query]
    return QueryRefinement(pose, X, pixels, err)


def refine_query_pose(points: np.ndarray, track_obs: Observations, query_px: np.ndarray, views: list[View],
                      query_view: int, extra_points: np.ndarray | None = None,
                      extra_obs: Observations | None = None, scale_px: float = 1.0) -> "Pose":
    """The query's refined pose alone (:func:`refine_query`)."""
    return refine_query(points, track_obs, query_px, views, query_view, extra_points, extra_obs, scale_px).pose


__all__ += ["query_only_tracks", "QueryRefinement", "refine_query", "refine_query_pose"]
