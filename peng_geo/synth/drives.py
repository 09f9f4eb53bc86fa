"""Drives through the synthetic city: query sequences along routes of the graph, with per-frame ground truth, noisy
wheel odometry and a noisy compass, and some deliberately bad frames.

A drive is planned without rendering (cheap, deterministic in ``(seed, drive index)``):

- **Route.** It starts at a random point of a random edge longer than 30 m, in a random direction, and follows the
  graph: at each junction the next edge is drawn (straight on with probability 1/2 when an edge leaves within 30 deg
  of straight ahead, else one of the others; a U-turn only at a dead end) until the route is long enough.
- **Path.** The route's centreline offset to a track on the right-hand side of the road (the kerb-side or the inner
  track of the right half, :func:`lane_tracks`, within ``width_m / 2 - 2.4`` of the centreline as the queries), with
  1-2 lane changes, each a smooth shift over ``LANE_CHANGE_M``; on the inside of a corner the two offset legs are
  joined where they cross (a smoothed centreline offset by 2-5 m would fold over itself in a right turn), then the
  whole camera path is smoothed by a Gaussian of ``SMOOTH_SIGMA_M`` (6 m) along it: corners become curves of ~5 m
  radius whichever way they turn, and a change of road width at a junction becomes a smooth shift.
- **Speed.** A cruise speed of 7-10 m/s, limited in curves to a lateral acceleration of 2 m/s^2 (never below
  2.5 m/s), accelerating at <= 2 m/s^2 and braking at <= 2.5 m/s^2, and one stop per drive (6 m before a junction
  when one lies in the middle of the drive) where the car stands for 3-6 frames. Frames are taken at a fixed
  ``FRAME_RATE_HZ`` (2 Hz), so moving frames are 1-5 m apart; only while braking into the stop and pulling away
  from it (below 2 m/s, at most a few frames) are they closer (a fixed-rate camera on a car that stops smoothly
  cannot do otherwise), and standing frames are at exactly the same place.
- **Camera.** The plan's query camera (same intrinsics as the single-image queries), level, at ``CAMERA_HEIGHT_M``,
  facing the path's tangent plus a per-frame jitter (N(0, 0.35 deg) clipped to 1 deg; frozen while standing: a car
  at rest does not sway). The truth yaw includes the jitter.
- **Odometry** (frame k > 0, since frame k-1): ``distance_m`` = the true path length x (1 + a per-drive scale error
  N(0, 1 %)) + N(0, 0.02 m), exactly 0 while standing (a wheel encoder knows it stands still), never negative;
  ``yaw_change_deg`` = the true change of the camera's heading + N(0, 0.2 deg) + a per-drive gyro bias
  N(0, 0.05 deg/s) x dt. :data:`ODOMETRY_MODEL` is written into the manifest, so a filter reads these sigmas.
- **Compass** per frame: the true yaw + N(0, 5 deg), the simulated compass of the single-image evaluation
  (``peng_geo.evaluate.synth_queries``).
- **Bad frames**: about 6 % of a drive's frames (at least one of each kind once a drive has 10 frames or more, so
  that a short drive still shows every failure), never among the first 3 frames nor at a stop, never two adjacent:
  ``blur`` (motion blur of 15-30 px), ``occlusion`` (a truck cutting in close in front, drawn in image space over
  50-80 % of the width from one side) and ``corrupt`` (the JPEG cut short after exactly ``bytes`` bytes, as a
  write interrupted on a memory card leaves it: no decoder accepts it).

Appearance (the difficulty's exposure, white balance, noise, blur, JPEG quality) is drawn per frame, as for the
single-image queries.

Left out: the query-time vehicles (parked and moving traffic) stand still for the whole drive, and one standing in
the drive's lane is driven through (it disappears once within ``EXCLUDE_VEHICLES_M`` of the camera, as vehicles do
for the single queries); the truck of an ``occlusion`` frame is drawn into the image, not placed in the scene, so it
has no depth and appears in that one frame only.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d

from peng_geo.errors import SynthError
from peng_geo.geo import angle_diff_deg
from peng_geo.graph.model import CityGraph, interpolate_polyline, polyline_lengths
from peng_geo.odometry import Odometry
from peng_geo.synth.layout import CityLayout, Road
from peng_geo.synth.queries import Difficulty, appearance_params, degrade

FRAME_RATE_HZ = 2.0
MIN_START_EDGE_M = 30.0
MIN_DRIVE_M = 20.0
MAX_DRIVE_M = 20000.0
SMOOTH_SIGMA_M = 6.0            # Gaussian smoothing of the camera path (corner radius ~0.9 sigma)
LANE_CHANGE_M = 20.0            # a lane change shifts the offset over this distance
STEP_M = 0.25                   # the path's sampling
CRUISE_MPS = (7.0, 10.0)
MIN_CURVE_MPS = 2.5
LATERAL_ACCEL = 2.0             # m/s^2 in curves
ACCEL, BRAKE = 2.0, 2.5         # m/s^2 (firm but ordinary city driving)
STOP_FRAMES = (3, 6)            # frames standing at the stop
YAW_JITTER_DEG = 0.35           # sigma, clipped to 1 deg
COMPASS_SIGMA_DEG = 5.0
BAD_FRACTION = 0.06
BAD_KINDS = ("blur", "occlusion", "corrupt")


@dataclass(frozen=True)
class OdometryModel:
    """The noise of the simulated wheel odometry and gyro (what the manifest's ``odometry_model`` holds).

    distance = true x (1 + s) + n_d with s ~ N(0, ``distance_scale_sigma``) once per drive, n_d ~ N(0,
    ``distance_sigma_m``) per frame (0 while standing); yaw change = true + n_y + b dt with n_y ~ N(0,
    ``yaw_sigma_deg``) per frame and a gyro bias b ~ N(0, ``gyro_bias_sigma_deg_per_s``) once per drive."""

    distance_scale_sigma: float = 0.01
    distance_sigma_m: float = 0.02
    yaw_sigma_deg: float = 0.2
    gyro_bias_sigma_deg_per_s: float = 0.05

    def to_dict(self) -> dict:
        return asdict(self)

    def frame_sigmas(self, distance_m: float, dt_s: float) -> tuple[float, float]:
        """1-sigma of one frame's (distance in metres, yaw change in degrees): the scale error taken linearly
        (it is the same for every frame of a drive, so it adds up, not in quadrature) plus the white noise; the
        yaw's white noise and the bias over ``dt_s`` in quadrature."""
        return (self.distance_scale_sigma * abs(distance_m) + self.distance_sigma_m,
                math.hypot(self.yaw_sigma_deg, self.gyro_bias_sigma_deg_per_s * dt_s))


ODOMETRY_MODEL = OdometryModel()


@dataclass(frozen=True)
class FramePlan:
    """One frame of a drive: where the camera stands (``xy`` (2,) local metres, ``yaw_deg``), its time, the edge it is
    on (``along_m`` from u, ``lateral_m`` left of the u -> v centreline, ``forward`` when driving u -> v), the true
    distance since the previous frame, the odometry and compass readings, its appearance and what is bad about it
    (``bad`` None or one of :data:`BAD_KINDS`, ``bad_params`` the effect's parameters)."""

    id: str
    index: int
    time_s: float
    xy: np.ndarray
    yaw_deg: float
    edge: int
    along_m: float
    lateral_m: float
    forward: bool
    true_distance_m: float
    true_yaw_change_deg: float
    odometry: Odometry | None
    compass_deg: float
    appearance: dict
    bad: str | None = None
    bad_params: dict | None = None

    @property
    def image(self) -> str:
        """The file's path relative to the data set folder."""
        return f"drives/{self.id.split('_')[0]}/{self.id}.jpg"


@dataclass(frozen=True)
class DrivePlan:
    """A planned drive: ``route`` the edges driven in order (``route_forward[j]``: u -> v), its length along the
    camera path, the frames, and the per-drive odometry errors actually drawn (truth: a filter must not read them)."""

    id: str
    index: int
    route: tuple[int, ...]
    route_forward: tuple[bool, ...]
    length_m: float
    frame_rate_hz: float
    frames: tuple[FramePlan, ...]
    distance_scale_error: float
    gyro_bias_deg_per_s: float
    stop_time_s: tuple[float, float]


# ---------------------------------------------------------------------------------------------------- route
@dataclass(frozen=True)
class _Route:
    """Route elements in driving order: edge index, whether driven u -> v, metres from u where the element starts
    on its edge (the start point on the first, an end on the others), metres of centreline it covers."""

    edges: tuple[int, ...]
    forward: tuple[bool, ...]
    start_along: tuple[float, ...]
    lengths: tuple[float, ...]


def _next_edge(graph: CityGraph, node: int, came_by: int, heading_in_deg: float, rng: np.random.Generator
               ) -> tuple[int, bool]:
    """The edge taken at junction ``node`` arriving on ``came_by`` heading ``heading_in_deg``, and whether it is
    driven u -> v. Straight on (the least turn, when within 30 deg) with probability 1/2, else one of the others."""
    options = []
    for e in graph.edges_at(node):
        if e.length_m < 1.0:
            continue                                 # a zero-length edge has no direction to drive
        ends = [(True, e.bearing_u_deg)] if e.u == node else []
        if e.v == node:
            ends.append((False, e.bearing_v_deg))
        for fwd, bearing in ends:
            if e.index == came_by and e.u != e.v:
                continue                             # back the way it came
            options.append((float(angle_diff_deg(bearing, heading_in_deg)), e.index, fwd))
    if not options:                                  # a dead end: turn round
        e = graph.edges[came_by]
        return came_by, e.u == node
    options.sort()
    if options[0][0] <= 30.0 and (len(options) == 1 or rng.random() < 0.5):
        return options[0][1], options[0][2]
    others = options[1:] if options[0][0] <= 30.0 else options
    pick = others[int(rng.integers(len(others)))]
    return pick[1], pick[2]


def _oriented(graph: CityGraph, edge: int, forward: bool, start_along: float) -> np.ndarray:
    """The edge's polyline from ``start_along`` (metres from u) to its end in the driving direction, (M, 2)."""
    e = graph.edges[edge]
    cum = polyline_lengths(e.shape_xy)
    if forward:
        inner = e.shape_xy[(cum > start_along) & (cum < e.length_m)]
        return np.vstack([interpolate_polyline(e.shape_xy, start_along), inner, e.shape_xy[-1]])
    inner = e.shape_xy[(cum < start_along) & (cum > 0.0)][::-1]
    return np.vstack([interpolate_polyline(e.shape_xy, start_along), inner, e.shape_xy[0]])


def plan_route(graph: CityGraph, length_m: float, rng: np.random.Generator) -> _Route:
    """A route of at least ``length_m`` metres of centreline from a random point of a random edge longer than
    ``MIN_START_EDGE_M``."""
    usable = [e.index for e in graph.edges if e.length_m > MIN_START_EDGE_M and e.u != e.v]
    if not usable:
        raise SynthError(f"no edge of the graph is longer than {MIN_START_EDGE_M:g} m: a drive needs one to start on")
    edge = usable[int(rng.integers(len(usable)))]
    e = graph.edges[edge]
    forward = bool(rng.random() < 0.5)
    along = float(rng.uniform(5.0, e.length_m - 5.0))
    edges, fwds, starts, lengths = [edge], [forward], [along], [e.length_m - along if forward else along]
    while sum(lengths) < length_m:
        e = graph.edges[edges[-1]]
        node = e.v if fwds[-1] else e.u
        heading_in = ((e.bearing_v_deg if fwds[-1] else e.bearing_u_deg) + 180.0) % 360.0   # arriving at node
        nxt, fwd = _next_edge(graph, node, e.index, heading_in, rng)
        edges.append(nxt)
        fwds.append(fwd)
        starts.append(0.0 if fwd else graph.edges[nxt].length_m)
        lengths.append(graph.edges[nxt].length_m)
    return _Route(tuple(edges), tuple(fwds), tuple(starts), tuple(lengths))


def lane_tracks(road: Road) -> tuple[float, float]:
    """The two lateral offsets (metres left of the driving direction, so negative: the right half) a car drives
    at on ``road``: the kerb-side and the inner track. A major road has two lanes each way (the lanes of
    ``queries.query_vehicles``' moving traffic); a minor street one, whose kerb-side and centre-side tracks are
    1.4 m apart (passing a double-parked car). Both within ``width_m / 2 - 2.4`` of the centreline, as queries."""
    limit = road.width_m / 2.0 - 2.4
    if road.major:
        lane_w = (road.width_m - 4.4) / 4
        return -min(limit, 1.5 * lane_w), -0.5 * lane_w
    return -min(limit, 2.6), -1.2


# ---------------------------------------------------------------------------------------------------- path
@dataclass(frozen=True)
class _Path:
    """The camera path sampled every ``STEP_M`` of centreline: positions (P, 2), camera arc length (P,),
    unwrapped heading (P,) degrees, route element (P,), metres along that element's edge (P,)."""

    xy: np.ndarray
    arc: np.ndarray
    heading_deg: np.ndarray
    element: np.ndarray
    curvature: np.ndarray      # (P,) 1/m, of the camera path
    element_arc: np.ndarray    # (E + 1,) camera arc where each route element starts (last: the end)


def _lane_blend(sigma: np.ndarray, changes: list[float], start_inner: bool) -> np.ndarray:
    """(P,) in [0, 1]: 0 on the kerb-side track, 1 on the inner one, switching smoothly (a raised cosine over
    ``LANE_CHANGE_M``) at each centreline position of ``changes``."""
    lam = np.full(len(sigma), 1.0 if start_inner else 0.0)
    state = start_inner
    for c in sorted(changes):
        x = np.clip((sigma - (c - LANE_CHANGE_M / 2)) / LANE_CHANGE_M, 0.0, 1.0)
        ramp = 0.5 - 0.5 * np.cos(np.pi * x)
        lam = np.where(sigma >= c - LANE_CHANGE_M / 2, (1.0 - ramp) if state else ramp, lam)
        state = not state
    return lam


def _concat(pieces: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The pieces (each (M, 2)) as one polyline (V, 2) without the repeated junction points, and the route element
    of each of its segments (V - 1,)."""
    points, owner = [pieces[0]], [np.zeros(len(pieces[0]) - 1, np.int64)]
    for j, piece in enumerate(pieces[1:], start=1):
        points.append(piece[1:])
        owner.append(np.full(len(piece) - 1, j))
    line, seg = np.vstack(points), np.concatenate(owner)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(line, axis=0), axis=1) > 1e-6])
    seg_keep = keep[1:]
    return line[keep], seg[seg_keep]


def _inner_cuts(line: np.ndarray, arc: np.ndarray, lateral_at) -> list[tuple[float, float]]:
    """Centreline intervals (start, end) of metres where the offset path doubles back: on the inside of a corner
    the two legs' offset lines cross before the vertex, and the stretch between the crossing points is dropped
    (which leaves the exact mitre of the two offset lines)."""
    cuts = []
    for i in range(1, len(line) - 1):
        u1, u2 = line[i] - line[i - 1], line[i + 1] - line[i]
        u1, u2 = u1 / np.linalg.norm(u1), u2 / np.linalg.norm(u2)
        if abs(u1[0] * u2[1] - u1[1] * u2[0]) < 0.02 and u1 @ u2 > 0:
            continue                                            # straight on: nothing crosses
        n1, n2 = np.array([-u1[1], u1[0]]), np.array([-u2[1], u2[0]])
        d1, d2 = lateral_at(arc[i] - 1e-6), lateral_at(arc[i] + 1e-6)
        try:
            a, b = np.linalg.solve(np.stack([u1, -u2], axis=1), n2 * d2 - n1 * d1)
        except np.linalg.LinAlgError:
            continue
        if a < 0 < b:
            cuts.append((arc[i] + a, arc[i] + b))
    return cuts


def build_path(graph: CityGraph, layout: CityLayout, route: _Route, rng: np.random.Generator) -> _Path:
    """The camera path of a route: the centreline offset to the right-hand track (with the lane changes), the
    offset legs joined at their crossing on the inside of corners, then smoothed by a Gaussian of
    ``SMOOTH_SIGMA_M`` along the path (corner radius ~0.9 sigma whichever way it turns)."""
    pieces = [_oriented(graph, e, f, a) for e, f, a in zip(route.edges, route.forward, route.start_along)]
    bounds = np.concatenate([[0.0], np.cumsum(route.lengths)])
    total = bounds[-1]
    line, seg_owner = _concat(pieces)
    line_arc = polyline_lengths(line)
    # The lateral offset along the centreline: the track of each element's road, blended by the lane changes.
    tracks = np.array([lane_tracks(layout.roads[e]) for e in route.edges])          # (E, 2)
    n_changes = int(rng.integers(1, 3))
    lo, hi = min(25.0, total / 3), max(total - 25.0, 2 * total / 3)
    changes = sorted(rng.uniform(lo, hi, n_changes).tolist())
    if n_changes == 2 and changes[1] - changes[0] < LANE_CHANGE_M + 10.0:
        changes = changes[:1]                         # two changes must not overlap
    start_inner = bool(rng.random() < 0.3)

    def lateral_at(sig):
        sig = np.atleast_1d(np.asarray(sig, float))
        el = np.clip(np.searchsorted(bounds, sig, side="right") - 1, 0, len(pieces) - 1)
        lam = _lane_blend(sig, changes, start_inner)
        out = tracks[el, 0] + lam * (tracks[el, 1] - tracks[el, 0])
        return out if out.size > 1 else float(out[0])

    sigma = np.arange(0.0, line_arc[-1], STEP_M)
    for a, b in _inner_cuts(line, line_arc, lateral_at):
        sigma = sigma[(sigma <= a) | (sigma >= b)]
    seg = np.clip(np.searchsorted(line_arc, sigma, side="right") - 1, 0, len(line) - 2)
    u = line[seg + 1] - line[seg]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    centre = line[seg] + u * (sigma - line_arc[seg])[:, None]
    raw = centre + np.stack([-u[:, 1], u[:, 0]], axis=1) * lateral_at(sigma)[:, None]
    # Resample the raw camera polyline evenly by its own length, then smooth it (straight extensions at both ends,
    # so that the smoothing sees no edge effect where the path is cut).
    raw_arc = polyline_lengths(raw)
    s = np.arange(0.0, raw_arc[-1], STEP_M)
    pts = interpolate_polyline(raw, s)
    sig_s = np.interp(s, raw_arc, sigma)
    pad = int(4 * SMOOTH_SIGMA_M / STEP_M)
    d0, d1 = pts[1] - pts[0], pts[-1] - pts[-2]
    steps = np.arange(1, pad + 1)[:, None]
    padded = np.vstack([pts[0] - steps[::-1] * d0, pts, pts[-1] + steps * d1])
    xy = gaussian_filter1d(padded, SMOOTH_SIGMA_M / STEP_M, axis=0, mode="nearest")[pad:-pad]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    d = np.gradient(xy, axis=0)
    heading = np.degrees(np.unwrap(np.arctan2(d[:, 0], d[:, 1])))
    curvature = np.abs(np.gradient(np.radians(heading))) / np.maximum(np.gradient(arc), 1e-9)
    element = np.clip(np.searchsorted(bounds, sig_s, side="right") - 1, 0, len(pieces) - 1)
    element_arc = np.interp(bounds, sig_s, arc)
    return _Path(xy=xy, arc=arc, heading_deg=heading, element=element, curvature=curvature,
                 element_arc=element_arc)


# ---------------------------------------------------------------------------------------------------- speed
def speed_profile(path: _Path, length_m: float, stop_arc: float, rng: np.random.Generator) -> np.ndarray:
    """(P,) speed in m/s at each path sample up to ``length_m``: cruise, curve limits, acceleration and braking
    limits, and 0 at ``stop_arc``."""
    n = int(np.searchsorted(path.arc, length_m, side="right"))
    arc = path.arc[:n]
    cruise = float(rng.uniform(*CRUISE_MPS))
    curv = gaussian_filter1d(path.curvature[:n], 1.0 / STEP_M)
    limit = np.minimum(cruise, np.maximum(MIN_CURVE_MPS, np.sqrt(LATERAL_ACCEL / np.maximum(curv, 1e-9))))
    limit[int(np.argmin(np.abs(arc - stop_arc)))] = 0.0
    v = limit.copy()
    v[0] = min(limit[0], float(rng.uniform(5.0, cruise)))
    ds = np.diff(arc)
    for i in range(1, n):                                    # acceleration limit, forwards
        v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2 * ACCEL * ds[i - 1]))
    for i in range(n - 2, -1, -1):                           # braking limit, backwards
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * BRAKE * ds[i]))
    return v


def _stop_arc(path: _Path, length_m: float, rng: np.random.Generator) -> float:
    """Where the drive stops: 6 m before a junction in the middle part of the drive when there is one, else a
    random point there."""
    lo, hi = 0.35 * length_m, 0.75 * length_m
    junctions = [a - 6.0 for a in path.element_arc[1:-1] if lo <= a - 6.0 <= hi]
    if junctions:
        return float(junctions[int(rng.integers(len(junctions)))])
    return float(rng.uniform(lo, hi))


def frame_times(path: _Path, v: np.ndarray, stop_arc: float, stop_frames: int, rate_hz: float
                ) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
    """Frames at ``rate_hz`` along the speed profile: their times (K,), camera arc (K,), and the standing interval
    (start, end) seconds. Time between samples is that of constant acceleration, 2 ds / (v_i + v_i+1). The car
    stands from when it reaches ``stop_arc`` until the ``stop_frames``-th frame after the first one it stands for,
    so exactly ``stop_frames`` frames have not moved since the previous one (a stop of a fixed duration would give
    one frame fewer or more, by the phase of the frame clock)."""
    n = len(v)
    arc = path.arc[:n]
    dt = 2.0 * np.diff(arc) / np.maximum(v[:-1] + v[1:], 1e-9)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    i_stop = int(np.argmin(np.abs(arc - stop_arc)))
    t_stop = float(t[i_stop])
    first = math.ceil(t_stop * rate_hz - 1e-9)               # the first frame the car stands for
    stop_s = (first + stop_frames) / rate_hz - t_stop + 1e-6  # past the last standing frame's tick, never before it
    t[i_stop + 1:] += stop_s
    t_ext = np.concatenate([t[:i_stop + 1], [t_stop + stop_s], t[i_stop + 1:]])
    a_ext = np.concatenate([arc[:i_stop + 1], [arc[i_stop]], arc[i_stop + 1:]])
    times = np.arange(0, int(np.floor(t[-1] * rate_hz + 1e-9)) + 1) / rate_hz
    return times, np.interp(times, t_ext, a_ext), (t_stop, t_stop + stop_s)


# ---------------------------------------------------------------------------------------------------- drive
def _bad_frames(n: int, standing: np.ndarray, rng: np.random.Generator) -> dict[int, str]:
    """Frame index -> bad kind: about ``BAD_FRACTION`` of ``n`` frames (>= one of each kind from 10 frames on),
    never the first 3, never standing (``standing`` (n,) bool), never two adjacent."""
    eligible = [k for k in range(3, n) if not standing[k]]
    want = max(len(BAD_KINDS), round(BAD_FRACTION * n)) if n >= 10 else round(BAD_FRACTION * n)
    chosen: list[int] = []
    for k in rng.permutation(eligible).tolist() if eligible else []:
        if len(chosen) >= want:
            break
        if all(abs(k - c) >= 2 for c in chosen):
            chosen.append(int(k))
    kinds = [BAD_KINDS[i] for i in rng.permutation(len(BAD_KINDS))]
    return {k: kinds[i % len(kinds)] for i, k in enumerate(sorted(chosen))}


def _bad_params(kind: str, rng: np.random.Generator) -> dict:
    if kind == "blur":
        return {"length_px": float(rng.uniform(15.0, 30.0)), "angle_deg": float(rng.uniform(-20.0, 20.0))}
    if kind == "occlusion":
        return {"side": "left" if rng.random() < 0.7 else "right", "fraction": float(rng.uniform(0.5, 0.8)),
                "colour": [float(c) for c in rng.uniform(0.08, 0.35, 3)], "seed": int(rng.integers(2 ** 31))}
    return {"bytes": int(rng.integers(3000, 12001))}


def plan_drive(graph: CityGraph, layout: CityLayout, spec: Difficulty, seed: int, index: int, length_m: float,
               model: OdometryModel = ODOMETRY_MODEL, rate_hz: float = FRAME_RATE_HZ) -> DrivePlan:
    """Drive ``index`` of a city (deterministic in ``(seed, index)``): route, path, speed, frames with truth,
    odometry, compass, appearance and bad frames. ``length_m`` is measured along the camera path."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 60, int(index)]))
    route = plan_route(graph, length_m + 4 * SMOOTH_SIGMA_M + 10.0, rng)
    path = build_path(graph, layout, route, rng)
    stop_arc = _stop_arc(path, length_m, rng)
    v = speed_profile(path, length_m, stop_arc, rng)
    stop_frames = int(rng.integers(STOP_FRAMES[0], STOP_FRAMES[1] + 1))
    times, arcs, stop = frame_times(path, v, stop_arc, stop_frames, rate_hz)
    n = len(times)
    standing = np.concatenate([[False], np.diff(arcs) == 0.0])
    scale = float(rng.normal(0.0, model.distance_scale_sigma))
    bias = float(rng.normal(0.0, model.gyro_bias_sigma_deg_per_s))
    bad = _bad_frames(n, standing, rng)
    noise = np.random.default_rng(np.random.SeedSequence([int(seed), 61, int(index)]))
    jitter = np.clip(noise.normal(0.0, YAW_JITTER_DEG, n), -1.0, 1.0)
    for k in range(1, n):
        if standing[k]:
            jitter[k] = jitter[k - 1]                     # at rest the car does not sway
    heading = np.interp(arcs, path.arc, path.heading_deg) + jitter          # unwrapped, degrees
    xy = np.stack([np.interp(arcs, path.arc, path.xy[:, 0]), np.interp(arcs, path.arc, path.xy[:, 1])], axis=1)
    elements = path.element[np.clip(np.searchsorted(path.arc, arcs, side="right") - 1, 0, len(path.arc) - 1)]
    did = f"d{index:03d}"
    frames = []
    for k in range(n):
        j = int(elements[k])
        edge, fwd = route.edges[j], route.forward[j]
        point, along = graph.project_on_edge(edge, xy[k])
        h = math.radians(graph.edge_direction_deg(edge, along))
        lateral = float(np.dot(xy[k] - point, [-math.cos(h), math.sin(h)]))
        true_d = float(arcs[k] - arcs[k - 1]) if k else 0.0
        true_dyaw = float(heading[k] - heading[k - 1]) if k else 0.0
        odo = None
        if k:
            dt = float(times[k] - times[k - 1])
            dist = 0.0 if true_d == 0.0 else max(0.0, true_d * (1.0 + scale) + noise.normal(0, model.distance_sigma_m))
            dyaw = true_dyaw + noise.normal(0.0, model.yaw_sigma_deg) + bias * dt
            odo = Odometry(distance_m=float(dist), yaw_change_deg=float(dyaw))
        compass = float((heading[k] + noise.normal(0.0, COMPASS_SIGMA_DEG)) % 360.0)
        frame_rng = np.random.default_rng(np.random.SeedSequence([int(seed), 62, int(index), k]))
        appearance = appearance_params(spec, frame_rng)
        kind = bad.get(k)
        frames.append(FramePlan(id=f"{did}_f{k:04d}", index=k, time_s=float(times[k]), xy=xy[k],
                                yaw_deg=float(heading[k] % 360.0), edge=edge, along_m=float(along),
                                lateral_m=lateral, forward=fwd, true_distance_m=true_d,
                                true_yaw_change_deg=true_dyaw, odometry=odo, compass_deg=compass,
                                appearance=appearance, bad=kind,
                                bad_params=_bad_params(kind, frame_rng) if kind else None))
    used = int(np.max(elements)) + 1
    return DrivePlan(id=did, index=index, route=route.edges[:used], route_forward=route.forward[:used],
                     length_m=float(arcs[-1]), frame_rate_hz=rate_hz, frames=tuple(frames),
                     distance_scale_error=scale, gyro_bias_deg_per_s=bias, stop_time_s=stop)


def plan_drives(graph: CityGraph, layout: CityLayout, spec: Difficulty, seed: int, n: int,
                length_m: float) -> list[DrivePlan]:
    """``n`` drives of ``length_m`` metres each (see :func:`plan_drive`); ``SynthError`` on bad arguments."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise SynthError(f"the number of drives must be an integer >= 0, got {n!r}")
    if n == 0:
        return []
    try:
        length = float(length_m)
    except (TypeError, ValueError):
        raise SynthError(f"the drive length must be a number of metres, got {length_m!r}") from None
    if not MIN_DRIVE_M <= length <= MAX_DRIVE_M:
        raise SynthError(f"the drive length must lie in [{MIN_DRIVE_M:g}, {MAX_DRIVE_M:g}] m, got {length_m!r}")
    return [plan_drive(graph, layout, spec, seed, i, length) for i in range(int(n))]


# ---------------------------------------------------------------------------------------------------- images
def frame_noise_rng(seed: int, drive: int, frame: int) -> np.random.Generator:
    """The generator :func:`render_frame` draws a frame's sensor noise from."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), 63, int(drive), int(frame)]))


def motion_blur(image: np.ndarray, length_px: float, angle_deg: float) -> np.ndarray:
    """A linear motion blur of ``length_px`` pixels at ``angle_deg`` (0: horizontal) of an (H, W, 3) uint8 image."""
    k = int(math.ceil(length_px)) | 1
    kernel = np.zeros((k, k), np.float32)
    c, a = k // 2, math.radians(angle_deg)
    for s in np.linspace(-length_px / 2, length_px / 2, 4 * k):
        kernel[int(round(c + s * math.sin(a))), int(round(c + s * math.cos(a)))] += 1.0
    return cv2.filter2D(image, -1, kernel / kernel.sum(), borderType=cv2.BORDER_REFLECT)


def draw_truck(image: np.ndarray, side: str, fraction: float, colour: list[float], seed: int) -> np.ndarray:
    """A truck cutting in close in front, drawn over ``fraction`` of the width from ``side`` of an (H, W, 3) uint8
    image: a corrugated, dirty box body from the top of the frame down to its chassis, the dark shadow under it and
    two wheels. Returns a new image; columns outside the body are untouched."""
    h, w = image.shape[:2]
    rng = np.random.default_rng(seed)
    width = int(round(fraction * w))
    bottom = int(h * rng.uniform(0.78, 0.86))              # the body's lower edge (the chassis), near: low in frame
    xx = np.arange(width, dtype=np.float32)
    period = float(rng.uniform(10.0, 18.0))
    ribs = 0.85 + 0.15 * np.cos(2 * np.pi * xx / period)   # corrugated panels
    shade = np.linspace(1.0, 0.75, width, dtype=np.float32) # lit at the near end, darker towards the far end
    body = np.asarray(colour, np.float32)[None, None, :] * (ribs * shade)[None, :, None] * np.ones((bottom, 1, 1),
                                                                                                    np.float32)
    dirt = cv2.resize(rng.uniform(0.8, 1.15, (max(2, bottom // 24), max(2, width // 24))).astype(np.float32),
                      (width, bottom), interpolation=cv2.INTER_CUBIC)
    body *= dirt[..., None]
    band = slice(int(bottom * 0.45), int(bottom * 0.55))   # a livery stripe
    body[band] = np.asarray(rng.uniform(0.5, 0.9, 3), np.float32)
    patch = np.zeros((h, width, 3), np.float32)
    patch[:bottom] = body
    patch[bottom:] = 0.05                                   # the shadow under the chassis
    for cx in (0.25 * width, 0.7 * width):                  # wheels
        cv2.circle(patch, (int(cx), int(bottom + 0.5 * (h - bottom))), int(0.6 * (h - bottom)), (0.02, 0.02, 0.02),
                   -1)
    out = image.copy()
    cols = slice(0, width) if side == "left" else slice(w - width, w)
    out[:, cols] = (np.clip(patch if side == "left" else patch[:, ::-1], 0, 1) * 255 + 0.5).astype(np.uint8)
    return out


def render_frame(scene, camera, frame: FramePlan, seed: int, drive: int, exclude_vehicles_within_m: float,
                 with_bad: bool = True) -> np.ndarray:
    """A frame as its file holds it, before JPEG: the view from the frame's pose
    (:func:`~peng_geo.synth.render.render_perspective`), a truck or motion blur for those bad frames (with
    ``with_bad``), then the frame's appearance (:func:`~peng_geo.synth.queries.degrade`). (H, W, 3) uint8."""
    from peng_geo.synth.render import render_perspective
    img = render_perspective(scene, camera, frame.xy, frame.yaw_deg,
                             exclude_vehicles_within_m=exclude_vehicles_within_m).image
    if with_bad and frame.bad == "occlusion":
        p = frame.bad_params
        img = draw_truck(img, p["side"], p["fraction"], p["colour"], p["seed"])
    if with_bad and frame.bad == "blur":
        img = motion_blur(img, frame.bad_params["length_px"], frame.bad_params["angle_deg"])
    return degrade(img, frame.appearance, frame_noise_rng(seed, drive, frame.index))


def frame_file_bytes(image: np.ndarray, frame: FramePlan) -> bytes:
    """The bytes of a frame's file: the JPEG at the frame's quality; for a ``corrupt`` frame exactly
    ``bad_params['bytes']`` of them (padded with zeros should the JPEG be shorter), which no decoder accepts."""
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(image[:, :, ::-1]),
                           [cv2.IMWRITE_JPEG_QUALITY, int(frame.appearance["jpeg_quality"])])
    if not ok:
        raise SynthError(f"frame {frame.id}: could not encode the image as JPEG")
    data = buf.tobytes()
    if frame.bad != "corrupt":
        return data
    size = int(frame.bad_params["bytes"])
    return data[:size] if len(data) > size + 2 else data[: len(data) // 2].ljust(size, b"\0")


def corrupt_frame_complete(path, frame: FramePlan) -> bool:
    """A corrupt frame's file is whole when it has exactly its planned size and starts with the JPEG SOI marker
    (it is written atomically, so nothing else could have left a file of that size there)."""
    try:
        if path.stat().st_size != int(frame.bad_params["bytes"]):
            return False
        with open(path, "rb") as fh:
            return fh.read(2) == b"\xff\xd8"
    except OSError:
        return False


# ---------------------------------------------------------------------------------------------------- files
ODOMETRY_CSV = "odometry.csv"


def odometry_csv(drive: DrivePlan, hfov_deg: float, model: OdometryModel = ODOMETRY_MODEL) -> str:
    """The drive's readings as the odometry CSV of ``peng_geo.sequential.read_sequence`` (one row per frame:
    ``image`` (file name in the drive's folder), ``time_s``, ``distance_m``, ``yaw_change_deg``, their sigmas from
    ``model`` (and the distance sigma's scale part, ``distance_scale_sigma``), the compass as ``heading`` /
    ``heading_sigma_deg``, ``fov``), so that ``drives/<id>/`` is a sequence folder as a user would bring one. The
    first frame has no previous one: its distance and yaw change are 0."""
    rows = ["image,time_s,distance_m,yaw_change_deg,distance_sigma_m,yaw_sigma_deg,distance_scale_sigma,heading,"
            "heading_sigma_deg,fov"]
    previous = None
    for f in drive.frames:
        d, y = (0.0, 0.0) if f.odometry is None else (f.odometry.distance_m, f.odometry.yaw_change_deg)
        ds, ys = model.frame_sigmas(d, 0.0 if previous is None else f.time_s - previous)
        rows.append(f"{f.id}.jpg,{f.time_s!r},{d!r},{y!r},{ds!r},{ys!r},{model.distance_scale_sigma!r},"
                    f"{f.compass_deg!r},{COMPASS_SIGMA_DEG!r},{hfov_deg!r}")
        previous = f.time_s
    return "\n".join(rows) + "\n"


# ---------------------------------------------------------------------------------------------------- manifest
def drive_entry(drive: DrivePlan, frames: list[dict], model: OdometryModel = ODOMETRY_MODEL) -> dict:
    """A drive's manifest entry around its frames' entries (built by the data set, which knows the poses)."""
    return {"id": drive.id, "route": list(drive.route), "route_forward": list(drive.route_forward),
            "length_m": drive.length_m, "frame_rate_hz": drive.frame_rate_hz,
            "odometry_model": model.to_dict(), "compass_sigma_deg": COMPASS_SIGMA_DEG,
            "odometry_csv": f"drives/{drive.id}/{ODOMETRY_CSV}",
            "stop_s": list(drive.stop_time_s),
            "truth": {"distance_scale_error": drive.distance_scale_error,
                      "gyro_bias_deg_per_s": drive.gyro_bias_deg_per_s},
            "frames": frames}
