"""Feature tracks across posed references, their maximum-likelihood 3D points, and the query's links to them.

A track is a connected component of the reference-reference matches (a feature of one reference matched to a
feature of another, and so on); it becomes one 3D point triangulated from *all* its observations at once
(``solvers.bundle.triangulate_ml``), so a point seen by four references is not four separately triangulated,
naively pooled copies. A track holding two different features of one image is inconsistent and dropped.

The query joins tracks through its own matches (to the references: ``link_query``; or to the tracks' descriptors
directly: ``track_descriptors`` for 2D-3D matching).
"""
from __future__ import annotations

import numpy as np

from benchmarks.rpe.cache import PairMatches
from solvers import Camera, Pose, link_by_votes
from solvers.tracks import PairLinks, TrackMap
from solvers.tracks import build_tracks as solvers_build_tracks


def feature_keys(m: PairMatches, side: int) -> list:
    """Per match, the feature key of one side: its feature index, or its rounded pixel for dense matchers."""
    if m.indices is not None:
        return [int(k) for k in m.indices[:, side]]
    return [tuple(np.round(k, 1)) for k in (m.keypoints0 if side == 0 else m.keypoints1)]


def build_tracks(pairs: list[tuple[int, int, PairMatches]], views: list[tuple[Camera, Pose]],
                 max_error_px: float = 4.0, min_angle_deg: float = 1.0) -> TrackMap:
    """Tracks from reference pairs ``(view a, view b, matches a->b)`` and their ML points: the product's own
    :func:`solvers.tracks.build_tracks` on the benchmark's cached matches."""
    links = [PairLinks(a, b, feature_keys(m, 0), feature_keys(m, 1), m.keypoints0, m.keypoints1) for a, b, m in pairs]
    return solvers_build_tracks(links, views, max_error_px, min_angle_deg)


def link_query(tracks: TrackMap,
               query_matches: list[tuple[int, PairMatches]]) -> tuple[np.ndarray, np.ndarray, list]:
    """The query's keypoints that match a valid track through ``(reference view, query->reference matches)``: the
    product's vote (:func:`solvers.link_by_votes`, as stage 2 links a query to an edge's cloud). A query feature
    voted for by several references takes the track with most votes (ties: the first reference listed, the
    nearest); a track takes at most one query feature (the best voted; ties: the one that voted first). Returns
    query pixels (K, 2), track ids (K,) and the query features' keys (K,)."""
    votes, pixel = [], {}
    for v, m in query_matches:
        for qk, rk, pq in zip(feature_keys(m, 0), feature_keys(m, 1), m.keypoints0):
            t = tracks.feature_track.get((v, rk))
            if t is not None:
                votes.append((qk, t))
                pixel[qk] = pq
    q_keys, track_ids = link_by_votes(votes)
    return np.array([pixel[k] for k in q_keys], float).reshape(-1, 2), track_ids, q_keys


def track_descriptors(tracks: TrackMap, descriptors: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """One descriptor per valid track from its kept observations' descriptors (``descriptors[view]`` (F, D) of
    each reference): the L2-normalised mean for float descriptors, the bitwise majority for packed binary ones.
    Returns (track ids (T',), descriptors (T', D)). Needs feature-index keys (feature matchers)."""
    ids = np.flatnonzero(tracks.valid)
    if len(ids) == 0:
        return ids, np.zeros((0, next(iter(descriptors.values())).shape[1]), np.float32)
    rows = np.flatnonzero(tracks.kept)
    desc = np.stack([descriptors[int(tracks.obs.view[i])][int(tracks.obs_key[i])] for i in rows])
    owner = tracks.obs.point[rows]
    counts = np.bincount(owner, minlength=len(tracks.valid))[ids]
    if desc.dtype == np.uint8:  # packed bits: majority vote per bit
        bits = np.unpackbits(desc, axis=1).astype(np.float64)
        total = np.zeros((len(tracks.valid), bits.shape[1]))
        np.add.at(total, owner, bits)
        out = np.packbits((total[ids] / counts[:, None]) >= 0.5, axis=1)
        return ids, out.astype(np.uint8)
    total = np.zeros((len(tracks.valid), desc.shape[1]))
    np.add.at(total, owner, desc.astype(np.float64))
    mean = total[ids] / counts[:, None]
    norm = np.linalg.norm(desc, axis=1).mean()  # keep the descriptors' own scale (SIFT ~512, RootSIFT 1)
    mean *= norm / np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-12)
    return ids, mean.astype(np.float32)
