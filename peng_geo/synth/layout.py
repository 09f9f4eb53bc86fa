"""City layout on any :class:`~peng_geo.graph.CityGraph`: road corridors (carriageway + sidewalks), building
footprints along every block face, and parked vehicles.

Everything is in the graph's local frame (x east, y north, metres). Buildings are vertical extrusions of convex
quadrilateral footprints (counter-clockwise), which is what the column ray-caster in :mod:`peng_geo.synth.render`
needs. The layout is a pure function of (graph, seed, options): the same inputs give the same city.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree

from peng_geo.geo import angle_diff_deg
from peng_geo.graph.model import CityGraph, polyline_lengths

CAMERA_HEIGHT_M = 2.5  # StreetLearn-like capture rig height above the road surface


@dataclass(frozen=True)
class LayoutOptions:
    """Knobs of the layout. Widths in metres; heights are drawn from a Manhattan-like mixture clipped to
    ``[min_height_m, max_height_m]``."""

    street_width_m: float = 12.0      # carriageway of a minor street (two lanes + parking)
    avenue_width_m: float = 18.0      # carriageway of a major road
    sidewalk_m: float = 3.5
    min_height_m: float = 5.0
    max_height_m: float = 80.0
    frontage_m: tuple[float, float] = (7.0, 28.0)
    depth_m: tuple[float, float] = (12.0, 28.0)
    gap_probability: float = 0.15     # an alley or gap after a building
    parked_car_density: float = 0.55  # fraction of the kerb occupied by parked cars


@dataclass(frozen=True)
class Road:
    """One graph edge as a road corridor: centreline ``shape_xy`` (M, 2), carriageway width, sidewalk width."""

    edge: int
    shape_xy: np.ndarray = field(repr=False)
    width_m: float
    sidewalk_m: float
    major: bool

    @property
    def setback_m(self) -> float:
        """Distance from the centreline to the building line (kerb + sidewalk)."""
        return self.width_m / 2.0 + self.sidewalk_m


@dataclass(frozen=True)
class Building:
    """A vertical extrusion of ``footprint`` (4, 2), counter-clockwise, to ``height_m``. ``front`` is the index k of
    the wall footprint[k] -> footprint[k+1] that faces the street; ``style`` picks a facade family; ``seed`` makes
    its textures unique."""

    index: int
    footprint: np.ndarray = field(repr=False)
    height_m: float
    front: int
    style: int
    seed: int


@dataclass(frozen=True)
class Vehicle:
    """A box (4, 2) counter-clockwise footprint, ``height_m`` tall, body colour RGB in [0, 1]."""

    index: int
    footprint: np.ndarray = field(repr=False)
    height_m: float
    colour: tuple[float, float, float]
    seed: int


@dataclass(frozen=True)
class CityLayout:
    """The static city (roads, buildings) plus the vehicles present when the references were captured."""

    graph: CityGraph
    roads: list[Road]
    buildings: list[Building]
    vehicles: list[Vehicle]
    bounds: tuple[float, float, float, float]   # xmin, ymin, xmax, ymax of everything, metres
    options: LayoutOptions
    seed: int


# ---------------------------------------------------------------------------------------------------- roads
def _is_major(graph: CityGraph, edge_index: int, rng: np.random.Generator) -> bool:
    """Grid graphs: roads along the grid's long axis are avenues. Other graphs: a deterministic random third."""
    meta = graph.metadata
    e = graph.edges[edge_index]
    if meta.get("source") == "grid":
        along = float(angle_diff_deg(e.bearing_u_deg, float(meta.get("rotation_deg", 0.0))))
        return min(along, 180.0 - along) < 45.0
    return bool(rng.random() < 0.3)


def build_roads(graph: CityGraph, options: LayoutOptions, rng: np.random.Generator) -> list[Road]:
    """One road corridor per edge, index-aligned with ``graph.edges``."""
    roads = []
    for e in graph.edges:
        major = _is_major(graph, e.index, rng)
        width = options.avenue_width_m if major else options.street_width_m
        roads.append(Road(edge=e.index, shape_xy=np.asarray(e.shape_xy, float), width_m=width,
                          sidewalk_m=options.sidewalk_m + (0.5 if major else 0.0), major=major))
    return roads


class _Corridors:
    """Fast 'does this point lie inside any road corridor?' test: road centrelines sampled every 0.5 m in a KD-tree,
    each sample carrying its road's setback."""

    def __init__(self, roads: list[Road]) -> None:
        pts, setback = [], []
        for r in roads:
            cum = polyline_lengths(r.shape_xy)
            s = np.arange(0.0, cum[-1] + 0.25, 0.5)
            pts.append(np.stack([np.interp(s, cum, r.shape_xy[:, 0]), np.interp(s, cum, r.shape_xy[:, 1])], 1))
            setback.append(np.full(len(s), r.setback_m))
        self.points = np.concatenate(pts)
        self.setback = np.concatenate(setback)
        self.max_setback = float(self.setback.max())
        self.tree = cKDTree(self.points)

    def intrudes(self, pts: np.ndarray, tolerance_m: float = 0.3) -> bool:
        """True when any of ``pts`` (N, 2) lies closer to a centreline than that road's setback (minus tolerance)."""
        d, i = self.tree.query(pts, k=8, distance_upper_bound=self.max_setback)
        ok = np.isfinite(d)
        return bool(np.any(d[ok] < self.setback[i[ok]] - tolerance_m))


# ---------------------------------------------------------------------------------------------------- buildings
def _sample_height(rng: np.random.Generator, options: LayoutOptions) -> float:
    """Manhattan-like mix: mostly walk-ups and mid-rises, some high-rises, a few towers."""
    r = rng.random()
    if r < 0.12:
        h = rng.uniform(5.0, 10.0)
    elif r < 0.62:
        h = rng.uniform(10.0, 28.0)
    elif r < 0.9:
        h = rng.uniform(28.0, 50.0)
    else:
        h = rng.uniform(50.0, 80.0)
    return float(np.clip(h, options.min_height_m, options.max_height_m))


def _footprint_samples(fp: np.ndarray, step_m: float = 1.0) -> np.ndarray:
    """Points on the boundary and the interior of a quadrilateral footprint (4, 2) -> (N, 2)."""
    a, b, d = fp[0], fp[1], fp[3]
    nu = max(int(np.ceil(np.linalg.norm(b - a) / step_m)), 1)
    nv = max(int(np.ceil(np.linalg.norm(d - a) / step_m)), 1)
    u, v = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1))
    # Bilinear patch over the quad (exact for the rectangles we build).
    c = fp[2]
    pts = ((1 - u) * (1 - v))[..., None] * a + (u * (1 - v))[..., None] * b + (u * v)[..., None] * c \
        + ((1 - u) * v)[..., None] * d
    return pts.reshape(-1, 2)


def _ccw(fp: np.ndarray) -> tuple[np.ndarray, bool]:
    """Return the footprint counter-clockwise and whether it was reversed."""
    x, y = fp[:, 0], fp[:, 1]
    area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    return (fp[::-1].copy(), True) if area < 0 else (fp, False)


def _junction_trim(graph: CityGraph, roads: list[Road]) -> np.ndarray:
    """Per node: the largest setback of the roads meeting there (buildings keep clear of crossing corridors)."""
    trim = np.zeros(graph.num_nodes)
    for r in roads:
        e = graph.edges[r.edge]
        for end in (e.u, e.v):
            trim[end] = max(trim[end], r.setback_m)
    return trim


def _straight_runs(shape: np.ndarray, tolerance_m: float = 1.5) -> np.ndarray:
    """Simplify a road polyline (M, 2) to its straight runs (K, 2) (Douglas-Peucker) so buildings line up along
    long block faces instead of following every GNSS wiggle of a panorama chain."""
    if len(shape) <= 2:
        return shape
    approx = cv2.approxPolyDP(shape.astype(np.float32).reshape(-1, 1, 2), tolerance_m, False)
    return approx.reshape(-1, 2).astype(float)


def build_buildings(graph: CityGraph, roads: list[Road], options: LayoutOptions,
                    rng: np.random.Generator) -> list[Building]:
    """Buildings along both sides of every road, set back to the building line, clear of all road corridors."""
    corridors = _Corridors(roads)
    trim = _junction_trim(graph, roads)
    buildings: list[Building] = []
    for r in roads:
        e = graph.edges[r.edge]
        runs = _straight_runs(r.shape_xy)
        for k in range(len(runs) - 1):
            a, b = runs[k], runs[k + 1]
            length = float(np.linalg.norm(b - a))
            if length < 4.0:
                continue
            u = (b - a) / length
            left = np.array([-u[1], u[0]])
            start = trim[e.u] if k == 0 else 0.0
            end = length - (trim[e.v] if k == len(runs) - 2 else 0.0)
            for side in (1.0, -1.0):
                _fill_block_face(buildings, a, u, left * side, start, end, r.setback_m, options, rng, corridors)
    return buildings


def _fill_block_face(out: list[Building], a: np.ndarray, u: np.ndarray, n: np.ndarray, start: float, end: float,
                     setback: float, options: LayoutOptions, rng: np.random.Generator, corridors: _Corridors) -> None:
    """Walk one block face from ``start`` to ``end`` metres along direction ``u`` from ``a``, placing buildings
    whose fronts stand ``setback`` metres out along the normal ``n`` (pointing away from the road)."""
    pos = start
    while end - pos >= 4.0:
        w = min(float(rng.uniform(*options.frontage_m)), end - pos)
        if end - pos - w < 4.0:          # do not leave a sliver: take the rest of the face
            w = end - pos
        depth = float(rng.uniform(*options.depth_m))
        recess = float(rng.uniform(2.0, 5.0)) if rng.random() < 0.06 else float(rng.uniform(0.0, 0.3))
        height = _sample_height(rng, options)
        style, seed = int(rng.integers(0, 1 << 16)), int(rng.integers(0, 1 << 31))
        for attempt_depth in (depth, min(depth, 9.0)):
            p0 = a + u * pos + n * (setback + recess)
            p1 = a + u * (pos + w) + n * (setback + recess)
            fp = np.stack([p0, p1, p1 + n * attempt_depth, p0 + n * attempt_depth])
            if not corridors.intrudes(_footprint_samples(fp)):
                fp, reversed_ = _ccw(fp)
                # The street-facing wall is p0->p1 in the unreversed order; after reversal it is index 2 (p1->p0).
                out.append(Building(index=len(out), footprint=fp, height_m=height, front=2 if reversed_ else 0,
                                    style=style, seed=seed))
                break
        pos += w
        if rng.random() < options.gap_probability:
            pos += float(rng.uniform(1.5, 6.0))


# ---------------------------------------------------------------------------------------------------- vehicles
_CAR_COLOURS = np.array([[0.92, 0.92, 0.9], [0.1, 0.1, 0.11], [0.55, 0.56, 0.58], [0.72, 0.73, 0.75],
                         [0.55, 0.08, 0.07], [0.1, 0.18, 0.4], [0.95, 0.78, 0.1], [0.2, 0.3, 0.22],
                         [0.35, 0.22, 0.15]])


def random_vehicle(index: int, centre: np.ndarray, heading_u: np.ndarray, rng: np.random.Generator,
                   length: float | None = None) -> Vehicle:
    """A car (sometimes a van) centred at ``centre`` (2,) with its long axis along unit vector ``heading_u``."""
    van = rng.random() < 0.12
    length = length if length is not None else float(rng.uniform(5.2, 6.0) if van else rng.uniform(4.1, 4.9))
    width = float(rng.uniform(1.9, 2.1) if van else rng.uniform(1.75, 1.9))
    height = float(rng.uniform(2.0, 2.3) if van else rng.uniform(1.4, 1.65))
    n = np.array([-heading_u[1], heading_u[0]])
    hl, hw = length / 2.0, width / 2.0
    fp = np.stack([centre - heading_u * hl - n * hw, centre + heading_u * hl - n * hw,
                   centre + heading_u * hl + n * hw, centre - heading_u * hl + n * hw])
    fp, _ = _ccw(fp)
    colour = _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))] * rng.uniform(0.85, 1.1)
    return Vehicle(index=index, footprint=fp, height_m=height, colour=tuple(np.clip(colour, 0, 1).tolist()),
                   seed=int(rng.integers(0, 1 << 31)))


def kerb_slots(roads: list[Road], graph: CityGraph, clearance_m: float = 14.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Parking stretches along every kerb: (start point (2,), direction (2,), length) as (origin, u*length) pairs,
    ``clearance_m`` clear of each junction (crosswalks, turning space)."""
    out = []
    for r in roads:
        runs = _straight_runs(r.shape_xy)
        for k in range(len(runs) - 1):
            a, b = runs[k], runs[k + 1]
            length = float(np.linalg.norm(b - a))
            s0 = clearance_m if k == 0 else 2.0
            s1 = length - (clearance_m if k == len(runs) - 2 else 2.0)
            if s1 - s0 < 6.0:
                continue
            u = (b - a) / length
            left = np.array([-u[1], u[0]])
            lateral = r.width_m / 2.0 - 1.15
            for side in (1.0, -1.0):
                out.append((a + u * s0 + left * side * lateral, u * (s1 - s0)))
    return out


def park_vehicles(slots: list[tuple[np.ndarray, np.ndarray]], density: float, rng: np.random.Generator,
                  start_index: int = 0) -> list[Vehicle]:
    """Fill kerb stretches with parked cars, bumper gaps drawn so that about ``density`` of the kerb is used."""
    vehicles: list[Vehicle] = []
    for origin, span in slots:
        length = float(np.linalg.norm(span))
        u = span / length
        pos = float(rng.uniform(0.0, 4.0))
        while pos < length - 5.0:
            if rng.random() < density:
                v = random_vehicle(start_index + len(vehicles), origin + u * (pos + 2.5), u * rng.choice([1, -1]),
                                   rng)
                vehicles.append(v)
                pos += 5.0 + float(rng.uniform(0.6, 2.5))
            else:
                pos += float(rng.uniform(3.0, 12.0))
    return vehicles


# ---------------------------------------------------------------------------------------------------- city
def build_layout(graph: CityGraph, seed: int, options: LayoutOptions | None = None) -> CityLayout:
    """Roads, buildings and reference-time parked vehicles for ``graph``; deterministic in ``seed``."""
    options = options or LayoutOptions()
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 1]))
    roads = build_roads(graph, options, rng)
    buildings = build_buildings(graph, roads, options, rng)
    vehicles = park_vehicles(kerb_slots(roads, graph), options.parked_car_density, rng)
    pts = [graph.xy] + [b.footprint for b in buildings]
    allp = np.concatenate(pts)
    bounds = (float(allp[:, 0].min()), float(allp[:, 1].min()), float(allp[:, 0].max()), float(allp[:, 1].max()))
    return CityLayout(graph=graph, roads=roads, buildings=buildings, vehicles=vehicles, bounds=bounds,
                      options=options, seed=int(seed))
