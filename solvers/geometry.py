"""The geometry kernel: the small pieces that stage 2, the precompute and the benchmarks all need, written once.

* angles: :func:`wrap_deg`, :func:`angle_diff_deg` (bearings in degrees);
* the level camera: :func:`camera_rotation` (world x east, y north, z up -> camera x right, y down, z forward, for a
  bearing clockwise from north, a pitch and a roll) and its inverse :func:`yaw_pitch_roll_deg`;
* rotation averaging: :func:`rotation_mean` (the chordal L2 mean, by one SVD);
* positioning from bearings: :func:`intersect_rays` (the least-squares meeting point of rays, damped towards a prior
  point with a weight the caller states, in 3-D or in the horizontal plane only);
* two-view structure: :func:`triangulate_pair` (the valid points of a pair's matches under explicit filters) and
  :func:`lift_matches` (a query's matches to views -> the 3-D points those views' features carry; first match
  wins) and :func:`link_by_votes` (the same onto a multi-view structure, where the views' matches vote).

Knows nothing of images, cities or data sets: only arrays, :class:`~solvers.camera.Camera` and
:class:`~solvers.pose.Pose`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Hashable, Iterable, Sequence

import numpy as np

from solvers.camera import Camera
from solvers.errors import SolverInputError
from solvers.pose import Pose
from solvers.triangulation import triangulate


# ---------------------------------------------------------------------------------------------------- angles
def wrap_deg(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles (any shape) to [-180, 180) degrees."""
    return (np.asarray(angle) + 180.0) % 360.0 - 180.0


def angle_diff_deg(a: np.ndarray | float, b: np.ndarray | float) -> np.ndarray | float:
    """Absolute smallest difference between two bearings (broadcast shapes), degrees in [0, 180]."""
    return np.abs(wrap_deg(np.asarray(a) - np.asarray(b)))


# ---------------------------------------------------------------------------------------------------- level camera
def camera_rotation(yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """World (east-north-up) -> camera (x right, y down, z forward) rotation (3, 3) for a camera looking along
    bearing ``yaw_deg`` (clockwise from north), tilted up by ``pitch_deg`` and rolled clockwise by ``roll_deg``.
    With pitch and roll 0 it is the level camera facing that bearing."""
    y, p, r = np.radians([yaw_deg, pitch_deg, roll_deg])
    forward = np.array([np.sin(y) * np.cos(p), np.cos(y) * np.cos(p), np.sin(p)])
    right = np.array([np.cos(y), -np.sin(y), 0.0])
    up = np.cross(right, forward)
    # Roll turns right/up about the viewing axis.
    right_r = np.cos(r) * right - np.sin(r) * up
    up_r = np.sin(r) * right + np.cos(r) * up
    return np.stack([right_r, -up_r, forward])


def yaw_pitch_roll_deg(R: np.ndarray) -> tuple[float, float, float]:
    """The inverse of :func:`camera_rotation`: (yaw, pitch, roll) in degrees of a world (east-north-up) -> camera
    rotation (3, 3). Yaw in [0, 360); at pitch +-90 deg yaw is ill-defined and taken from the camera's up axis."""
    R = np.asarray(R, dtype=float)
    right, down, forward = R[0], R[1], R[2]
    pitch = float(np.degrees(np.arcsin(np.clip(forward[2], -1.0, 1.0))))
    if np.hypot(forward[0], forward[1]) > 1e-9:
        yaw = float(np.degrees(np.arctan2(forward[0], forward[1])) % 360.0)
    else:  # looking straight up or down: the bearing of the image's top edge stands in for the yaw
        up = -down * np.sign(forward[2])
        yaw = float(np.degrees(np.arctan2(up[0], up[1])) % 360.0)
    level = camera_rotation(yaw, pitch, 0.0)
    # roll: camera_rotation turns the level right axis r0 to cos(roll) r0 + sin(roll) (-up0), and level[1] = -up0
    roll = float(np.degrees(np.arctan2(np.dot(right, level[1]), np.dot(right, level[0]))))
    return yaw, pitch, roll


# ---------------------------------------------------------------------------------------------------- rotations
def rotation_mean(rotations: Sequence[np.ndarray] | np.ndarray) -> np.ndarray:
    """The chordal L2 mean (3, 3) of rotations (K, 3, 3): the rotation nearest, in the Frobenius norm, to their
    arithmetic mean (it minimises the summed squared chordal distances, as the quaternion eigenvector mean does),
    by one SVD; a reflection is turned back into SO(3) by flipping the smallest singular direction."""
    Rs = np.asarray(rotations, dtype=float)
    if Rs.ndim != 3 or Rs.shape[1:] != (3, 3) or len(Rs) == 0:
        raise SolverInputError(f"rotations must have shape (K, 3, 3) with K >= 1, got {Rs.shape}")
    u, _, vt = np.linalg.svd(Rs.mean(axis=0))
    if np.linalg.det(u @ vt) < 0:
        return u @ np.diag([1.0, 1.0, -1.0]) @ vt
    return u @ vt


# ---------------------------------------------------------------------------------------------------- positioning
def intersect_rays(centres: np.ndarray, directions: np.ndarray, prior: np.ndarray, damping: float,
                   horizontal: bool = False) -> np.ndarray:
    """The least-squares meeting point of rays, pulled towards ``prior`` with weight ``damping``.

    Minimises ``sum_k |(I - d_k d_k^T)(X - c_k)|^2 + damping |X - prior|^2`` over X, each direction normalised
    first. The pull keeps the problem solvable when the rays are (nearly) parallel -- two references on a straight
    road see the query along the road -- and decides the position along them then; how strong, and towards what,
    is the caller's documented choice. ``horizontal``: solve in the x-y plane only (directions projected onto it);
    z is then the prior's.

    Args:
        centres: (K, 3) ray origins; directions: (K, 3) ray directions (any length; a zero one pins X to its
            centre); prior: (3,) the point pulled towards; damping: its weight (>= 0, > 0 for parallel rays).

    Returns:
        (3,) the point.
    """
    c = np.asarray(centres, dtype=float).reshape(-1, 3)
    d = np.asarray(directions, dtype=float).reshape(-1, 3)
    p = np.asarray(prior, dtype=float).reshape(3)
    if len(c) != len(d):
        raise SolverInputError(f"centres and directions must have the same rows, got {len(c)} and {len(d)}")
    if not np.isfinite(damping) or damping < 0:
        raise SolverInputError(f"damping must be a finite number >= 0, got {damping!r}")
    dim = 2 if horizontal else 3
    A, b = damping * np.eye(dim), damping * p[:dim]
    for ck, dk in zip(c[:, :dim], d[:, :dim]):
        u = dk / max(float(np.linalg.norm(dk)), 1e-9)
        P = np.eye(dim) - np.outer(u, u)   # removes the component along the ray: the distance to it
        A = A + P
        b = b + P @ ck
    X = np.linalg.solve(A, b)
    return np.array([X[0], X[1], p[2]]) if horizontal else X


# ---------------------------------------------------------------------------------------------------- structure
def triangulate_pair(kpts0: np.ndarray, kpts1: np.ndarray, camera0: Camera, pose0: Pose, camera1: Camera,
                     pose1: Pose, *, max_reprojection_error_px: float, min_triangulation_angle_deg: float,
                     min_depth: float) -> tuple[np.ndarray, np.ndarray]:
    """The points of a pair's matches that pass the filters (:func:`solvers.triangulation.triangulate`; every
    filter stated by the caller, none defaulted).

    Args:
        kpts0, kpts1: (M, 2) matched pixels (OpenCV convention) in views 0 and 1, with their cameras and poses.

    Returns:
        points (K, 3) and the match rows (K,) they came from, in match order.
    """
    X, valid = triangulate(kpts0, kpts1, camera0, pose0, camera1, pose1,
                           max_reprojection_error_px=max_reprojection_error_px,
                           min_triangulation_angle_deg=min_triangulation_angle_deg, min_depth=min_depth)
    rows = np.flatnonzero(valid)
    return X[rows], rows


@dataclass(frozen=True)
class LiftSource:
    """One view's share of a lift: its matches with the query as feature keys (a keypoint index for sparse
    matchers, any hashable, e.g. a rounded pixel, for dense ones) -- ``query_keys`` (M,) and ``view_keys`` (M,),
    match j linking query feature ``query_keys[j]`` with view feature ``view_keys[j]`` -- and the view's features
    that carry a 3-D point: ``point_keys`` (P,) and ``points`` (P, 3)."""

    query_keys: Sequence[Hashable]
    view_keys: Sequence[Hashable]
    point_keys: Sequence[Hashable]
    points: np.ndarray


@dataclass(frozen=True)
class LiftedMatches:
    """The matches a lift kept: per kept match its source (N,), its row in that source's matches (N,), and its
    3-D point (N, 3)."""

    source: np.ndarray
    row: np.ndarray
    points: np.ndarray

    def select(self, per_source: Sequence[np.ndarray]) -> np.ndarray:
        """Each kept match's row of per-source arrays (M_s, ...) (e.g. the query pixels of every source's
        matches): (N, ...)."""
        if not len(self.row):
            tail = np.asarray(per_source[0]).shape[1:] if len(per_source) else ()
            return np.zeros((0, *tail))
        return np.stack([np.asarray(per_source[s])[r] for s, r in zip(self.source, self.row)])


def _key_list(keys: Sequence[Hashable]) -> list:
    """Plain Python keys (numpy integers -> int, so that they hash and compare as the dict keys do, fast)."""
    return keys.tolist() if isinstance(keys, np.ndarray) else list(keys)


def lift_matches(sources: Sequence[LiftSource]) -> LiftedMatches:
    """2D-3D correspondences of a query through views whose features carry 3-D points.

    Sources are read in order, each one's matches in order; a match is kept when its view feature carries a point
    (when ``point_keys`` repeats a key, its last point) and its query feature has no point yet: a query feature
    takes the point of its first lifted match, so the caller lists the most trusted source first.
    """
    src, rows, pts = [], [], []
    taken: set = set()
    for s, source in enumerate(sources):
        row_of = {k: r for r, k in enumerate(_key_list(source.point_keys))}
        points = np.asarray(source.points, dtype=float).reshape(-1, 3)
        for j, (qk, vk) in enumerate(zip(_key_list(source.query_keys), _key_list(source.view_keys))):
            r = row_of.get(vk)
            if r is not None and qk not in taken:
                taken.add(qk)
                src.append(s)
                rows.append(j)
                pts.append(points[r])
    return LiftedMatches(np.array(src, dtype=np.int64), np.array(rows, dtype=np.int64),
                         np.array(pts, dtype=float).reshape(-1, 3))


def link_by_votes(votes: Iterable[tuple[Hashable, int]]) -> tuple[list, np.ndarray]:
    """One-to-one links between query features and points from votes (the lift onto a multi-view structure,
    where a query feature matched in several views may name a different point through each).

    ``votes``: in order, one (query feature key, point id) per match whose view feature observes a point. Each query
    feature takes the point most of its votes name (ties: the pair voted first); then each point keeps, of the query
    features that took it, the one with most votes (ties: the query feature that voted first).

    Returns the linked query keys (K,) and their point ids (K,): the points in the order they were first taken,
    query features taking theirs in the order of their first votes (an order PnP's seeded sampling depends on).
    """
    count: dict[tuple[Hashable, int], int] = {}
    for key in votes:
        count[key] = count.get(key, 0) + 1
    best_q: dict[Hashable, tuple[int, int]] = {}
    for (q, t), n in count.items():
        if q not in best_q or n > best_q[q][1]:
            best_q[q] = (t, n)
    best_t: dict[int, tuple[Hashable, int]] = {}
    for q, (t, n) in best_q.items():
        if t not in best_t or n > best_t[t][1]:
            best_t[t] = (q, n)
    return [q for q, _ in best_t.values()], np.array(list(best_t.keys()), dtype=np.int64)
