"""Metrics of the relative pose benchmark, as the field computes them (glue-factory / SuperGlue style).

A failed estimate counts as an infinite error everywhere: it lowers recall (Top-K, AUC) and can make a median or
percentile infinite (reported as ``None`` / ``inf``), but is never dropped.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from solvers import Pose, rotation_error_deg, translation_direction_error_deg

AUC_THRESHOLDS_DEG = (5.0, 10.0, 20.0)
TOP_K_M = (0.25, 1.0, 5.0)


def pose_auc(errors: np.ndarray, thresholds: tuple[float, ...] = AUC_THRESHOLDS_DEG) -> list[float]:
    """Area under the recall-vs-error curve up to each threshold, normalised to [0, 1] (glue-factory's
    ``cal_error_auc``): errors (N,) sorted, recall i/N at the i-th error, the curve from (0, 0) linear between
    those points (trapezoid) and flat from the last error below the threshold to the threshold. ``inf``/NaN errors
    (failures) never count as recalled. An empty list gives 0."""
    e = np.asarray(errors, dtype=float).reshape(-1)
    e = np.where(np.isnan(e), np.inf, e)
    if len(e) == 0:
        return [0.0 for _ in thresholds]
    e = np.sort(e)
    recall = np.arange(1, len(e) + 1) / len(e)
    e, recall = np.r_[0.0, e], np.r_[0.0, recall]
    out = []
    for t in thresholds:
        last = int(np.searchsorted(e, t))
        r = np.r_[recall[:last], recall[last - 1]]
        x = np.r_[e[:last], t]
        out.append(float(np.trapezoid(r, x) / t))
    return out


def top_k(errors: np.ndarray, thresholds: tuple[float, ...] = TOP_K_M) -> list[float]:
    """Fraction of errors (N,) at or below each threshold (failures = inf never are). Empty -> 0."""
    e = np.asarray(errors, dtype=float).reshape(-1)
    if len(e) == 0:
        return [0.0 for _ in thresholds]
    return [float(np.mean(e <= t)) for t in thresholds]


def robust_quantile(errors: np.ndarray, q: float) -> float:
    """The q-quantile (0..1) of errors (N,) with failures as inf: inf when they reach it, NaN when empty.

    Uses the 'lower'/'higher' neighbours' linear interpolation, but returns inf where either neighbour is inf
    (numpy would give NaN for inf - inf)."""
    e = np.sort(np.where(np.isnan(np.asarray(errors, float)), np.inf, np.asarray(errors, float)).reshape(-1))
    if len(e) == 0:
        return math.nan
    pos = q * (len(e) - 1)
    lo, hi = int(math.floor(pos)), int(math.ceil(pos))
    if not (np.isfinite(e[lo]) and np.isfinite(e[hi])):
        return math.inf
    return float(e[lo] + (pos - lo) * (e[hi] - e[lo]))


@dataclass(frozen=True)
class PoseErrors:
    """Errors of one estimate: centre distance (m, inf if failed or not estimated), rotation (deg), translation
    direction of the pose relative to the first reference (deg), and max(rotation, direction) for the AUC."""

    position_m: float
    rotation_deg: float
    direction_deg: float

    @property
    def auc_error_deg(self) -> float:
        return max(self.rotation_deg, self.direction_deg)


FAILED = PoseErrors(math.inf, math.inf, math.inf)


def relative_pose_errors(est_rel: Pose, true_rel: Pose) -> tuple[float, float]:
    """(rotation error, translation-direction error) in degrees of an estimated cam_q_from_cam_ref against truth.
    A zero true translation (same centre) gives direction error 0 only if the estimate's is zero too, else 180."""
    rot = rotation_error_deg(est_rel.R, true_rel.R)
    d = translation_direction_error_deg(est_rel.t, true_rel.t)
    if math.isnan(d):
        d = 0.0 if np.linalg.norm(est_rel.t) == np.linalg.norm(true_rel.t) == 0 else 180.0
    return rot, d


def reference_offset_m(ref_offsets: np.ndarray) -> float:
    """How far an item's reference metadata is off as a whole: the norm of the mean of its references' horizontal
    centre offsets (stored minus true), ref_offsets (R, 2 or 3), metres. A method that takes the metadata as truth
    inherits this shift: with the synthetic city's correlated GNSS error (60 m along a drive) the references near a
    query are off together, so pooling more of them does not average it away."""
    d = np.asarray(ref_offsets, dtype=float)
    if d.ndim != 2 or d.shape[0] == 0 or d.shape[1] < 2:
        raise ValueError(f"reference offsets must be (R >= 1, 2 or 3), got shape {d.shape}")
    return float(np.linalg.norm(d[:, :2].mean(axis=0)))


def summarise(errors: list[PoseErrors], has_position: bool = True) -> dict[str, float | None]:
    """Per-row metrics of a list of item errors (failures included as FAILED).

    Returns n, success_rate, median / p90 position error (m), Top-0.25m/1m/5m (fractions), median rotation error
    (deg), auc5/10/20 (percent). Position metrics are None when the path estimates no position (pairs)."""
    pos = np.array([e.position_m for e in errors], float)
    rot = np.array([e.rotation_deg for e in errors], float)
    auc = np.array([e.auc_error_deg for e in errors], float)
    out: dict[str, float | None] = {"n": len(errors), "success_rate": float(np.mean(np.isfinite(rot))) if errors
                                    else math.nan}
    if has_position:
        t = top_k(pos)
        out.update(median_pos_err_m=robust_quantile(pos, 0.5), p90_pos_err_m=robust_quantile(pos, 0.9),
                   top_025m=t[0], top_1m=t[1], top_5m=t[2])
    else:
        out.update(median_pos_err_m=None, p90_pos_err_m=None, top_025m=None, top_1m=None, top_5m=None)
    out["median_rot_err_deg"] = robust_quantile(rot, 0.5)
    a = pose_auc(auc)
    out.update(auc5=100.0 * a[0], auc10=100.0 * a[1], auc20=100.0 * a[2])
    return out
