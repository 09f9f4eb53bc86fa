"""Stage 2 for a frame whose pose is already predicted: the previous fixed frame's 2D-3D inliers followed into it.

A tracked frame (:mod:`peng_geo.sequential`) a metre or two after a fixed one needs no search: its pose is predicted
to centimetres and a degree, and the points that fixed the previous frame are mostly still in view. Extracting SIFT
features alone costs what the rest of stage 2 does (0.10 s of 0.28 s per KITTI frame, measured), while following a
few hundred points by optical flow costs milliseconds. So:

1. every correspondence the previous fix stood on (its pixel and its metric point: the PnP inliers' cloud points
   and, on photo edges, the joint refinement's refined points, the near road included) is projected with the
   predicted pose: where the flow starts;
2. pyramidal Lucas-Kanade flow (OpenCV) moves it from the previous frame's image, rescaled by the point's predicted
   scale change, into this one's (both locally contrast-normalised, :func:`flow_image`: the flow assumes constant
   brightness, a camera's exposure does not keep it), and back again: a point whose round trip misses its start by
   more than ``follow_max_fb_px`` (occluded, out of view, slid along an edge) is dropped;
3. PnP (the configured solver, RANSAC at ``follow_max_error_px``, 1 px: a flow point a pixel or two off is wrong,
   not noisy) on the followed pixels and their points, the same sanity gates as stage 2 (height, distance from the
   edge), and the same uncertainty (:func:`peng_geo.localise.uncertainty.fix_uncertainty`) plus the covariance of
   the full fix whose points are followed (their errors ride along with every followed pixel), counted as a part
   the fix shares with every other fix following the same points (``reference_covariance_en``).

The points keep their cloud coordinates, the references' adjusted metric points (not a visual odometry's own
triangulation), so a followed pose does not drift in scale or position: its error is the flow's sub-pixel error
on top of the fix it follows. Points leave the view as the camera drives on; the caller goes back to full stage 2
(SIFT) when too few are left (``TrackerOptions.follow_min_fraction``), which picks up the next references' points.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from peng_geo.localisation import EdgeEstimate, Query
from peng_geo.localise.config import PipelineConfig
from peng_geo.localise.edge import gate_pose, rotation_score, solve_pnp_inliers
from peng_geo.localise.uncertainty import fix_uncertainty
from peng_geo.references.store import ReferenceStore
from solvers import Camera, Pose, camera_rotation, yaw_pitch_roll_deg


@dataclass(frozen=True)
class FollowedPoints:
    """What a fixed frame hands its successor to follow (:func:`follow_on_edge`).

    ``image`` (H, W) uint8: the frame's :func:`flow_image`; ``pixels`` (N, 2): the correspondences' pixels in it;
    ``points`` (N, 3): their points (local frame, metres); ``pose``: the frame's world-to-camera pose; ``edge``,
    ``direction`` and ``references``: the edge cloud the points belong to and the reference views they were matched
    through (their covariances are the fix's references' part); ``anchored``: how many points the last descriptor
    fix (full stage 2) had, which the following frames' counts are compared with; ``anchor_covariance_en`` (2, 2;
    m^2): that fix's own (pose solver's) horizontal covariance, which every fix following its points inherits and
    shares (see :func:`follow_on_edge`); ``anchor_id``: that fix's query id."""

    image: np.ndarray
    pixels: np.ndarray
    points: np.ndarray
    pose: Pose
    edge: int
    direction: str
    references: tuple[str, ...]
    anchored: int
    anchor_covariance_en: np.ndarray
    anchor_id: str = ""

    def __len__(self) -> int:
        return len(self.points)

    @classmethod
    def from_estimate(cls, estimate: EdgeEstimate, image: np.ndarray, query_id: str) -> "FollowedPoints":
        """The points of a full stage-2 estimate (its ``inliers``, which must be set) in its query's ``image`` (the
        query's :func:`flow_image`); ``query_id`` names the query (the anchor)."""
        own = np.zeros((2, 2))
        if estimate.covariance_en is not None:
            own = np.asarray(estimate.covariance_en, float)
            if estimate.reference_covariance_en is not None:
                own = own - np.asarray(estimate.reference_covariance_en, float)
        return cls(image, np.asarray(estimate.inliers.pixels, float), np.asarray(estimate.inliers.points, float),
                   estimate.pose, estimate.edge, estimate.direction, estimate.references, len(estimate.inliers), own,
                   query_id)


#: Scale (px) of the local normalisation of :func:`flow_image`, and the contrast floor (grey levels) that keeps a flat
#: patch's noise from being amplified.
FLOW_NORM_SIGMA_PX = 16.0
FLOW_NORM_FLOOR = 2.0


def flow_image(rgb: np.ndarray) -> np.ndarray:
    """The image (H, W) uint8 the flow follows points in: the grey image with its local mean removed and its local
    contrast divided out (Gaussian windows of :data:`FLOW_NORM_SIGMA_PX`), ``128 + 48 z`` clipped. Consecutive frames
    of a camera differ in exposure, white balance and gamma (the synthetic drives: 0.3 EV and 5 % gamma per frame),
    which raw-intensity Lucas-Kanade reads as motion or rejects; locally normalised, a gain and an offset cancel."""
    import cv2

    from matchers.base import rgb_to_grey

    g = rgb_to_grey(rgb).astype(np.float32) if rgb.ndim == 3 else rgb.astype(np.float32)
    d = g - cv2.GaussianBlur(g, (0, 0), FLOW_NORM_SIGMA_PX)
    sd = np.sqrt(cv2.GaussianBlur(d * d, (0, 0), FLOW_NORM_SIGMA_PX)) + FLOW_NORM_FLOOR
    return np.clip(128.0 + 48.0 * d / sd, 0, 255).astype(np.uint8)


def predicted_pose(previous: FollowedPoints, xy: np.ndarray, yaw_deg: float) -> Pose:
    """The pose a follow starts from: the horizontal position ``xy`` (2,) and yaw of a prediction (a tracker's dead
    reckoning), with the previous frame's height, pitch and roll (which odometry does not measure)."""
    _, pitch, roll = yaw_pitch_roll_deg(previous.pose.R)
    centre = np.array([float(xy[0]), float(xy[1]), float(previous.pose.center[2])])
    return Pose.from_center(camera_rotation(float(yaw_deg), pitch, roll), centre)


#: Scale step (and range) of the previous frame's templates: a point the camera drives towards grows in the image
#: (1.2 m towards a facade 12 m away: 11 %), and translation-only Lucas-Kanade on a template 11 % too small is biased
#: (0.17-0.26 px on the exact plane of tests/test_follow.py, against 0.035 px for a sideways move). Each point is
#: followed from the previous image rescaled by the power of this step nearest its predicted scale change (the ratio
#: of its depths under the previous and the predicted pose): at most 5 % of scale left to the flow.
SCALE_STEP = 1.05
SCALE_LEVELS = (-14, 14)      # 0.50x .. 1.98x


def follow_points(previous: FollowedPoints, image: np.ndarray, camera: Camera, predicted: Pose,
                  config: PipelineConfig) -> tuple[np.ndarray, np.ndarray]:
    """Steps 1-2 of the module docstring: (indices (M,) into ``previous.points`` of the points followed into
    ``image`` ((H, W) uint8: this frame's :func:`flow_image`), their pixels (M, 2) there)."""
    import cv2

    none = (np.zeros(0, int), np.zeros((0, 2)))
    if image.shape != previous.image.shape or not len(previous):
        return none
    start = camera.project(predicted.transform(previous.points))
    h, w = image.shape
    inside = np.all(np.isfinite(start), axis=1) & (start[:, 0] >= 0) & (start[:, 0] <= w - 1) & \
        (start[:, 1] >= 0) & (start[:, 1] <= h - 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = previous.pose.transform(previous.points)[:, 2] / predicted.transform(previous.points)[:, 2]
    inside &= np.isfinite(scale) & (scale > 0)
    idx = np.flatnonzero(inside)
    if not len(idx):
        return none
    level = np.clip(np.rint(np.log(scale[idx]) / math.log(SCALE_STEP)), *SCALE_LEVELS).astype(int)
    lk = dict(winSize=(config.follow_window_px, config.follow_window_px), maxLevel=config.follow_levels,
              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
    followed, pixels = [], []
    for lv in np.unique(level):
        rows = idx[level == lv]
        s = SCALE_STEP ** float(lv)
        template, target = previous.image, image
        if lv != 0:
            template = cv2.resize(previous.image, None, fx=s, fy=s,
                                  interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
            template, target = _same_size(template, image)
        # pixel centres at integers: x -> (x + 0.5) s - 0.5 in the rescaled image
        p0 = np.ascontiguousarray((previous.pixels[rows] + 0.5) * s - 0.5, np.float32).reshape(-1, 1, 2)
        guess = np.ascontiguousarray(start[rows], np.float32).reshape(-1, 1, 2)
        p1, ok1, _ = cv2.calcOpticalFlowPyrLK(template, target, p0, guess, flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
        back, ok2, _ = cv2.calcOpticalFlowPyrLK(target, template, p1, p0.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                                **lk)
        p1 = p1.reshape(-1, 2).astype(float)
        round_trip = np.linalg.norm(back.reshape(-1, 2) - p0.reshape(-1, 2), axis=1) / s    # in the previous's px
        keep = (ok1.ravel() == 1) & (ok2.ravel() == 1) & (round_trip <= config.follow_max_fb_px) & \
            (p1[:, 0] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= h - 1)
        followed.append(rows[keep])
        pixels.append(p1[keep])
    order = np.argsort(np.concatenate(followed), kind="stable")
    return np.concatenate(followed)[order], np.concatenate(pixels)[order]


def _same_size(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``a`` and ``b`` (grey images) padded on the right and bottom to a common size (the flow needs one; pixel
    coordinates are unchanged)."""
    import cv2

    h, w = max(a.shape[0], b.shape[0]), max(a.shape[1], b.shape[1])
    return tuple(cv2.copyMakeBorder(x, 0, h - x.shape[0], 0, w - x.shape[1], cv2.BORDER_REFLECT_101)
                 for x in (a, b))


def follow_on_edge(store: ReferenceStore, previous: FollowedPoints, image: np.ndarray, camera: Camera,
                   predicted: Pose, query: Query, config: PipelineConfig) -> tuple[EdgeEstimate, FollowedPoints | None]:
    """The module docstring's three steps: an estimate on ``previous.edge`` (``success`` False with its reason when
    too few points follow, the PnP fails or a gate rejects it; ``timings["stage2_s"]`` its cost) and, on success,
    what the next frame follows (this frame's inliers)."""
    t0 = time.perf_counter()
    edge, refs = previous.edge, previous.references
    idx, pixels = follow_points(previous, image, camera, predicted, config)
    points = previous.points[idx]
    pose, n_in, reason, inliers = solve_pnp_inliers(pixels, points, camera, config, config.follow_max_error_px)

    def result(estimate: EdgeEstimate) -> EdgeEstimate:
        estimate.timings["stage2_s"] = time.perf_counter() - t0
        return estimate

    if pose is None:
        return result(EdgeEstimate(edge, False, reason=f"{len(idx)} of {len(previous)} points followed from the "
                                   f"previous frame: {reason}", num_inliers=n_in, references=refs, timings={})), None
    prior = store.edge_prior(edge)
    used = [store.view(r) for r in refs]
    ref_height = float(np.mean([prior.poses[r].center[2] for r in refs]))
    gate = gate_pose(store, edge, pose, ref_height, config)
    if gate:
        return result(EdgeEstimate(edge, False, reason=gate, num_inliers=n_in, references=refs, timings={})), None
    u = fix_uncertainty(pose, pixels[inliers], points[inliers], camera, [prior.node_covariance[v.node] for v in used],
                        np.asarray([prior.poses[r].center[:2] for r in refs]))
    # A followed pixel is its point's pixel in the anchor frame moved by the flow: the anchor match's own error rides
    # along, the same for this frame as for the next, so it does not average down over the points as the PnP's
    # information matrix assumes (KITTI: followed fixes 0.1-0.2 cm "sigma" for 0.5-3 cm errors without it). The
    # anchor fix's covariance, which that error made, is added to this one's, as a part it shares with every fix
    # that follows the same anchor (like the references' part: a tracker must not average it away).
    covariance = u.covariance_en + previous.anchor_covariance_en
    shared = u.reference_covariance_en + previous.anchor_covariance_en
    rot_err, confidence = rotation_score(store, prior, previous.direction, pose, n_in, refs, query, config)
    estimate = EdgeEstimate(edge, True, pose=pose, num_inliers=int(n_in), rotation_error_deg=rot_err,
                            confidence=confidence, fused_confidence=confidence, references=refs, timings={},
                            covariance_en=covariance, yaw_sigma_deg=u.yaw_sigma_deg,
                            reference_covariance_en=shared)
    following = FollowedPoints(image, pixels[inliers], points[inliers], pose, edge, previous.direction, refs,
                               previous.anchored, previous.anchor_covariance_en, previous.anchor_id)
    return result(estimate), following


def follow_min_points(previous: FollowedPoints, fraction: float, config: PipelineConfig) -> int:
    """The fewest PnP inliers a follow of ``previous`` must keep to be used: ``fraction`` of the points the last
    descriptor fix had, and never fewer than ``config.min_inliers``."""
    return max(config.min_inliers, int(math.ceil(fraction * previous.anchored)))


__all__ = ["FollowedPoints", "flow_image", "predicted_pose", "follow_points", "follow_on_edge", "follow_min_points"]
