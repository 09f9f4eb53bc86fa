"""The particle filter on the city graph (no image code): the state of a moving camera lives on the graph's edges.

A particle is (edge index, ``s`` metres along the edge's polyline from its u end, travel direction ``+1`` towards v
or ``-1`` towards u, lateral offset ``d`` metres left of the travel direction, heading offset ``h`` degrees of the
camera's optical axis from the travel bearing) with a log weight. Its position is the centreline at ``s`` plus ``d``
times the left normal of the travel direction; its camera yaw is the travel bearing (the edge's bearing at ``s``,
+180 when travelling towards u) plus ``h``.

* :meth:`GraphParticleFilter.predict` moves every particle by the odometry's distance (with its noise) along its
  edge; a particle that runs off an edge's end continues on another edge at that junction, chosen at random (a U-turn
  only at a dead end). The weights then take the agreement of each particle's change of travel bearing with the
  odometry's yaw change, and of its camera yaw with the compass, each with a ``turn_allowance_deg`` added in
  quadrature (a real car turns over metres, not at the node, and changes lanes): the particles that took the wrong
  branch of a junction lose their weight within a frame or two of it.
* :meth:`GraphParticleFilter.update_fix` weighs the particles by a fix's Gaussian likelihood, then *resets* the
  particle set from the fused Gaussian (see the method).
* :meth:`GraphParticleFilter.update_stage1` weighs the particles by the stage-1 confidences of the junctions at the
  ends of their edges (for a frame where a full stage 1 ran).

Everything is deterministic given ``TrackerOptions.seed``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from peng_geo.errors import ConfigError
from peng_geo.graph.model import CityGraph, polyline_lengths
from peng_geo.localisation import semi_major_sigma
from peng_geo.localise.uncertainty import chi2_2_quantile

@dataclass(frozen=True)
class TrackerOptions:
    """Every knob of the sequential tracker (:mod:`peng_geo.sequential`) and its filter.

    Attributes:
        particles: number of particles.
        seed: seed of the filter's random generator (a track is reproducible).
        lateral_sigma_m: the spread of the particles across the road (1 sigma, metres, left of travel) when a
            position is drawn without a fix covariance, and the bound (3 sigma) of the lateral offset.
        lateral_walk_m: lateral random walk of a particle, 1 sigma per square root of metre travelled (lane keeping
            and lane changes).
        distance_sigma_m: odometry distance noise per frame (1 sigma, metres) when a frame's Odometry has no
            ``distance_sigma_m`` (announced in the frame's ``assumed``).
        distance_scale_sigma: odometry scale noise (1 sigma, a fraction of the distance) under the same condition.
        yaw_rate_sigma_deg: odometry yaw-change noise per frame (1 sigma) when the Odometry has no
            ``yaw_sigma_deg`` (announced).
        turn_allowance_deg: added in quadrature to the odometry's and the compass's sigmas when they weigh a
            particle's travel bearing (turns take metres, lanes change).
        heading_walk_deg: random walk of a particle's heading offset per frame (1 sigma).
        fix_gate_probability: a fix whose squared Mahalanobis distance to the prediction exceeds the chi2(2)
            quantile of this probability is rejected as an outlier (the wrong edge, a repeated facade).
        fix_model_sigma_m: model noise (1 sigma per axis) added to every fix's covariance (1 cm: a fix's own
            covariance is honest, :mod:`peng_geo.localise.uncertainty`; 5 cm made KITTI's 1 cm fixes count for
            less than the odometry's prediction: 1.91 cm tracked against 1.12 cm single).
        default_fix_sigma_m: 1-sigma per axis of a fix that has no ``covariance_en`` (announced).
        no_odometry_sigma_m: 1-sigma of the motion of a tracked frame without odometry (zero motion assumed;
            announced).
        lost_sigma_m: predicted horizontal 1-sigma (larger semi-axis) above which the track is lost and the next
            frame relocalises from scratch.
        max_rejections: consecutive frames without an accepted fix (rejected, failed or unreadable) after which a
            full relocalisation is tried; if it fails the track is lost.
        localise_growth: vision runs on a tracked frame only when its predicted horizontal 1-sigma (the
            references' part included) exceeds (1 + this) x the 1-sigma of the last fix; until then the frame is
            reported from the prediction (0: vision on every frame). The prediction of a frame costs the filter's
            milliseconds, its vision a feature extraction and stage 2; where the references' error dominates a fix
            (metre-off metadata), the prediction is as good as a new fix for many metres. 0.25 measured on the
            demo drives (realistic, 323 frames): 0.11x the single images' compute at a better median (1.29 against
            1.50 m); 0 (vision on every frame): 0.64x, 1.39 m.
        localise_every_m: ... but at least once every this many metres driven (0: no such bound): fixes on
            neighbouring references share only part of their references' error (the tiny city's drive: single fixes
            0.6-2.3 m off along one edge), so a track that never looks again keeps its first fix's error; one look
            per reference spacing or so averages it.
        near_mass: an edge holding at least this particle mass is tried by stage 2 (most mass first).
        max_edges: at most this many edges are tried by stage 2 on a tracked frame.
        snap_radius_m: a first fix's draws are projected onto the nearest edge within this distance of it (else
            onto the nearest edge).
        junction_sigma_m: how far a turning vehicle strays from the graph's corner (1 sigma for a U-turn, x
            sin(theta / 2) for a turn by theta: :meth:`GraphParticleFilter._corner_noise`).
        camera_mount_deg: the camera's yaw from the direction of travel (0: facing forward, 180: a rear camera;
            announced): the dead reckoning moves the car along the camera's yaw less this. (Reading it from the
            particles' heading offset was tried: at junctions it swung to a quarter turn and sent the prediction
            sideways, 3-5 m per frame.)
        mount_offset_sigma_deg: prior 1-sigma of the camera's constant yaw off the direction of travel beyond
            ``camera_mount_deg`` (a camera bolted on a degree or two off the car's axis: KITTI's camera axis and its
            motion differ by that, which unmodelled left the dead reckoning 2-5 cm off a 1 cm fix for frames on end);
            the dead reckoning estimates it from the fixes (:mod:`peng_geo.sequential.dead_reckoning`; 0: not
            estimated). 0.5 deg: a wider prior lets a metre-off references' error that changes along the road pass
            for a mount offset (the tiny city's 60 m drive on stored metadata, vision on every frame: tracked median
            0.79 m with 0.5 deg, 0.96 with 1, 1.07 with 2, against 0.81 m single), while KITTI's degree is found with
            0.5 as with 2 (1.07 against 1.08 cm median).
        mount_sigma_deg: per-frame 1-sigma of the direction of travel about the camera's yaw on top of that (side-slip,
            the car's sway, a road's camber). (Before the offset was estimated this was 2 deg white, which per 3.6 m
            step spread the prediction 13 cm sideways and had vision run on every frame of the refined drives.)
        near_hint_sigma_m: a tracked frame whose prediction's 1-sigma (the filter's own, without the references')
            is within this is localised against the references nearest the prediction
            (``PEnG.localise_on_edges(near_xy=...)``: one PnP, no search by appearance); else by appearance.
        reference_correlation_m: correlation length (metres along the road) of the references' error that every fix
            inherits (``Localisation.reference_covariance_en``): fixes on the same references share that error, so
            the filter tracks the fixes' frame (truth + that error) and adds it to what it reports; the error
            changes as the camera moves on, a Gauss-Markov process of this correlation (announced; 60 m is the
            GNSS correlation the references' adjustment assumes, ``AdjustOptions.gnss_correlation_m``).
        follow_max_gap_m: a frame needing vision at most this many metres after the last fixed frame first follows
            the correspondences that frame's pose stood on into its image by optical flow (``PEnG.follow``,
            :mod:`peng_geo.localise.follow`: no feature extraction, no search; 0: never, always full stage 2);
            farther, the views differ too much for the flow. A first fix (or a relocalisation) is not followed:
            the next frame runs full stage 2, since nothing has checked that fix yet.
        follow_min_fraction: a follow is used only if it keeps at least this fraction of the points of the last
            full stage-2 fix (and ``PipelineConfig.min_inliers``); with fewer left (the camera has driven past
            them), full stage 2 runs and picks up the next references' points.
    """

    particles: int = 500
    seed: int = 0
    lateral_sigma_m: float = 2.0
    lateral_walk_m: float = 0.05
    distance_sigma_m: float = 0.2
    distance_scale_sigma: float = 0.05
    yaw_rate_sigma_deg: float = 2.0
    turn_allowance_deg: float = 20.0
    heading_walk_deg: float = 1.0
    fix_gate_probability: float = 0.999
    fix_model_sigma_m: float = 0.01
    default_fix_sigma_m: float = 1.0
    no_odometry_sigma_m: float = 10.0
    lost_sigma_m: float = 30.0
    max_rejections: int = 5
    localise_growth: float = 0.25
    localise_every_m: float = 12.0
    camera_mount_deg: float = 0.0
    mount_offset_sigma_deg: float = 0.5
    mount_sigma_deg: float = 0.5
    near_mass: float = 0.05
    max_edges: int = 3
    snap_radius_m: float = 10.0
    reference_correlation_m: float = 60.0
    junction_sigma_m: float = 3.0
    near_hint_sigma_m: float = 5.0
    follow_max_gap_m: float = 6.0
    follow_min_fraction: float = 0.5

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type in ("int", int):
                if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                    raise ConfigError(f"TrackerOptions.{f.name} must be an integer, got {value!r}")
                object.__setattr__(self, f.name, int(value))
            else:
                if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) \
                        or not math.isfinite(float(value)):
                    raise ConfigError(f"TrackerOptions.{f.name} must be a finite number, got {value!r}")
                object.__setattr__(self, f.name, float(value))
            if getattr(self, f.name) < 0:
                raise ConfigError(f"TrackerOptions.{f.name} must be >= 0, got {value!r}")
        if self.particles < 10:
            raise ConfigError(f"TrackerOptions.particles must be >= 10, got {self.particles}")
        if self.max_edges < 1:
            raise ConfigError(f"TrackerOptions.max_edges must be >= 1, got {self.max_edges}")
        if not 0.0 < self.fix_gate_probability < 1.0:
            raise ConfigError(f"TrackerOptions.fix_gate_probability must lie in (0, 1), got "
                              f"{self.fix_gate_probability}")
        if self.follow_min_fraction > 1.0:
            raise ConfigError(f"TrackerOptions.follow_min_fraction must lie in [0, 1], got {self.follow_min_fraction}")
        if not 0.0 < self.near_mass <= 1.0:
            raise ConfigError(f"TrackerOptions.near_mass must lie in (0, 1], got {self.near_mass}")
        for name in ("lateral_sigma_m", "default_fix_sigma_m", "no_odometry_sigma_m", "lost_sigma_m",
                     "reference_correlation_m"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"TrackerOptions.{name} must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class Estimate:
    """The filter's belief now: weighted mean position ``xy`` (2,), its covariance ``cov`` (2, 2; east, north, m^2),
    the camera yaw (degrees clockwise from north) and its 1-sigma, the edge holding most mass and the mass per edge
    (edges with mass > 0 only, most first)."""

    xy: np.ndarray
    cov: np.ndarray
    yaw_deg: float
    yaw_sigma_deg: float
    edge: int
    edge_mass: dict[int, float] = field(default_factory=dict)

    @property
    def sigma_m(self) -> float:
        """Larger semi-axis of the 1-sigma ellipse (metres)."""
        return semi_major_sigma(self.cov)


@dataclass(frozen=True)
class FixUpdate:
    """What :meth:`GraphParticleFilter.update_fix` did: ``accepted``, the fix's squared Mahalanobis distance to the
    prediction and the gate it was held to."""

    accepted: bool
    mahalanobis2: float
    gate: float


def _wrap180(a: np.ndarray | float) -> np.ndarray:
    return (np.asarray(a, float) + 180.0) % 360.0 - 180.0


def _gauss2(points: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distances of ``points`` (N, 2) from ``mean`` under ``cov``."""
    diff = points - mean
    inv = np.linalg.inv(cov)
    return np.einsum("ni,ij,nj->n", diff, inv, diff)


class GraphParticleFilter:
    """A particle filter whose particles live on the edges of ``graph`` (module docstring)."""

    def __init__(self, graph: CityGraph, options: TrackerOptions | None = None) -> None:
        self.graph = graph
        self.options = options or TrackerOptions()
        self.rng = np.random.default_rng(self.options.seed)
        self._cum = [polyline_lengths(e.shape_xy) for e in graph.edges]
        self._length = np.array([c[-1] for c in self._cum])
        n = self.options.particles
        self.edge = np.zeros(n, int)
        self.s = np.zeros(n)
        self.dir = np.ones(n, int)
        self.d = np.zeros(n)
        self.h = np.zeros(n)
        self.logw = np.full(n, -math.log(n))
        self.initialised = False
        self._fused: tuple[np.ndarray, np.ndarray] | None = None   # (mean, cov) of this step's fix fusion
        self._compass: tuple[float, float] | None = None            # this step's compass and its sigma

    # ------------------------------------------------------------------ geometry
    def _centre_and_bearing(self, edge: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centreline points (N, 2) at ``s`` along each particle's edge and the edge bearing there (towards v).
        ``s`` beyond an end (only past a dead end: :meth:`_move`) continues the end segment straight on."""
        xy = np.zeros((len(edge), 2))
        bearing = np.zeros(len(edge))
        for k in np.unique(edge):
            m = edge == k
            shape, cum = self.graph.edges[k].shape_xy, self._cum[k]
            sk = np.clip(s[m], 0.0, cum[-1])
            xy[m, 0] = np.interp(sk, cum, shape[:, 0])
            xy[m, 1] = np.interp(sk, cum, shape[:, 1])
            seg = np.clip(np.searchsorted(cum, sk, side="right") - 1, 0, len(cum) - 2)
            step = shape[seg + 1] - shape[seg]
            bearing[m] = np.degrees(np.arctan2(step[:, 0], step[:, 1])) % 360.0
            beyond = s[m] - sk                                  # metres past an end (0 on the edge)
            if np.any(beyond != 0):
                unit = step / np.maximum(np.linalg.norm(step, axis=1, keepdims=True), 1e-12)
                xy[m] += beyond[:, None] * unit
        return xy, bearing

    def _travel(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions (N, 2) and travel bearings (N,) of the particles."""
        centre, bearing = self._centre_and_bearing(self.edge, self.s)
        travel = (bearing + np.where(self.dir > 0, 0.0, 180.0)) % 360.0
        rad = np.radians(travel)
        left = np.stack([-np.cos(rad), np.sin(rad)], axis=1)        # travel (sin, cos) turned 90 deg anticlockwise
        return centre + self.d[:, None] * left, travel

    def positions(self) -> np.ndarray:
        """Particle positions (N, 2), local frame."""
        return self._travel()[0]

    @property
    def weights(self) -> np.ndarray:
        w = np.exp(self.logw - self.logw.max())
        return w / w.sum()

    # ------------------------------------------------------------------ initialisation
    def initialise(self, xy: np.ndarray, cov: np.ndarray | None, heading_deg: float | None,
                   heading_sigma_deg: float = 5.0) -> None:
        """Start the particle set from a first fix: positions drawn from N(``xy``, ``cov`` + model noise) (``cov``
        None: ``default_fix_sigma_m``), each projected onto the nearest of the edges within ``snap_radius_m`` of the
        fix (else the nearest edge); the travel direction along the edge is the one nearer to ``heading_deg`` (the camera is taken to face
        roughly the way it travels; without a heading, either way at random) and the heading offset is drawn so that
        the camera yaw is N(``heading_deg``, ``heading_sigma_deg``)."""
        o = self.options
        cov = self.fix_covariance(cov)
        pts = self.rng.multivariate_normal(np.asarray(xy, float)[:2], cov, size=o.particles)
        near = self._near_edges(np.asarray(xy, float)[:2], ())
        self._snap(pts, near, heading_deg, heading_sigma_deg)
        self.logw[:] = -math.log(o.particles)
        self.initialised = True
        self._fused = (np.asarray(xy, float)[:2].copy(), cov)

    def fix_covariance(self, cov: np.ndarray | None) -> np.ndarray:
        """What a fix's covariance (2, 2; None: ``default_fix_sigma_m``) is fused with: it plus the model noise."""
        o = self.options
        if cov is None:
            base = np.eye(2) * o.default_fix_sigma_m ** 2
        else:
            base = np.asarray(cov, float).reshape(2, 2)
            base = 0.5 * (base + base.T)
        return base + np.eye(2) * o.fix_model_sigma_m ** 2

    def _near_edges(self, xy: np.ndarray, holding: tuple[int, ...] | list[int]) -> np.ndarray:
        dist = self.graph.distances_to_edges(xy)
        near = set(int(k) for k in np.flatnonzero(dist <= self.options.snap_radius_m)) | set(int(k) for k in holding)
        if not near:
            near = {int(np.argmin(dist))}
        return np.array(sorted(near), int)

    def _project(self, k: int, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Projections of ``pts`` (M, 2) onto edge ``k``: metres along it from u (M,) and distances (M,)."""
        shape, cum = self.graph.edges[k].shape_xy, self._cum[k]
        a, b = shape[:-1], shape[1:]
        seg = b - a
        L2 = np.maximum(np.einsum("ij,ij->i", seg, seg), 1e-12)
        t = np.clip(np.einsum("nsj,sj->ns", pts[:, None, :] - a[None], seg) / L2, 0.0, 1.0)   # (M, S)
        proj = a[None] + t[..., None] * seg[None]
        dist = np.linalg.norm(pts[:, None, :] - proj, axis=2)
        j = np.argmin(dist, axis=1)
        rows = np.arange(len(pts))
        return cum[j] + t[rows, j] * np.sqrt(L2[j]), dist[rows, j]

    def _snap(self, pts: np.ndarray, edges: np.ndarray, heading_deg: float | None,
              heading_sigma_deg: float) -> None:
        """Set the particles to ``pts`` (N, 2) projected onto the nearest of ``edges`` (edge, ``s``; ``d`` the
        signed distance left of the travel direction); the travel direction is the one nearer to ``heading_deg``
        (random without one) and the heading offset makes the camera yaw N(``heading_deg``, sigma)."""
        n = len(pts)
        best = np.full(n, np.inf)
        for k in edges:
            s, dist = self._project(int(k), pts)
            better = dist < best
            best[better] = dist[better]
            self.edge[better] = k
            self.s[better] = s[better]
        _, bearing = self._centre_and_bearing(self.edge, self.s)
        if heading_deg is None:
            self.dir = np.where(self.rng.random(n) < 0.5, 1, -1)
            self.h = np.zeros(n)
        else:
            yaw = heading_deg + self.rng.normal(0.0, max(heading_sigma_deg, 1e-6), n)
            forward = np.abs(_wrap180(yaw - bearing)) <= 90.0
            self.dir = np.where(forward, 1, -1)
            self.h = _wrap180(yaw - (bearing + np.where(forward, 0.0, 180.0)))
        self._set_lateral(pts)

    def _set_lateral(self, pts: np.ndarray) -> None:
        """``d`` of every particle from the points it stands for: the signed offset left of travel."""
        centre, bearing = self._centre_and_bearing(self.edge, self.s)
        travel = (bearing + np.where(self.dir > 0, 0.0, 180.0)) % 360.0
        rad = np.radians(travel)
        left = np.stack([-np.cos(rad), np.sin(rad)], axis=1)
        bound = 3.0 * self.options.lateral_sigma_m
        self.d = np.clip(np.einsum("ij,ij->i", pts - centre, left), -bound, bound)

    def _reset(self, pts: np.ndarray, ancestors: np.ndarray) -> None:
        """The sensor-resetting step: particle ``j`` becomes the point ``pts[j]`` on the edge of its ancestor
        ``ancestors[j]`` (an old particle drawn by weight), keeping the ancestor's travel direction and heading
        offset: the branch a particle is on comes from the weighted particles, its place from the fused Gaussian.
        Near a junction the nearest edge is no guide (a point 0.4 m past the node, 1.5 m right of the road north is
        nearer the road east); only a point beyond the end of its ancestor's edge (the fix has seen the camera past
        the junction) moves to the edge at that end nearest to it, travelling away from the junction (or towards
        it when the point lies behind the edge's start)."""
        edge, direction, heading = self.edge[ancestors].copy(), self.dir[ancestors].copy(), self.h[ancestors].copy()
        s = np.zeros(len(pts))
        dist = np.zeros(len(pts))
        for k in np.unique(edge):
            m = edge == k
            s[m], dist[m] = self._project(int(k), pts[m])
        L = self._length[edge]
        at_end = (s <= 1e-9) | (s >= L - 1e-9)
        centre, bearing = self._centre_and_bearing(edge, s)
        rad = np.radians(bearing)
        along = np.abs(np.einsum("ij,ij->i", pts - centre, np.stack([np.sin(rad), np.cos(rad)], axis=1)))
        tolerance = 0.05
        for i in np.flatnonzero(at_end & (along > tolerance)):
            e = self.graph.edges[edge[i]]
            node = e.u if s[i] <= 1e-9 else e.v
            ahead = (node == e.v) == (direction[i] > 0)
            others = [x for x in self.graph.edges_at(node) if x.index != e.index]
            if not others:         # past a dead end: the point's place beyond it (see _move)
                s[i] = L[i] + along[i] if node == e.v else -along[i]
                continue
            # which branch: the lateral likelihood of the point on each, times the agreement of the camera yaw
            # (travel bearing + the ancestor's heading offset) with the compass of this frame when there is one
            logp = []
            cand = []
            for x in others:
                s_x, d_x = (float(v[0]) for v in self._project(x.index, pts[i:i + 1]))
                away = 1 if x.u == node else -1
                dir_x = away if ahead else -away
                lp = -0.5 * (d_x / self.options.lateral_sigma_m) ** 2
                if self._compass is not None:
                    _, b = self._centre_and_bearing(np.array([x.index]), np.array([s_x]))
                    travel = b[0] + (0.0 if dir_x > 0 else 180.0)
                    lp += -0.5 * (float(_wrap180(travel + heading[i] - self._compass[0])) / self._compass[1]) ** 2
                logp.append(lp)
                cand.append((x.index, s_x, dir_x))
            p = np.exp(np.array(logp) - max(logp))
            edge[i], s[i], direction[i] = cand[int(self.rng.choice(len(cand), p=p / p.sum()))]
        self.edge, self.s, self.dir, self.h = edge, s, direction, heading
        self._set_lateral(pts)

    # ------------------------------------------------------------------ prediction
    def predict(self, distance_m: float, yaw_change_deg: float | None, *, distance_sigma_m: float | None = None,
                yaw_sigma_deg: float | None = None, compass_deg: float | None = None,
                compass_sigma_deg: float = 5.0, motion_sigma_m: float | None = None) -> None:
        """Move the particles by one frame's odometry and weigh them by its yaw change and the compass.

        ``distance_sigma_m`` None: the noise is ``distance_sigma_m`` + ``distance_scale_sigma`` x distance of the
        options (the caller announces it). ``yaw_change_deg`` None (or ``motion_sigma_m`` given: no odometry, zero
        motion with that sigma in either direction): no yaw weighting. ``compass_deg`` None: no compass weighting.
        """
        o = self.options
        n = o.particles
        self._fused = None
        _, before = self._travel()
        if motion_sigma_m is not None:
            step = self.rng.normal(0.0, motion_sigma_m, n)
        elif distance_sigma_m is not None:
            step = distance_m + self.rng.normal(0.0, max(distance_sigma_m, 0.0), n)
        else:
            step = distance_m * (1.0 + self.rng.normal(0.0, o.distance_scale_sigma, n)) \
                + self.rng.normal(0.0, o.distance_sigma_m, n)
        self._move(step)
        travelled = np.abs(step)
        bound = 3.0 * o.lateral_sigma_m
        self.d = np.clip(self.d + self.rng.normal(0.0, 1.0, n) * o.lateral_walk_m * np.sqrt(travelled), -bound, bound)
        self.h = _wrap180(self.h + self.rng.normal(0.0, o.heading_walk_deg, n))
        _, after = self._travel()
        if yaw_change_deg is not None and motion_sigma_m is None:
            ysig = o.yaw_rate_sigma_deg if yaw_sigma_deg is None else yaw_sigma_deg
            sig = math.hypot(ysig, o.turn_allowance_deg)
            dev = _wrap180(_wrap180(after - before) - yaw_change_deg)
            self.logw += -0.5 * (dev / sig) ** 2
        self._compass = None
        if compass_deg is not None:
            self._weigh_compass(compass_deg, compass_sigma_deg, after)
            self._compass = (float(compass_deg), math.hypot(compass_sigma_deg, o.turn_allowance_deg))
        self._normalise()
        self._maybe_resample()

    def diffuse(self, sigma_m: float) -> None:
        """Spread every particle by ``sigma_m`` (1 sigma, metres) along and across its edge: process noise that is
        not the vehicle's motion (the tracker's model of the references' error changing along the road)."""
        if sigma_m <= 0:
            return
        n = self.options.particles
        self._fused = None
        L = self._length[self.edge]
        on_edge = (self.s >= 0) & (self.s <= L)                # past a dead end, a particle stays off the graph
        moved = self.s + self.rng.normal(0.0, sigma_m, n)
        self.s = np.where(on_edge, np.clip(moved, 0.0, L), moved)
        bound = 3.0 * self.options.lateral_sigma_m
        self.d = np.clip(self.d + self.rng.normal(0.0, sigma_m, n), -bound, bound)

    def _weigh_compass(self, compass_deg: float, compass_sigma_deg: float, travel: np.ndarray) -> None:
        sig = math.hypot(compass_sigma_deg, self.options.turn_allowance_deg)
        dev = _wrap180(travel + self.h - compass_deg)
        self.logw += -0.5 * (dev / sig) ** 2

    def _move(self, step: np.ndarray) -> None:
        """Move each particle ``step`` metres along its travel direction (backwards for a negative step), through
        junctions: at an edge's end a particle continues on another edge there, chosen at random. At a dead end
        it drives on, straight past the end (``s`` beyond the edge): a graph ends where its references end, not
        where the road does (KITTI's last frames lie past its last reference), and turning the particles back
        would move the prediction away from a camera that goes on."""
        backwards = step < 0
        self.dir[backwards] *= -1
        remaining = np.abs(step)
        turn = np.zeros(len(step))                      # degrees turned at a junction passed on this step
        for _ in range(1000):
            target = self.s + self.dir * remaining
            L = self._length[self.edge]
            # leaving through the end it travels towards (a particle past a dead end may travel back onto it)
            over = (((self.dir > 0) & (target > L)) | ((self.dir < 0) & (target < 0))) & (remaining > 0)
            inside = ~over
            self.s[inside] = target[inside]
            remaining[inside] = 0.0
            if not over.any():
                break
            for i in np.flatnonzero(over):
                e = self.graph.edges[self.edge[i]]
                at_v = self.dir[i] > 0
                remaining[i] -= (L[i] - self.s[i]) if at_v else self.s[i]
                remaining[i] = max(remaining[i], 0.0)
                node = e.v if at_v else e.u
                options = [x for x in self.graph.edges_at(node) if x.index != e.index or x.u == x.v]
                if not options:                         # a dead end: straight on past it, off the graph
                    self.s[i] = L[i] + remaining[i] if at_v else -remaining[i]
                    remaining[i] = 0.0
                    continue
                nxt = options[int(self.rng.integers(len(options)))]
                if nxt.u == nxt.v:                      # a loop: leave it by either end
                    forward = bool(self.rng.random() < 0.5)
                else:
                    forward = nxt.u == node
                _, b_in = self._travel_bearing(i)
                self.edge[i] = nxt.index
                self.dir[i] = 1 if forward else -1
                self.s[i] = 0.0 if forward else self._length[nxt.index]
                _, b_out = self._travel_bearing(i)
                turn[i] = max(turn[i], abs(float(_wrap180(b_out - b_in))))
        self.dir[backwards] *= -1
        self._corner_noise(turn)

    def _travel_bearing(self, i: int) -> tuple[np.ndarray, float]:
        """Particle ``i``'s centreline point and travel bearing."""
        c, b = self._centre_and_bearing(self.edge[i:i + 1], self.s[i:i + 1])
        return c[0], float(b[0] + (0.0 if self.dir[i] > 0 else 180.0)) % 360.0

    def _corner_noise(self, turn_deg: np.ndarray) -> None:
        """A vehicle turning at a junction does not follow the graph's corner (it cuts it, or swings wide from the
        outer lane): particles that turned by theta are spread by ``junction_sigma_m`` x sin(theta / 2) along and
        across their new edge (0 straight on, 0.71 x for a right angle). Without it a turn leaves the prediction
        metres off with a covariance that claims decimetres (the demo drives: p90 6.3 m when vision waited)."""
        sig = self.options.junction_sigma_m * np.sin(np.radians(turn_deg) / 2.0)
        m = sig > 0
        if not m.any():
            return
        L = self._length[self.edge[m]]
        self.s[m] = np.clip(self.s[m] + self.rng.normal(0.0, 1.0, m.sum()) * sig[m], 0.0, L)
        bound = 3.0 * self.options.lateral_sigma_m
        self.d[m] = np.clip(self.d[m] + self.rng.normal(0.0, 1.0, m.sum()) * sig[m], -bound, bound)

    # ------------------------------------------------------------------ updates
    def update_fix(self, xy: np.ndarray, cov: np.ndarray | None, yaw_deg: float | None = None,
                   yaw_sigma_deg: float | None = None) -> FixUpdate:
        """Fuse one fix (local-frame ``xy``, its 2 x 2 covariance; None: ``default_fix_sigma_m``) and optionally its
        yaw, unless the gate rejects it (squared Mahalanobis distance to the prediction, under the prediction's and
        the fix's covariances, beyond the chi2(2) quantile of ``fix_gate_probability``: the fix is then most likely
        on the wrong edge, and the particles are left as they were).

        An accepted fix first weighs each particle by its Gaussian likelihood, with the particles' own spacing
        (``lateral_sigma_m`` / 2) as slack, so that the weights say which edge and which branch the fix supports;
        then comes a *sensor-resetting* step: a fix is often centimetre-precise while the particles are metres
        apart, so weighting alone would leave a handful of particles, each a metre off. Instead the whole set is
        redrawn from the Kalman product of the prediction's moments (its weighted mean and covariance) with the
        fix, each draw placed on the edge of an ancestor drawn by the new weights (:meth:`_reset`), keeping the
        ancestor's travel direction and heading offset (with the fix's yaw, the heading offset is redrawn to agree
        with it). The gate compares the fix with the prediction's mean and covariance: a bimodal prediction (two
        branches) has a wide covariance, so it gates loosely until the branches are told apart.
        """
        o = self.options
        fix = np.asarray(xy, float)[:2]
        R = self.fix_covariance(cov)
        pos, travel = self._travel()
        w = self.weights
        mu = w @ pos
        diff = pos - mu
        P = (w[:, None] * diff).T @ diff + np.eye(2) * 1e-6
        delta = fix - mu
        m2 = float(delta @ np.linalg.solve(P + R, delta))
        gate = chi2_2_quantile(o.fix_gate_probability)
        if m2 > gate:
            return FixUpdate(False, m2, gate)
        # which edges the fix supports: particle likelihood, with the particles' own spread as slack
        self.logw += -0.5 * _gauss2(pos, fix, R + np.eye(2) * o.lateral_sigma_m ** 2 * 0.25)
        self._normalise()
        w = self.weights
        K = P @ np.linalg.inv(P + R)
        mean = mu + K @ delta
        post = (np.eye(2) - K) @ P
        post = 0.5 * (post + post.T)
        pts = self.rng.multivariate_normal(mean, post, size=o.particles)
        self._reset(pts, self._systematic(w))
        if yaw_deg is not None and math.isfinite(yaw_deg):
            ysig = 5.0 if yaw_sigma_deg is None or not math.isfinite(yaw_sigma_deg) else max(yaw_sigma_deg, 0.1)
            _, travel_now = self._travel()
            yaw = yaw_deg + self.rng.normal(0.0, ysig, o.particles)
            self.h = _wrap180(yaw - travel_now)
        self.logw[:] = -math.log(o.particles)
        self._fused = (mean, post)
        return FixUpdate(True, m2, gate)

    def update_stage1(self, node_confidences: dict[int, float], floor: float = 0.1) -> None:
        """Weigh each particle by ``floor`` + the best stage-1 confidence (in [0, 1]) of the two junctions at its
        edge's ends (junctions absent from ``node_confidences`` count 0). For a frame where a full stage 1 ran."""
        if not node_confidences:
            return
        per_edge = np.array([max(node_confidences.get(e.u, 0.0), node_confidences.get(e.v, 0.0))
                             for e in self.graph.edges])
        self.logw += np.log(floor + per_edge[self.edge])
        self._normalise()
        self._maybe_resample()

    # ------------------------------------------------------------------ weights
    def _normalise(self) -> None:
        top = self.logw.max()
        if not np.isfinite(top):
            self.logw[:] = -math.log(len(self.logw))
            return
        self.logw -= top + math.log(np.exp(self.logw - top).sum())

    def effective_sample_size(self) -> float:
        w = self.weights
        return float(1.0 / np.sum(w * w))

    def _systematic(self, w: np.ndarray) -> np.ndarray:
        """Indices of a systematic resampling of the weights ``w`` (one uniform draw, N evenly spaced points)."""
        n = len(w)
        cdf = np.cumsum(w)
        cdf[-1] = 1.0
        return np.minimum(np.searchsorted(cdf, (self.rng.random() + np.arange(n)) / n), n - 1)

    def _maybe_resample(self) -> None:
        n = self.options.particles
        if self.effective_sample_size() >= n / 2:
            return
        idx = self._systematic(self.weights)
        for name in ("edge", "s", "dir", "d", "h"):
            setattr(self, name, getattr(self, name)[idx].copy())
        self.logw[:] = -math.log(n)

    # ------------------------------------------------------------------ the belief
    def estimate(self) -> Estimate:
        """The weighted mean and covariance of the particles' positions (after a fix: the fused Gaussian's, which
        the particles were drawn from), their circular-mean camera yaw and its circular sigma, and the mass per
        edge."""
        pos, travel = self._travel()
        w = self.weights
        if self._fused is not None:
            mean, cov = self._fused
        else:
            mean = w @ pos
            diff = pos - mean
            cov = (w[:, None] * diff).T @ diff
        cov = 0.5 * (cov + cov.T) + np.eye(2) * 1e-6
        yaw = np.radians(travel + self.h)
        c, s = float(w @ np.cos(yaw)), float(w @ np.sin(yaw))
        r = min(math.hypot(c, s), 1.0)
        yaw_deg = math.degrees(math.atan2(s, c)) % 360.0
        yaw_sigma = math.degrees(math.sqrt(max(-2.0 * math.log(max(r, 1e-12)), 0.0)))
        mass = np.bincount(self.edge, weights=w, minlength=len(self.graph.edges))
        order = np.argsort(-mass)
        edge_mass = {int(k): float(mass[k]) for k in order if mass[k] > 0}
        return Estimate(np.asarray(mean, float).copy(), cov, yaw_deg, yaw_sigma, int(order[0]), edge_mass)


__all__ = ["GraphParticleFilter", "TrackerOptions", "Estimate", "FixUpdate"]
