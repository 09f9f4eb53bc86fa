"""The tracker: a :class:`~peng_geo.sequential.filter.GraphParticleFilter` driven by a PEnG pipeline's vision.

Per frame (:meth:`Tracker.track`):

* **no track** (the first frame, or after the track was lost): the full pipeline (``localise_query``: stage 1 +
  stage 2). A fix initialises the filter (``tracking="fix"``); a failure is a failed frame (``tracking="lost"``).
* **tracking**: predict with the frame's odometry and compass. If the predicted horizontal 1-sigma has grown by at
  most ``localise_growth`` since the last fix, the frame is reported from the prediction alone (``"predicted"``,
  no vision). Otherwise, when the last fixed frame is at most ``follow_max_gap_m`` back, its PnP inliers are
  followed into this frame by optical flow (``PEnG.follow``: no feature extraction, no search; used when it keeps
  ``follow_min_fraction`` of the last full stage 2's points); else, or when the follow fails, stage 2 runs only on
  the edges holding most particle mass (``localise_on_edges``). An accepted fix inside the gate updates the filter
  (``"fix"``); a failed, unreadable or gated-out frame is *bridged* by the prediction (``"predicted"``, ``success``
  True, ``reason`` says why the image was not used).
* after ``max_rejections`` consecutive frames without an accepted fix, or when the predicted sigma exceeds
  ``lost_sigma_m``, the same frame is relocalised by the full pipeline; a fix re-initialises the filter (a
  relocalisation), a failure loses the track (``"lost"``) and the next frame starts from scratch.

**What fixes share.** A fix's covariance has two parts (:mod:`peng_geo.localise.uncertainty`): the pose solver's,
independent from frame to frame, and the references' (``reference_covariance_en``), which consecutive fixes on the
same references share: averaging ten fixes does not average their references' error away. So the filter fuses each
fix with its pose part only, tracking the fixes' own frame (the truth plus the references' error), and every frame
reports the filter's covariance *plus* the references' covariance of the last fix. Without that, a sequence on
metre-off references would claim centimetres. The references' error changes as the camera moves on, like a
Gauss-Markov process of ``reference_correlation_m``: the next fix stands on an error that has moved by
``2 var (1 - exp(-d / L))`` since the last fix ``d`` metres back, which widens that fix's innovation (how much the
filter trusts it against the prediction) but not the prediction of the truth: a predicted frame still carries the
last fix's reference error, which the reported covariance already holds once. (Adding it as process noise, as the
first version did, counted it twice on every predicted frame.) All of it again when a fix comes from another edge's
references.

The tracker uses only the pipeline's interface (``localise_query``, ``localise_on_edges``, ``follow``,
``followable``, ``config``, ``store.graph``, ``store.camera_height_m``, ``strict``), never imports
:mod:`peng_geo.pipeline` (which imports this package).
"""
from __future__ import annotations

import math
import time
import traceback
from typing import Any, Iterable, Iterator

import numpy as np

from peng_geo.errors import EXPECTED_ERRORS
from peng_geo.localisation import Localisation, Query, failed, semi_major_sigma
from peng_geo.localise.compass import CandidateEdge
from peng_geo.localise.follow import follow_min_points, predicted_pose
from peng_geo.sequential.dead_reckoning import DeadReckoning
from peng_geo.localise.uncertainty import chi2_2_quantile
from peng_geo.sequential.filter import Estimate, GraphParticleFilter, TrackerOptions
from peng_geo.sequential.frames import Frame


class Tracker:
    """Sequential localisation of frames with ``peng`` (a :class:`peng_geo.pipeline.PEnG`) and a particle filter on
    its graph. ``first_fix`` is ``(frame index, cumulative seconds)`` of the first fixed frame (None before one);
    :meth:`summary` the counts and timings of the frames tracked so far."""

    def __init__(self, peng: Any, options: TrackerOptions | None = None) -> None:
        self.peng = peng
        self.options = options or TrackerOptions()
        self.graph = peng.store.graph
        self.filter = GraphParticleFilter(self.graph, self.options)
        self.motion = DeadReckoning()
        self._gate = chi2_2_quantile(self.options.fix_gate_probability)   # squared Mahalanobis bound of a fix
        self.tracking = False
        self.misses = 0
        self.first_fix: tuple[int, float] | None = None
        self.counts = {"frames": 0, "fix": 0, "predicted": 0, "lost": 0, "relocalisations": 0, "followed": 0}
        self.frame_seconds: list[float] = []
        self._announced: set[str] = set()
        self._elapsed = 0.0
        self._bias: np.ndarray = np.zeros((2, 2))      # the references' covariance of the last accepted fix
        self._bias_edge: int | None = None
        self._fix_sigma = 0.0                          # the reported 1-sigma (m) of the last fixed frame
        self._since_vision_m = 0.0                     # metres driven since vision last ran
        self._since_fix_m = 0.0                        # metres driven since the last accepted fix
        self._points: Any = None                       # what the next frame may follow (FollowedPoints)
        self._points_m = 0.0                           # metres driven since those points' frame
        self._anchor: tuple[str, np.ndarray] | None = None   # (id, covariance) of the fix the last fix followed

    # ------------------------------------------------------------------ public
    def track(self, frames: Iterable[Frame | Query]) -> Iterator[Localisation]:
        """One :class:`Localisation` per frame, in order, as each is ready (a bare :class:`Query` is a frame without
        odometry). Never raises for a bad frame; a bug raises when ``peng.strict``, else it is a failed frame with
        its traceback (and the track is dropped)."""
        for index, frame in enumerate(frames):
            if isinstance(frame, Query):
                frame = Frame(frame)
            start = time.perf_counter()
            try:
                out = self._frame(index, frame)
            except EXPECTED_ERRORS as exc:
                self.tracking = False
                out = failed(frame.query.id, f"{type(exc).__name__}: {exc}", tracking="lost")
            except Exception as exc:
                if getattr(self.peng, "strict", False):
                    raise
                self.tracking = False
                out = failed(frame.query.id, f"internal error: {type(exc).__name__}: {exc}", tracking="lost",
                             error_traceback=traceback.format_exc())
            if "total_s" not in out.timings:
                out = _replace(out, timings={**out.timings, "total_s": time.perf_counter() - start})
            self.counts["frames"] += 1
            self.counts[out.tracking or "lost"] += 1
            self._elapsed += out.timings["total_s"]
            self.frame_seconds.append(out.timings["total_s"])
            if self.first_fix is None and out.tracking == "fix":
                self.first_fix = (index, self._elapsed)
            yield out

    def summary(self) -> dict:
        """Frames, fixes (of which ``followed``: by the previous fixed frame's points), predicted (bridged) and lost
        frames, relocalisations, the first fix (frame index and cumulative compute seconds until it) and the median
        compute seconds per frame."""
        return {"frames": self.counts["frames"], "fixes": self.counts["fix"], "predicted": self.counts["predicted"],
                "lost": self.counts["lost"], "relocalisations": self.counts["relocalisations"],
                "followed": self.counts["followed"],
                "first_fix_frame": None if self.first_fix is None else self.first_fix[0],
                "first_fix_s": None if self.first_fix is None else self.first_fix[1],
                "median_frame_s": float(np.median(self.frame_seconds)) if self.frame_seconds else None}

    # ------------------------------------------------------------------ one frame
    def _frame(self, index: int, frame: Frame) -> Localisation:
        query = frame.query
        if not self.tracking:        # the first frame, or the track was lost: from scratch
            again = self.first_fix is not None
            return self._relocalise(query, [], relocalisation=again, why="the track was lost" if again else "")
        o = self.options
        notes: list[str] = []
        t = time.perf_counter()
        self._predict(frame, notes)
        est = self.filter.estimate()
        filter_s = time.perf_counter() - t
        sigma = semi_major_sigma(self.motion.cov_xy + self._bias)
        if sigma > o.lost_sigma_m:
            return self._relocalise(query, notes, relocalisation=True, filter_s=filter_s,
                                    why=f"predicted sigma {sigma:.1f} m > lost_sigma_m {o.lost_sigma_m:g}")
        overdue = o.localise_every_m > 0 and self._since_vision_m >= o.localise_every_m
        if o.localise_growth > 0 and sigma <= (1.0 + o.localise_growth) * self._fix_sigma and not overdue:
            return self._output(query, est, "predicted", notes, timings={"filter_s": filter_s},
                                reason=f"predicted sigma {sigma:.3f} m within (1 + localise_growth {o.localise_growth:g})"
                                       f" x the last fix's {self._fix_sigma:.3f} m: no vision needed")
        edges = [CandidateEdge(k, m, m) for k, m in list(est.edge_mass.items())[:o.max_edges] if m >= o.near_mass]
        if not edges:
            edges = [CandidateEdge(est.edge, est.edge_mass.get(est.edge, 1.0), est.edge_mass.get(est.edge, 1.0))]
        fix, following, follow_s = self._follow(query)
        if fix is None:
            # a prediction within near_hint_sigma_m names the references to use; a vaguer one leaves it to appearance
            near = self.motion.xy if semi_major_sigma(self.motion.cov_xy) <= o.near_hint_sigma_m else None
            fix = self.peng.localise_on_edges(query, edges, near_xy=near)
        self._since_vision_m = 0.0
        timings = _vision_timings(fix, filter_s)
        if follow_s and following is None:       # a follow was tried first and not used: its time counts too
            timings["follow_s"] = follow_s
            timings["total_s"] += follow_s
        if fix.success and fix.position is not None:
            t = time.perf_counter()
            cov = self._fix_cov(fix, notes)
            xy = np.asarray(fix.position[:2], float)
            if fix.edge != self._bias_edge and self._bias_edge is not None:
                # another edge's references: their error is not the last fix's (both variances, independent)
                jump = math.sqrt(0.5 * float(np.trace(self._bias + _reference_cov(fix))))
                self.filter.diffuse(jump)
                self.motion.P[:2, :2] += np.eye(2) * jump ** 2
            elif self._anchor is not None and (following is None or following.anchor_id != self._anchor[0]):
                # leaving the fixes that followed one anchor: the track carries that anchor's error, this fix does not
                part = self._anchor[1]
                self.filter.diffuse(math.sqrt(0.5 * max(float(np.trace(part)), 0.0)))
                self.motion.P[:2, :2] += part
            self._anchor = None
            fused_cov = self.filter.fix_covariance(cov) + self._drift_cov(notes)
            m2 = self.motion.mahalanobis2(xy, fused_cov)
            timings["filter_s"] += time.perf_counter() - t
            if m2 <= self._gate:
                t = time.perf_counter()
                self.motion.update(xy, fused_cov, fix.yaw_deg, fix.yaw_sigma_deg)
                if not self.filter.update_fix(xy, cov, fix.yaw_deg, fix.yaw_sigma_deg).accepted:
                    # the dead reckoning agrees with the fix, the particles (centreline + offset) did not follow
                    # the car's path closely enough: start them again at the fix
                    self.filter.initialise(xy, cov, fix.yaw_deg if math.isfinite(fix.yaw_deg) else query.heading_deg,
                                           fix.yaw_sigma_deg if math.isfinite(fix.yaw_sigma_deg)
                                           else query.heading_sigma_deg)
                timings["filter_s"] += time.perf_counter() - t
                timings["total_s"] = timings.get("total_s", 0.0) + time.perf_counter() - t
                self.misses = 0
                self._since_fix_m = 0.0
                self._bias, self._bias_edge = _reference_cov(fix), fix.edge
                self._set_points(following if following is not None else self.peng.followable(query, fix))
                reason = ""
                if following is not None:
                    self._anchor = (following.anchor_id, np.asarray(following.anchor_covariance_en, float))
                    self.counts["followed"] += 1
                    reason = (f"followed {len(following)} points of the previous fixed frame (of "
                              f"{following.anchored} at the last full stage 2)")
                return self._output(query, self.filter.estimate(), "fix", notes, timings=timings, fix=fix,
                                    reason=reason)
            self._set_points(None)          # a rejected fix: its points may be the wrong edge's
            why = (f"fix rejected by the gate: squared Mahalanobis distance {m2:.1f} to the prediction > "
                   f"{self._gate:.1f} (edge {fix.edge}: most likely the wrong edge)")
        else:
            why = f"image: {fix.reason}"
        self.misses += 1
        if self.misses >= o.max_rejections:
            return self._relocalise(query, notes, relocalisation=True, filter_s=timings["filter_s"],
                                    why=f"{self.misses} frames without an accepted fix (last: {why})",
                                    spent=timings, bridge=est)
        return self._output(query, est, "predicted", notes, timings=timings, fix=fix,
                            reason=f"{why}; bridged by the prediction")

    def _follow(self, query: Query) -> tuple[Localisation | None, Any, float]:
        """The last fixed frame's points followed into ``query`` (``PEnG.follow``) when they are at most
        ``follow_max_gap_m`` back: (the fix, what the next frame follows, seconds spent) when the follow keeps
        enough points (``follow_min_fraction``), else (None, None, seconds spent: 0 when not tried)."""
        o, previous = self.options, self._points
        if previous is None or o.follow_max_gap_m <= 0 or self._points_m > o.follow_max_gap_m:
            return None, None, 0.0
        fix, following = self.peng.follow(query, previous,
                                          predicted_pose(previous, self.motion.xy, self.motion.yaw_deg))
        spent = float(fix.timings.get("total_s", 0.0))
        if fix.success and following is not None and \
                len(following) >= follow_min_points(previous, o.follow_min_fraction, self.peng.config) and \
                self._within_gate(fix):
            return fix, following, spent
        return None, None, spent

    def _within_gate(self, fix: Localisation) -> bool:
        """Whether ``fix`` passes the gate of the prediction (checked before a followed fix is used: one outside it
        is a flow gone wrong, and full stage 2 gets the frame instead of the prediction)."""
        if fix.covariance_en is None:
            return True
        own = self._fix_cov(fix, [])
        m2 = self.motion.mahalanobis2(np.asarray(fix.position[:2], float),
                                      self.filter.fix_covariance(own) + self._drift_cov([]))
        return m2 <= self._gate

    def _set_points(self, points: Any) -> None:
        """What the next frame may follow (a :class:`peng_geo.localise.follow.FollowedPoints`, or None)."""
        self._points, self._points_m = points, 0.0

    def _predict(self, frame: Frame, notes: list[str]) -> None:
        o, q, odo = self.options, frame.query, frame.odometry
        compass = q.heading_deg
        if odo is None:
            self._announce(notes, f"odometry: none for a tracked frame; zero motion with a {o.no_odometry_sigma_m:g} "
                                  "m sigma (TrackerOptions.no_odometry_sigma_m; give an odometry CSV)")
            self.filter.predict(0.0, None, motion_sigma_m=o.no_odometry_sigma_m, compass_deg=compass,
                                compass_sigma_deg=q.heading_sigma_deg)
            self.motion.predict(0.0, 0.0, o.no_odometry_sigma_m, 180.0)
            self._compass(q)
            return
        if odo.distance_sigma_m is None:
            self._announce(notes, f"odometry distance noise: {o.distance_sigma_m:g} m + {o.distance_scale_sigma:g} x "
                                  "the distance per frame (TrackerOptions.distance_sigma_m, distance_scale_sigma)")
        if odo.yaw_sigma_deg is None:
            self._announce(notes, f"odometry yaw-change noise: {o.yaw_rate_sigma_deg:g} deg per frame "
                                  "(TrackerOptions.yaw_rate_sigma_deg)")
        self.filter.predict(odo.distance_m, odo.yaw_change_deg, distance_sigma_m=odo.distance_sigma_m,
                            yaw_sigma_deg=odo.yaw_sigma_deg, compass_deg=compass,
                            compass_sigma_deg=q.heading_sigma_deg)
        self._drift_references(odo.distance_m)
        self._since_vision_m += odo.distance_m
        self._since_fix_m += odo.distance_m
        self._points_m += odo.distance_m
        # the odometry's scale is estimated where the odometry says which part of its sigma is one (the module
        # docstring of dead_reckoning); the rest is the per-frame noise
        d_sigma = odo.white_distance_sigma_m if odo.distance_sigma_m is not None else \
            o.distance_sigma_m + o.distance_scale_sigma * odo.distance_m
        y_sigma = odo.yaw_sigma_deg if odo.yaw_sigma_deg is not None else o.yaw_rate_sigma_deg
        self.motion.predict(odo.distance_m, odo.yaw_change_deg, d_sigma, y_sigma, 0.0, self._mount(notes),
                            o.mount_sigma_deg, scale_sigma=odo.distance_scale_sigma,
                            mount_offset_sigma_deg=o.mount_offset_sigma_deg)
        self._compass(q)

    def _mount(self, notes: list[str]) -> float:
        """The camera's yaw from the direction of travel (``TrackerOptions.camera_mount_deg``), announced once per
        track: the odometry gives the car's motion, the fixes the camera's yaw."""
        o = self.options
        mount = o.camera_mount_deg
        self._announce(notes, f"camera mount: the camera faces {mount:g} deg from the direction of travel "
                              f"(TrackerOptions.camera_mount_deg), give or take a constant offset of "
                              f"{o.mount_offset_sigma_deg:g} deg (1 sigma, estimated from the fixes: "
                              f"mount_offset_sigma_deg) and {o.mount_sigma_deg:g} deg of sway per frame "
                              "(mount_sigma_deg)")
        return mount

    def _compass(self, query: Query) -> None:
        """The frame's compass corrects the dead reckoning's yaw (weakly: 5 deg against the fixes' tenths)."""
        if query.heading_deg is not None and query.heading_sigma_deg > 0:
            self.motion.update_yaw(query.heading_deg, query.heading_sigma_deg)

    def _drift_variance(self, distance_m: float) -> float:
        """Per axis (m^2), how far the references' error (the last fix's) may move over ``distance_m`` metres: the
        variance of a Gauss-Markov difference, 2 var (1 - exp(-d / L)) (the module docstring)."""
        var = 0.5 * float(np.trace(self._bias))
        if var <= 0 or distance_m <= 0:
            return 0.0
        return 2.0 * var * (1.0 - math.exp(-distance_m / self.options.reference_correlation_m))

    def _drift_references(self, distance_m: float) -> None:
        """Spread the particles by the references' error changing over ``distance_m`` metres driven: which edge and
        where on it the next fix may land."""
        drift = self._drift_variance(distance_m)
        if drift > 0:
            self.filter.diffuse(math.sqrt(drift))

    def _drift_cov(self, notes: list[str]) -> np.ndarray:
        """How far (2, 2; m^2) the references' error under the next fix may have moved from the last fix's, which
        the filter's state carries: :meth:`_drift_variance` over the metres since the last fix."""
        drift = self._drift_variance(self._since_fix_m)
        if drift > 0:
            L = self.options.reference_correlation_m
            self._announce(notes, f"reference error correlation along the road: {L:g} m "
                                  "(TrackerOptions.reference_correlation_m)")
        return np.eye(2) * drift

    def _fix_cov(self, fix: Localisation, notes: list[str]) -> np.ndarray | None:
        """What the filter fuses a fix with: the part of its covariance that is its own (the pose solver's; the
        references' part is shared with the neighbouring fixes: the module docstring); None when it has none."""
        cov = fix.covariance_en
        if cov is None or not np.all(np.isfinite(np.asarray(cov, float))):
            self._announce(notes, f"fix covariance: none given; {self.options.default_fix_sigma_m:g} m per axis "
                                  "(TrackerOptions.default_fix_sigma_m)")
            return None
        own = np.asarray(cov, float) - _reference_cov(fix)
        return 0.5 * (own + own.T)

    def _relocalise(self, query: Query, notes: list[str], *, relocalisation: bool, filter_s: float = 0.0,
                    why: str = "", spent: dict | None = None, bridge: Estimate | None = None) -> Localisation:
        """The full pipeline on this frame; a fix (re)initialises the filter. A failure loses the track, unless
        ``bridge`` (the prediction, still within ``lost_sigma_m``) is given: the frame is then bridged by it and the
        next frame tries again."""
        fix = self.peng.localise_query(query)
        timings = _vision_timings(fix, filter_s)
        if spent:
            for key in ("extract_s", "stage1_s", "stage2_s"):
                timings[key] = timings.get(key, 0.0) + spent.get(key, 0.0)
            timings["total_s"] = timings["total_s"] + spent.get("total_s", 0.0) - spent.get("filter_s", 0.0)
        if (not fix.success or fix.position is None) and bridge is not None:
            return self._output(query, bridge, "predicted", notes, timings=timings, fix=fix,
                                reason=f"{why}; full relocalisation failed too: {fix.reason}; bridged by the "
                                       "prediction")
        if not fix.success or fix.position is None:
            self.tracking = False
            self.misses = 0
            self._set_points(None)
            reason = f"{why}; relocalisation failed: {fix.reason}" if why else fix.reason
            return _replace(fix, success=False, reason=reason, tracking="lost", timings=timings,
                            assumed=tuple(notes) + fix.assumed)
        t = time.perf_counter()
        cov = self._fix_cov(fix, notes)
        self.filter = GraphParticleFilter(self.graph, _reseeded(self.options, self.counts["relocalisations"]))
        sigma = query.heading_sigma_deg
        heading = fix.yaw_deg if math.isfinite(fix.yaw_deg) else query.heading_deg
        if math.isfinite(fix.yaw_sigma_deg):
            sigma = fix.yaw_sigma_deg
        self.filter.initialise(np.asarray(fix.position[:2], float), cov, heading, sigma)
        self.motion.reset(np.asarray(fix.position[:2], float), self.filter.fix_covariance(cov),
                          heading if heading is not None else 0.0, sigma if heading is not None else 180.0)
        self._bias, self._bias_edge = _reference_cov(fix), fix.edge
        self._anchor = None
        # Nothing checks a first fix yet, so the next frame runs full stage 2 rather than inheriting its error by
        # following it (KITTI: frame 0's 5 cm carried into frames 1-5, 3.6-5.5 cm against their own 1.9-2.4 cm).
        self._set_points(None)
        timings["filter_s"] += time.perf_counter() - t
        timings["total_s"] += time.perf_counter() - t
        self.tracking = True
        self.misses = 0
        self._since_fix_m = 0.0
        if relocalisation:
            self.counts["relocalisations"] += 1
        reason = f"relocalised ({why})" if relocalisation else ""
        return self._output(query, self.filter.estimate(), "fix", notes, timings=timings, fix=fix, reason=reason)

    def _output(self, query: Query, est: Estimate, state: str, notes: list[str], *, timings: dict,
                fix: Localisation | None = None, reason: str = "") -> Localisation:
        g = self.graph
        fixed = state == "fix" and fix is not None
        z = float(fix.position[2]) if fixed and len(fix.position) > 2 else float(self.peng.store.camera_height_m)
        xy = self.motion.xy
        lat, lon = g.frame.to_latlon(xy)
        timings = dict(timings)
        timings.setdefault("filter_s", 0.0)
        if "total_s" not in timings:
            timings["total_s"] = timings["filter_s"]
        yaw, yaw_sigma = self.motion.yaw_deg, self.motion.yaw_sigma_deg
        confidence = fix.confidence if fixed else float(est.edge_mass.get(est.edge, 0.0)) * \
            math.exp(-est.sigma_m / self.options.lost_sigma_m)
        assumed = tuple(notes) + (fix.assumed if fix is not None else ())
        cov = self.motion.cov_xy + self._bias
        if fixed:
            self._fix_sigma = semi_major_sigma(cov)
        return Localisation(query.id, True, reason=reason, position=np.array([xy[0], xy[1], z]),
                            lat=float(lat), lon=float(lon), yaw_deg=float(yaw), pose=fix.pose if fixed else None,
                            confidence=float(confidence), edge=int(est.edge),
                            candidates=fix.candidates if fix is not None else (),
                            estimates=fix.estimates if fix is not None else (), timings=timings, assumed=assumed,
                            covariance_en=cov, yaw_sigma_deg=float(yaw_sigma),
                            tracking=state, reference_covariance_en=self._bias.copy())

    def _announce(self, notes: list[str], note: str) -> None:
        """Add an assumption to this frame's ``assumed`` the first time it is made in the track."""
        if note not in self._announced:
            self._announced.add(note)
            notes.append(note)


def _reference_cov(fix: Localisation) -> np.ndarray:
    """The references' part (2, 2) of a fix's covariance (zeros when the fix does not give it)."""
    ref = fix.reference_covariance_en
    return np.zeros((2, 2)) if ref is None else np.asarray(ref, float)


def _vision_timings(fix: Localisation, filter_s: float) -> dict:
    t = {k: float(fix.timings.get(k, 0.0)) for k in ("extract_s", "stage1_s", "stage2_s")}
    t["filter_s"] = float(filter_s)
    t["total_s"] = float(fix.timings.get("total_s", sum(t.values()) - filter_s)) + float(filter_s)
    return t


def _reseeded(options: TrackerOptions, k: int) -> TrackerOptions:
    import dataclasses
    return options if k == 0 else dataclasses.replace(options, seed=options.seed + 7919 * k)


def _replace(obj: Localisation, **changes: Any) -> Localisation:
    import dataclasses
    return dataclasses.replace(obj, **changes)


__all__ = ["Tracker"]
