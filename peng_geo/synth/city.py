"""Assembling a renderable synthetic city: layout -> textures -> atlas -> scenes (reference and query time) and
the orthographic image the satellite tiles are cut from."""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import cv2
import numpy as np

from peng_geo.graph.model import CityGraph
from peng_geo.synth.layout import CAMERA_HEIGHT_M, Building, CityLayout, LayoutOptions, Vehicle, build_layout
from peng_geo.synth.render import Ortho, Scene, Walls, walls_from_footprints
from peng_geo.synth.textures import (GroundRaster, TextureAtlas, _Canvas, facade_style, facade_texture,
                                     ground_raster, sky_texture, vehicle_texture)


@dataclass(frozen=True)
class TextureOptions:
    """Texel densities (texels per metre) and lighting. Front walls are seen closest and get the most detail."""

    front_density: float = 10.0
    side_density: float = 5.0
    vehicle_density: float = 20.0
    ground_density: float = 8.0
    sun_azimuth_deg: float = 150.0
    sun_elevation_deg: float = 52.0


@dataclass
class CityModel:
    """A renderable city. ``scene_ref`` holds the vehicles present when the references were captured,
    ``scene_query`` those present at query time (moved, removed, added: see ``queries.Difficulty``)."""

    layout: CityLayout
    atlas: TextureAtlas
    scene_ref: Scene
    scene_query: Scene
    ortho: Ortho
    options: TextureOptions
    timings: dict


def _sun_shade(sun_azimuth_deg: float, sun_elevation_deg: float):
    """Lambertian shading of vertical walls by the sun plus sky ambient: (S, 2) outward normals -> (S,)."""
    sa = np.radians(sun_azimuth_deg)
    sun_h = np.array([np.sin(sa), np.cos(sa)]) * np.cos(np.radians(sun_elevation_deg))

    def shade(normals: np.ndarray) -> np.ndarray:
        return 0.62 + 0.5 * np.clip(normals @ sun_h, 0, None)

    return shade


def _building_walls(layout: CityLayout, atlas: TextureAtlas, opt: TextureOptions) -> Walls:
    fps, heights, texs = [], [], []
    for b in layout.buildings:
        rng = np.random.default_rng(np.random.SeedSequence([layout.seed, 3, b.seed]))
        style = facade_style(b, rng)
        ids = []
        for k in range(4):
            length = float(np.linalg.norm(b.footprint[(k + 1) % 4] - b.footprint[k]))
            front = k == b.front
            dens = opt.front_density if front else opt.side_density
            img = facade_texture(style, length, b.height_m, dens, front, rng)
            ids.append(atlas.add(img, dens))
        fps.append(b.footprint)
        heights.append(b.height_m)
        texs.append(ids)
    return walls_from_footprints(fps, heights, texs, _sun_shade(opt.sun_azimuth_deg, opt.sun_elevation_deg))


def _vehicle_walls(layout: CityLayout, vehicles: list[Vehicle], atlas: TextureAtlas,
                   opt: TextureOptions) -> tuple[Walls, np.ndarray]:
    """Walls of ``vehicles`` (owner ids 0.. in list order, indexing the centres returned beside them)."""
    if not vehicles:
        empty = np.zeros((0, 2))
        return Walls(empty, empty, empty, np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.float32),
                     np.zeros(0, np.int64), np.zeros((0, 3), np.float32)), np.zeros((0, 2))
    fps, heights, texs, roofs = [], [], [], []
    for v in vehicles:
        rng = np.random.default_rng(np.random.SeedSequence([layout.seed, 4, v.seed]))
        ids = []
        for k in range(4):
            length = float(np.linalg.norm(v.footprint[(k + 1) % 4] - v.footprint[k]))
            ids.append(atlas.add(vehicle_texture(v, length, opt.vehicle_density, rng), opt.vehicle_density))
        fps.append(v.footprint)
        heights.append(v.height_m)
        texs.append(ids)
        roofs.append(tuple(np.clip(np.asarray(v.colour) * 1.08 + 0.03, 0, 1)))
    walls = walls_from_footprints(fps, heights, texs, _sun_shade(opt.sun_azimuth_deg, opt.sun_elevation_deg),
                                  list(range(len(vehicles))), roofs)
    return walls, np.array([fp.mean(axis=0) for fp in fps])


def _draw_roof(img: np.ndarray, cv: _Canvas, b: Building, seed: int, m_per_px: float) -> None:
    """One building's roof in the orthophoto: a flat tone, a parapet inside the footprint, rooftop units and, on
    some tall buildings, a water tank."""
    brng = np.random.default_rng(np.random.SeedSequence([seed, 6, b.seed]))
    tone = brng.choice([np.array([0.42, 0.42, 0.43]), np.array([0.25, 0.25, 0.27]), np.array([0.6, 0.58, 0.55]),
                        np.array([0.5, 0.45, 0.4]), np.array([0.35, 0.45, 0.35])])
    tone = tone * brng.uniform(0.85, 1.15)
    cv.fill_convex(img, b.footprint, np.clip(tone * 255, 0, 255))
    # The parapet is drawn inside the footprint (a line centred on the edge would make the roof too big).
    c = b.footprint.mean(axis=0)
    inner = c + (b.footprint - c) * (1.0 - 0.35 / max(0.5 * float(np.min(np.ptp(b.footprint, axis=0))), 1.0))
    cv2.polylines(img, [cv.px(inner).reshape(-1, 1, 2)], True,
                  tuple(int(x) for x in np.clip(tone * 170, 0, 255)), max(1, int(round(0.4 / m_per_px))),
                  cv2.LINE_AA, cv.SHIFT)
    u = (b.footprint[1] - b.footprint[0]) / max(np.linalg.norm(b.footprint[1] - b.footprint[0]), 1e-9)
    n = np.array([-u[1], u[0]])
    dims = np.ptp(b.footprint @ np.stack([u, n], 1), axis=0)      # roof extent along u and n
    small = float(min(dims))
    for _ in range(int(brng.integers(0, 5))):        # rooftop units, kept inside the parapet
        a, bb = brng.uniform(0.6, 2.0), brng.uniform(0.6, 1.5)
        a, bb = min(a, 0.2 * dims[0]), min(bb, 0.2 * dims[1])
        p = c + u * brng.uniform(-1, 1) * (dims[0] / 2 - a - 0.5) + n * brng.uniform(-1, 1) * (dims[1] / 2 - bb - 0.5)
        box = np.stack([p - u * a - n * bb, p + u * a - n * bb, p + u * a + n * bb, p - u * a + n * bb])
        cv.fill_convex(img, box, np.clip(tone * 255 * brng.uniform(1.2, 1.6), 0, 255))
    if b.height_m > 15 and small > 8 and brng.random() < 0.3:      # a water tank on its stand
        r = min(2.2, 0.3 * small)
        tank = cv.px(c + u * brng.uniform(-1, 1) * (dims[0] / 2 - r - 0.5))[0]
        cv2.circle(img, tuple(tank), int(r / m_per_px * (1 << cv.SHIFT)), (96, 70, 52), -1, cv2.LINE_AA,
                   cv.SHIFT)


def build_ortho(layout: CityLayout, ground: GroundRaster, vehicles: list[Vehicle], m_per_px: float = 0.2) -> Ortho:
    """The top-down view: ground resampled to ``m_per_px``, parked cars, then roofs from the lowest building up
    (taller roofs cover lower ones, as an orthographic view would), each with parapet, rooftop units and a water tank
    on some, then a little blur and grain as aerial imagery has."""
    rng = np.random.default_rng(np.random.SeedSequence([layout.seed, 5]))
    gh, gw = ground.image.shape[:2]
    extent_x, extent_y = gw / ground.density, gh / ground.density
    w, h = int(round(extent_x / m_per_px)), int(round(extent_y / m_per_px))
    img = cv2.resize(ground.image, (w, h), interpolation=cv2.INTER_AREA)
    rect = (ground.rect[0], ground.rect[3] - extent_y, ground.rect[0] + extent_x, ground.rect[3])
    cv = _Canvas(rect, w / extent_x)
    for v in vehicles:
        cv.fill_convex(img, v.footprint, np.asarray(v.colour) * 255)
        c = v.footprint.mean(axis=0)
        cv.fill_convex(img, c + (v.footprint - c) * 0.45, np.asarray(v.colour) * 200)
    for b in sorted(layout.buildings, key=lambda b: b.height_m):
        _draw_roof(img, cv, b, layout.seed, m_per_px)
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    noise = rng.normal(0, 3.0, img.shape[:2]).astype(np.float32)[..., None]
    img = np.clip(img.astype(np.float32) + noise, 0, 255).astype(np.uint8)
    return Ortho(image=img, rect=rect, m_per_px=extent_x / w)


def build_city(graph: CityGraph, seed: int, query_vehicles_fn=None, layout_options: LayoutOptions | None = None,
               texture_options: TextureOptions | None = None, query_sky_seed: int | None = None,
               cloudiness: float = 0.35, query_sun_shift_deg: float = 0.0) -> CityModel:
    """Build the renderable city for ``graph``. ``query_vehicles_fn(layout, rng) -> list[Vehicle]`` gives the
    query-time vehicles (default: the reference ones); ``query_sky_seed`` a different sky for queries."""
    timings = {}
    t0 = time.perf_counter()
    opt = texture_options or TextureOptions()
    layout = build_layout(graph, seed, layout_options)
    timings["layout_s"] = time.perf_counter() - t0
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7]))
    q_vehicles = query_vehicles_fn(layout, rng) if query_vehicles_fn else list(layout.vehicles)
    t0 = time.perf_counter()
    atlas = TextureAtlas()
    bwalls = _building_walls(layout, atlas, opt)
    timings["facades_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    ref_walls, ref_centres = _vehicle_walls(layout, layout.vehicles, atlas, opt)
    q_walls, q_centres = _vehicle_walls(layout, q_vehicles, atlas, opt)
    ground = ground_raster(layout, opt.ground_density, opt.sun_azimuth_deg, opt.sun_elevation_deg)
    ground_id = atlas.add(ground.image, ground.density)
    sky_ref = atlas.add(sky_texture(np.random.default_rng(np.random.SeedSequence([int(seed), 8])),
                                    opt.sun_azimuth_deg, opt.sun_elevation_deg, cloudiness))
    sky_q = sky_ref if query_sky_seed is None else atlas.add(sky_texture(
        np.random.default_rng(np.random.SeedSequence([int(seed), 9, int(query_sky_seed)])), opt.sun_azimuth_deg,
        opt.sun_elevation_deg, min(0.9, cloudiness + 0.25)))
    timings["ground_sky_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    ortho = build_ortho(layout, ground, layout.vehicles)
    atlas.freeze()
    timings["ortho_atlas_s"] = time.perf_counter() - t0
    common = dict(atlas=atlas, ground_tex=ground_id, ground_rect=_ground_rect(ground), camera_height=CAMERA_HEIGHT_M)
    scene_ref = Scene(walls=Walls.concat([bwalls, ref_walls]), sky_tex=sky_ref, vehicle_centres=ref_centres, **common)
    q_shade = _sun_shade(opt.sun_azimuth_deg + query_sun_shift_deg, opt.sun_elevation_deg)
    bwalls_q = dataclasses.replace(bwalls, shade=q_shade(bwalls.normal).astype(np.float32))
    q_walls = dataclasses.replace(q_walls, shade=q_shade(q_walls.normal).astype(np.float32))
    scene_q = Scene(walls=Walls.concat([bwalls_q, q_walls]), sky_tex=sky_q, vehicle_centres=q_centres, **common)
    timings["atlas_mb"] = atlas.nbytes / 2**20
    return CityModel(layout=layout, atlas=atlas, scene_ref=scene_ref, scene_query=scene_q, ortho=ortho,
                     options=opt, timings=timings)


def _ground_rect(ground: GroundRaster) -> tuple[float, float, float, float]:
    """The exact area the ground raster's texels cover (its size is whole texels)."""
    h, w = ground.image.shape[:2]
    x0, y1 = ground.rect[0], ground.rect[3]
    return (x0, y1 - h / ground.density, x0 + w / ground.density, y1)
