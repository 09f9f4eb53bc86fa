"""Relative evidence: relative poses (rotation, translation direction) between reference views.

* **Along each edge**: the consecutive pairs the precompute store already estimated (both directions of travel), see
  :class:`peng_geo.references.store.PairPrior`. Each edge's chain includes its two junction nodes, so every edge is
  linked to the junctions at its ends.
* **Across each junction**: where two edges leave a junction in opposite directions (a straight crossing), the
  secondary node before the junction and the one after it are matched facing along the crossing, both ways (the
  registries' matcher and ``solvers.estimate_relative_pose``, with the store's prior options). This links the drives
  of the two edges directly, not only through the junction node.

An observation (:class:`~peng_geo.references.observations.RelativeObservation`, the type the precompute's per-edge
adjustment uses too) says: the centre of view b, seen from view a, lies along ``direction`` (unit, camera a's frame),
and b's rotation is ``R`` times a's (``R_b = R R_a``); ``inliers`` weighs it.

Directions alone leave the spacing of the references along a straight road free (every pairwise direction of
collinear cameras is the same), and a satellite tile mid-block constrains a node only across the road. The metric
link along the road is a **scale ratio** per consecutive triplet (a, b, c) of an edge's chain: the points that view b
shares with both of its pairs were triangulated once from (a, b) and once from (b, c); a point's depth in b, divided
by the pair's baseline, is its depth in units of that baseline, so the ratio of the two unit depths is
``|C_c - C_b| / |C_b - C_a|`` whatever the baselines used to triangulate (:class:`ScaleObservation`). Chained along an
edge, the ratios carry the junctions' well-registered positions into the middle of the block.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from peng_geo.geo import angle_diff_deg
from peng_geo.references.observations import RelativeObservation, ScaleObservation
from peng_geo.references.store import DIRECTIONS, ReferenceStore
from peng_geo.references.views import View, closest_view
from solvers import estimate_relative_pose


def edge_observations(store: ReferenceStore, edge: int) -> list[RelativeObservation]:
    """The store's relative poses along ``edge`` (pairs whose RANSAC failed are left out)."""
    prior = store.edge_prior(edge)
    if prior is None:
        return []
    out = []
    for d in DIRECTIONS:
        for p in prior.pairs[d]:
            if p.relative is None:
                continue
            va, vb = store.view(p.view_a), store.view(p.view_b)
            out.append(RelativeObservation.from_pose(va, vb, p.relative, p.num_inliers, "edge"))
    return out


def edge_scale_observations(store: ReferenceStore, edge: int, min_points: int = 12,
                            sigma_floor: float = 0.003) -> list[ScaleObservation]:
    """The spacing ratios of every consecutive triplet along ``edge``, both directions of travel, from the store's
    triangulated points (see the module docstring). ``sigma``: 1.4826 MAD / sqrt(points) of the per-point log ratios,
    floored at ``sigma_floor`` (the points share one pair of poses, so they are not fully independent)."""
    prior = store.edge_prior(edge)
    if prior is None:
        return []
    out = []
    for d in DIRECTIONS:
        starting = {p.view_a: p for p in prior.pairs[d]}     # a photo chain's pairs need not be consecutive views
        for first in prior.pairs[d]:
            second = starting.get(first.view_b)
            if second is None:
                continue
            obs = _scale_ratio(store, prior.poses, first, second, min_points, sigma_floor)
            if obs is not None:
                out.append(obs)
    return out


def _scale_ratio(store: ReferenceStore, poses: dict, first, second, min_points: int,
                 sigma_floor: float) -> ScaleObservation | None:
    """One triplet's ratio from the points view b shares with its pairs ``first`` (a, b) and ``second`` (b, c)."""
    if first.view_b != second.view_a:
        return None
    _, i1, i2 = np.intersect1d(first.index_b, second.index_a, return_indices=True)
    if len(i1) < min_points:
        return None
    pa, pb, pc = poses[first.view_a], poses[first.view_b], poses[second.view_b]
    base_ab = float(np.linalg.norm(pb.center - pa.center))
    base_bc = float(np.linalg.norm(pc.center - pb.center))
    if min(base_ab, base_bc) < 1e-6:
        return None
    depth_ab = (first.points3D[i1] - pb.center) @ pb.R[2] / base_ab       # in units of |C_b - C_a|
    depth_bc = (second.points3D[i2] - pb.center) @ pb.R[2] / base_bc      # in units of |C_c - C_b|
    ok = (depth_ab > 0) & (depth_bc > 0)
    if ok.sum() < min_points:
        return None
    log_ratios = np.log(depth_ab[ok] / depth_bc[ok])
    centre = float(np.median(log_ratios))
    spread = 1.4826 * float(np.median(np.abs(log_ratios - centre))) / math.sqrt(int(ok.sum()))
    nodes = [store.view(name).node for name in (first.view_a, first.view_b, second.view_b)]
    return ScaleObservation(*nodes, centre, max(spread, sigma_floor), int(ok.sum()))


def crossing_pairs(store: ReferenceStore, junction: int, straight_tol_deg: float = 25.0) -> list[tuple[View, View]]:
    """View pairs across ``junction``: for each two edges leaving it in opposite directions, the node before and the
    node after it, both facing along the crossing (both ways: crops within ``PriorOptions.view_heading_tolerance_deg``
    of it, as along an edge)."""
    g = store.graph
    tolerance = store.config.priors.view_heading_tolerance_deg
    legs = []
    for e in g.edges_at(junction):
        if e.u == e.v:
            continue
        b = e.bearing_leaving(junction)
        if not math.isfinite(b):
            continue
        chain = [e.u, *e.secondary, e.v]
        near = chain[1] if e.u == junction else chain[-2]
        legs.append((b, near))
    pairs = []
    for i in range(len(legs)):
        for j in range(i + 1, len(legs)):
            (b1, n1), (b2, n2) = legs[i], legs[j]
            if float(angle_diff_deg(b1, b2 + 180.0)) > straight_tol_deg or n1 == n2:
                continue
            for before, after, heading in ((n1, n2, b2), (n2, n1, b1)):
                va = closest_view(store.views_of(before), heading, max_diff_deg=tolerance)
                vb = closest_view(store.views_of(after), heading, max_diff_deg=tolerance)
                if va is not None and vb is not None:
                    pairs.append((va, vb))
    return pairs


def junction_observations(store: ReferenceStore, matcher: Any, junction: int) -> list[RelativeObservation]:
    """Match and solve the crossing pairs of one junction (see :func:`crossing_pairs`)."""
    opts = store.config.priors
    out = []
    for va, vb in crossing_pairs(store, junction):
        m = matcher.match_features(store.features(va), store.features(vb))
        rel = estimate_relative_pose(m.keypoints0, m.keypoints1, va.camera, vb.camera, method=opts.relative_method,
                                     max_error_px=opts.max_error_px, max_iterations=opts.max_iterations,
                                     min_inliers=opts.min_inliers, seed=0)
        if rel.success:
            out.append(RelativeObservation.from_pose(va, vb, rel.pose, int(rel.inliers.sum()), "junction"))
    return out
