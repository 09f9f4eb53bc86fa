"""Query images: where they are taken, what changed since the references, and how the camera degrades them.

Difficulty presets (``DIFFICULTIES``) say exactly what differs between a query and the references around it:

=================  ===========  ==============  ==============
knob               easy         realistic       hard
=================  ===========  ==============  ==============
lateral offset     <= 0.5 m     <= 2 m (lane)   <= 3 m
yaw jitter         <= 5 deg     <= 15 deg       <= 30 deg
parked cars kept   100 %        60 %            30 %
re-parked / new    0            35 % of freed   50 % of freed
moving traffic     0 / km       6 / km          15 / km
exposure (std)     0            0.3 EV          0.7 EV
white balance      0            4 %             10 %
gamma (std)        0            0.05            0.12
vignetting         0            0.15            0.3
sensor noise std   0-1         1.5-3.5 (/255)   3-7 (/255)
blur sigma         0-0.3 px     0.3-0.8 px      0.6-1.5 px
motion blur        0            0-2 px          1-5 px
JPEG quality       92-95        75-90           50-75
sky / clouds       same         changed         changed
sun azimuth shift  0            35 deg          80 deg (facade shading; ground shadows stay)
ref. GNSS error    exact        1.5 m, 60 m     3 m, 60 m corr.
ref. yaw error     exact        2 deg           4 deg
=================  ===========  ==============  ==============

``phone``: phone-quality reference metadata on a reference *photo* city (it implies ``reference_photos``: a panorama
city has no capture passes to correlate along). Queries, appearance change and compass noise are ``realistic``'s; the
photos' stored pitch/roll carry realistic's 1 deg. What differs:

- GNSS error 5 m (sigma per horizontal axis), a Gauss-Markov (AR(1)) process along each *capture pass* in capture
  order (``peng_geo.synth.photos.capture_passes``: the two passes of a street, one each way, each taking every other
  photo), correlation ``exp(-d / 47.5 m)`` over the distance d walked: 0.9 between photos 5 m apart, 0.81 between a
  pass's consecutive photos (10 m apart); the two passes of a street, and the junction photos, are independent
  (different walks);
- compass: realistic's (2 deg, drifting over 120 m along the pass, plus jitter), and on top 10 % of the photos
  (exactly round(0.1 N), a seeded choice) stored with their heading flipped by 180 deg (a phone held the other way
  round, a heading from the motion of a pass walked backwards); the manifest flags each (``heading_flipped``).

Queries are level perspective views (pitch 0, roll 0) at 2.5 m, on an edge strictly between its nodes (>= 1.5 m from
every reference node), facing along the road (either way) plus the yaw jitter.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import cv2
import numpy as np

from peng_geo.errors import SynthError
from peng_geo.graph.model import CityGraph, interpolate_polyline
from peng_geo.synth.layout import CityLayout, Vehicle, random_vehicle


@dataclass(frozen=True)
class Difficulty:
    """What changes between references and queries, and how wrong the stored reference metadata is."""

    name: str
    lateral_m: float
    yaw_jitter_deg: float
    keep_parked: float
    repark: float
    moving_per_km: float
    exposure_ev: float
    white_balance: float
    gamma: float
    vignette: float
    noise_sigma: tuple[float, float]
    blur_sigma: tuple[float, float]
    motion_blur_px: tuple[float, float]
    jpeg_quality: tuple[int, int]
    sky_change: bool
    sun_shift_deg: float
    gnss_sigma_m: float
    gnss_corr_m: float
    yaw_sigma_deg: float
    # Reference photo cities only (``phone``); the defaults are the other difficulties' behaviour.
    reference_photos: bool = False        # the difficulty implies reference photos
    gnss_per_pass: bool = False           # GNSS/compass errors along each capture pass, not along each edge
    yaw_corr_m: float | None = None       # the compass drift's correlation length (None: 2 gnss_corr_m)
    heading_flip_fraction: float = 0.0    # of the reference headings stored flipped by 180 deg

    def to_dict(self) -> dict:
        """The fields (JSON-ready); those of photo cities only when they differ from their defaults, so that the
        manifests of the easy / realistic / hard cities stay byte for byte what they were."""
        d = asdict(self)
        for f in fields(self):
            if f.name in _PHOTO_CITY_FIELDS and d[f.name] == f.default:
                del d[f.name]
        return d

    @property
    def yaw_correlation_m(self) -> float:
        return 2.0 * self.gnss_corr_m if self.yaw_corr_m is None else self.yaw_corr_m


_PHOTO_CITY_FIELDS = ("reference_photos", "gnss_per_pass", "yaw_corr_m", "heading_flip_fraction")


DIFFICULTIES = {
    "easy": Difficulty("easy", 0.5, 5.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, (0.0, 1.0), (0.0, 0.3), (0.0, 0.0),
                       (92, 95), False, 0.0, 0.0, 60.0, 0.0),
    "realistic": Difficulty("realistic", 2.0, 15.0, 0.6, 0.35, 6.0, 0.3, 0.04, 0.05, 0.15, (1.5, 3.5), (0.3, 0.8),
                            (0.0, 2.0), (75, 90), True, 35.0, 1.5, 60.0, 2.0),
    "hard": Difficulty("hard", 3.0, 30.0, 0.3, 0.5, 15.0, 0.7, 0.1, 0.12, 0.3, (3.0, 7.0), (0.6, 1.5), (1.0, 5.0),
                       (50, 75), True, 80.0, 3.0, 60.0, 4.0),
}
#: 0.9 correlation between photos 5 m apart along a pass: exp(-5 / L) = 0.9
PHONE_GNSS_CORR_M = 5.0 / math.log(1.0 / 0.9)
DIFFICULTIES["phone"] = replace(DIFFICULTIES["realistic"], name="phone", gnss_sigma_m=5.0,
                                gnss_corr_m=PHONE_GNSS_CORR_M, yaw_corr_m=120.0, reference_photos=True,
                                gnss_per_pass=True, heading_flip_fraction=0.1)


def difficulty(name: str) -> Difficulty:
    try:
        return DIFFICULTIES[name]
    except KeyError:
        raise SynthError(f"unknown difficulty {name!r}; choose one of {sorted(DIFFICULTIES)}") from None


# ---------------------------------------------------------------------------------------------------- placement
@dataclass(frozen=True)
class QueryPlacement:
    """Where a query camera stands: on ``edge`` at ``along_m`` from its u end, ``lateral_m`` to the left of the
    centreline (negative: right), ``xy`` (2,) local metres, bearing ``yaw_deg``; ``forward`` when it faces u -> v."""

    id: str
    edge: int
    along_m: float
    lateral_m: float
    xy: np.ndarray
    yaw_deg: float
    forward: bool


def place_queries(graph: CityGraph, layout: CityLayout, n: int, spec: Difficulty, seed: int,
                  min_node_gap_m: float = 1.5) -> list[QueryPlacement]:
    """``n`` query positions on edges chosen proportionally to length, never within ``min_node_gap_m`` of a
    reference node; deterministic in ``seed``."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 20]))
    lengths = np.array([e.length_m for e in graph.edges])
    usable = lengths > 12.0
    if not usable.any():
        raise SynthError("no edge is longer than 12 m: the graph is too small to place queries on")
    p = np.where(usable, lengths, 0.0) / lengths[usable].sum()
    out = []
    draws = 0
    while len(out) < n:
        draws += 1
        if draws > 100 * n + 1000:
            raise SynthError(f"placed only {len(out)} of {n} queries: reference nodes stand so densely that almost "
                             f"no point of an edge lies {min_node_gap_m} m from all of them")
        e = graph.edges[int(rng.choice(len(lengths), p=p))]
        along = float(rng.uniform(5.0, e.length_m - 5.0))
        stops = np.array([0.0, *e.offsets_m, e.length_m])
        if np.min(np.abs(stops - along)) < min_node_gap_m:
            continue
        road = layout.roads[e.index]
        lat_max = min(spec.lateral_m, road.width_m / 2 - 2.4)
        lateral = float(rng.uniform(-lat_max, lat_max))
        centre = interpolate_polyline(e.shape_xy, along)
        heading = graph.edge_direction_deg(e.index, along)
        h = np.radians(heading)
        left = np.array([-np.cos(h), np.sin(h)])                        # 90 deg anticlockwise of the heading
        forward = bool(rng.random() < 0.5)
        yaw = (heading + (0.0 if forward else 180.0) + rng.uniform(-spec.yaw_jitter_deg, spec.yaw_jitter_deg)) % 360
        out.append(QueryPlacement(id=f"q{len(out):05d}", edge=e.index, along_m=along, lateral_m=lateral,
                                  xy=centre + left * lateral, yaw_deg=float(yaw), forward=forward))
    return out


def query_vehicles(spec: Difficulty):
    """A ``query_vehicles_fn`` for :func:`peng_geo.synth.city.build_city`: the vehicles present at query time."""

    def make(layout: CityLayout, rng: np.random.Generator) -> list[Vehicle]:
        out: list[Vehicle] = []
        for v in layout.vehicles:
            if rng.random() < spec.keep_parked:
                out.append(Vehicle(len(out), v.footprint, v.height_m, v.colour, v.seed))
            elif rng.random() < spec.repark:
                fp = v.footprint
                d01, d12 = fp[1] - fp[0], fp[2] - fp[1]
                u = d01 if np.linalg.norm(d01) >= np.linalg.norm(d12) else d12   # the car's long axis
                u = u / np.linalg.norm(u)
                out.append(random_vehicle(len(out), fp.mean(axis=0) + u * rng.uniform(-1.5, 1.5), u, rng))
        total_km = sum(e.length_m for e in layout.graph.edges) / 1000.0
        for _ in range(int(rng.poisson(spec.moving_per_km * total_km))):
            r = layout.roads[int(rng.integers(len(layout.roads)))]
            e = layout.graph.edges[r.edge]
            if e.length_m < 25:
                continue
            along = float(rng.uniform(10.0, e.length_m - 10.0))
            h = np.radians(layout.graph.edge_direction_deg(e.index, along))
            fwd = np.array([np.sin(h), np.cos(h)])
            left = np.array([-fwd[1], fwd[0]])
            lanes = 4 if r.major else 2
            lane_w = (r.width_m - 4.4) / lanes
            lane = int(rng.integers(lanes))
            lateral = -r.width_m / 2 + 2.2 + (lane + 0.5) * lane_w
            centre = interpolate_polyline(e.shape_xy, along) + left * lateral
            out.append(random_vehicle(len(out), centre, fwd if lateral < 0 else -fwd, rng))
        return out

    return make


# ---------------------------------------------------------------------------------------------------- appearance
def appearance_params(spec: Difficulty, rng: np.random.Generator) -> dict:
    """Draw one query's camera and illumination change (JSON-ready): exposure (EV), white-balance gains (3,),
    gamma, Gaussian and motion blur (px), motion direction (rad), sensor noise std (of 255), JPEG quality."""
    wb = (1.0 + rng.normal(0, spec.white_balance, 3)) if spec.white_balance else np.ones(3)
    return {"exposure_ev": float(rng.normal(0, spec.exposure_ev)) if spec.exposure_ev else 0.0,
            "white_balance": (wb / wb.mean()).tolist(),
            "gamma": float(max(0.5, 1.0 + rng.normal(0, spec.gamma))) if spec.gamma else 1.0,
            "vignette": spec.vignette, "blur_sigma_px": float(rng.uniform(*spec.blur_sigma)),
            "motion_blur_px": float(rng.uniform(*spec.motion_blur_px)),
            "motion_angle_rad": float(rng.uniform(-np.pi, np.pi)),
            "noise_sigma": float(rng.uniform(*spec.noise_sigma)),
            "jpeg_quality": int(rng.integers(spec.jpeg_quality[0], spec.jpeg_quality[1] + 1))}


def degrade(image: np.ndarray, params: dict, rng: np.random.Generator) -> np.ndarray:
    """Apply ``appearance_params`` to a rendered query (H, W, 3) uint8 -> uint8; ``rng`` draws the sensor noise.
    JPEG compression happens when the image is written, at ``params['jpeg_quality']``."""
    img = image.astype(np.float32) / 255.0
    gain = np.float32(2.0 ** params["exposure_ev"]) * np.asarray(params["white_balance"], np.float32)
    img = np.clip(img * gain, 0, 1) ** np.float32(params["gamma"])
    if params["vignette"]:
        h, w = img.shape[:2]
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        img *= (1.0 - params["vignette"] * r2)[..., None]
    if params["blur_sigma_px"] > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), params["blur_sigma_px"])
    motion = params["motion_blur_px"]
    if motion >= 1.0:
        k = int(np.ceil(motion)) | 1
        kernel = np.zeros((k, k), np.float32)
        c, a = k // 2, params["motion_angle_rad"]
        for s in np.linspace(-motion / 2, motion / 2, 4 * k):
            kernel[int(round(c + s * np.sin(a))), int(round(c + s * np.cos(a)))] += 1
        img = cv2.filter2D(img, -1, kernel / kernel.sum())
    sigma = params["noise_sigma"] / 255.0
    if sigma > 0:
        # Shot + read noise: the variance grows with brightness.
        img = img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(sigma) * np.sqrt(0.3 + img)
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
