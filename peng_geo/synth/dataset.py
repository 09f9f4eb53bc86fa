"""The synthetic city on disk: generation (resumable, parallel) and loading.

Folder layout::

    OUT/synth.json          the generation config (preset, seed, difficulty, FOV, sizes); a rerun must match it
    OUT/graph.json          the city graph as a user receives it: node positions and yaws carry the reference
                            metadata errors of the difficulty (exact for easy); street/satellite image paths
    OUT/manifest.json       exact ground truth of every image (see below); written last: its presence means done
    OUT/panoramas/<id>.jpg  equirectangular street panoramas at every node (StreetLearn yaw convention)
    OUT/photos/<id>.jpg     with ``reference_photos``: the node's street image, one perspective photo cropped from
                            a panorama at the node (``peng_geo.synth.photos``); the panoramas stay as truth-side
                            files unless ``PhotoOptions(keep_panoramas=False)``, graph.json names the photos
    OUT/satellite/<id>.jpg  north-up orthographic tiles, 0.2 m/px, 250 px = 50 m, centred on the *stored* position
    OUT/orthophoto.tif      the whole city's orthophoto the tiles are cut from (0.2 m/px, north up, RGB, tiled
                            JPEG-in-GeoTIFF), georeferenced in the city's LocalFrame as a projection
                            (``peng_geo.refine.orthophoto.frame_crs``: ellipsoidal orthographic on the frame origin)
    OUT/queries/<qid>.jpg   perspective query images
    OUT/drives/<did>/<fid>.jpg  with ``n_drives``: the frames of each drive (``peng_geo.synth.drives``), e.g.
                            ``drives/d000/d000_f0000.jpg``; a frame marked ``corrupt`` is cut short on purpose
    OUT/drives/<did>/odometry.csv  its readings (odometry, compass) as ``peng_geo.sequential.read_sequence`` reads them

Manifest: for every node its true lat/lon, yaw, camera pose in the local frame (``R``, ``t`` world-to-camera with
``camera_rotation(yaw)``; ``xyz`` the centre, z = camera height), the stored (noisy) metadata and the satellite tile's
centre; for every query its lat/lon, yaw, pose, intrinsics, edge index, metres along the edge from its u end and the
lateral offset, plus the appearance change drawn for it.

With ``reference_photos`` each node entry describes its photo instead: ``image`` (the photo), ``yaw_deg``,
``pitch_deg``, ``roll_deg`` and ``R``, ``t``, ``xyz`` of the photo's true pose (``R = camera_rotation(yaw, pitch,
roll)``), ``camera`` (fx, fy, cx, cy, width, height), ``photo`` (the road direction it was drawn against, its offset,
whether it faces the side of the road, its FOV), ``pano_yaw_deg`` (the panorama file's centre column), the stored
pitch/roll beside lat/lon/yaw under ``stored`` and their errors under ``error``. With a difficulty that flips stored
headings (``phone``) each node entry also says ``heading_flipped`` (true: the stored yaw is the true one + 180 deg
+ the compass error; ``error.yaw_deg`` is then near +-180).

The manifest's ``orthophoto`` entry records the GeoTIFF's file, size, CRS and transform.

With drives (``n_drives`` > 0, else neither key exists) ``synth.json`` holds ``drive_options`` (count, length) and
the manifest a ``drives`` list: per drive its ``id``, ``route`` (edge indices in driving order), ``route_forward``,
``length_m``, ``frame_rate_hz``, ``odometry_model`` (the noise sigmas, :class:`~peng_geo.synth.drives.OdometryModel`),
``compass_sigma_deg``, ``odometry_csv`` (the readings' CSV), ``stop_s`` (when it stood), ``truth`` (the drive's drawn
odometry scale error and gyro bias: for evaluation, not for a filter) and ``frames``: per frame ``id``, ``image``,
``time_s``, lat/lon, ``yaw_deg``, the pose (``xyz``, ``R``, ``t`` as queries), ``camera``, ``edge``, ``along_m``,
``lateral_m``, ``forward``, ``odometry`` (None for the first frame, else the noisy ``distance_m`` and
``yaw_change_deg`` since the previous frame), ``true_motion`` (the exact ones), ``compass_deg``,
``compass_sigma_deg``, ``bad`` (None, ``blur``, ``occlusion`` or ``corrupt``), ``bad_params`` and ``appearance``.

Every file is written atomically (temp file + rename), so a crash never leaves a corrupt image and a rerun skips the
images that exist (and the orthophoto when it opens and its last block decodes). Images are deterministic functions
of (config, image id): any worker count gives identical bytes.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import re
import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from peng_geo.errors import OutsidePathError, QueryError, SolverInputError, SynthError
from peng_geo.fileio import atomic_write_bytes, atomic_write_json, resolve_inside
from peng_geo.geo import LocalFrame, wrap_deg
from peng_geo.graph.camera import NodeCamera
from peng_geo.graph.io import load_graph, save_graph
from peng_geo.graph.model import CityGraph
from peng_geo.imagery import camera_rotation, load_image, save_image
from peng_geo.odometry import Odometry
from peng_geo.synth.city import CityModel, TextureOptions, build_city
from peng_geo.synth.drives import (COMPASS_SIGMA_DEG, ODOMETRY_CSV, DrivePlan, FramePlan, OdometryModel,
                                   corrupt_frame_complete, drive_entry, frame_file_bytes, odometry_csv, plan_drives,
                                   render_frame)
from peng_geo.synth.layout import CAMERA_HEIGHT_M, build_layout
from peng_geo.synth.noise import heading_flips, metadata_errors, pass_metadata_errors
from peng_geo.synth.photos import (PhotoOptions, RefPhoto, capture_passes, plan_reference_photos,
                                   render_reference_photo)
from peng_geo.synth.queries import (Difficulty, QueryPlacement, appearance_params, degrade, difficulty,
                                    place_queries, query_vehicles)
from peng_geo.synth.render import Ortho, render_panorama, render_perspective, render_satellite
from solvers import Camera, Pose

FORMAT = "peng-geo-synth/1"
SAT_SIZE_PX, SAT_M_PER_PX = 250, 0.2
PANO_JPEG_QUALITY, SAT_JPEG_QUALITY, PHOTO_JPEG_QUALITY = 90, 92, 92
ORTHOPHOTO_FILE = "orthophoto.tif"
EXCLUDE_VEHICLES_M = 3.5       # no car may stand where a query camera is


# ---------------------------------------------------------------------------------------------------- presets
@dataclass(frozen=True)
class Preset:
    """A named city: how to build its graph, how many queries, image sizes, texture options."""

    name: str
    graph: Callable[[Path | None, float | None], CityGraph]   # (data root, node spacing in metres or None: its own)
    n_queries: int
    pano_size: tuple[int, int] = (1664, 832)
    query_size: tuple[int, int] = (640, 480)
    textures: TextureOptions = field(default_factory=TextureOptions)
    description: str = ""
    # Reference photos (``reference_photos``): (width, height), a phone photo downsized to 1024 px as SfM pipelines
    # do (hloc's default); and the node spacing of a photo city, one photo every 5 m (what street-level captures
    # take; the panoramas' 10 m left the photos facing one way 20 m apart). None: the graph's own spacing.
    photo_size: tuple[int, int] = (1024, 768)
    photo_spacing_m: float | None = 5.0


def _grid(bx: int, by: int, size: tuple[float, float]):
    def build(_root: Path | None, spacing_m: float | None = None) -> CityGraph:
        from peng_geo.graph import build_grid_graph
        return build_grid_graph(bx, by, size, rotation_deg=29.0, secondary_spacing_m=spacing_m or 10.0)
    return build


# Midtown Manhattan around Times Square: a 1.2 km x 1.2 km box of the Touchdown graph.
MANHATTAN_BBOX = (40.7525, -73.9935, 40.7633, -73.9793)   # lat_min, lon_min, lat_max, lon_max


def _manhattan(root: Path | None, spacing_m: float | None = None) -> CityGraph:
    from peng_geo.graph import build_from_panos
    if spacing_m is not None:
        raise SynthError("the manhattan preset's nodes are the Touchdown panoramas; their spacing cannot be chosen")
    folder = (root or _default_data_root()) / "manhattan-touchdown"
    if not (folder / "nodes.txt").is_file():
        raise SynthError(f"the manhattan preset needs the Touchdown graph at {folder} (nodes.txt, links.txt); pass "
                         "--data-root pointing at the folder that holds manhattan-touchdown/")
    return crop_graph(build_from_panos(folder), MANHATTAN_BBOX)


def _default_data_root() -> Path:
    env = os.environ.get("PENG_GEO_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2].parent / "shared" / "data"


def crop_graph(graph: CityGraph, bbox: tuple[float, float, float, float]) -> CityGraph:
    """The edges of ``graph`` lying wholly inside ``bbox`` (lat_min, lon_min, lat_max, lon_max) as a new graph."""
    inside = (graph.lat >= bbox[0]) & (graph.lat <= bbox[2]) & (graph.lon >= bbox[1]) & (graph.lon <= bbox[3])
    chains = [[e.u, *e.secondary, e.v] for e in graph.edges
              if e.u != e.v and inside[[e.u, *e.secondary, e.v]].all()]
    if not chains:
        raise SynthError(f"no edge of the graph lies inside the box {bbox}")
    used = sorted({i for c in chains for i in c})
    new = {old: k for k, old in enumerate(used)}
    return CityGraph.from_chains(node_ids=[graph.node_ids[i] for i in used], lat=graph.lat[used],
                                 lon=graph.lon[used], chains=[[new[i] for i in c] for c in chains],
                                 yaw_deg=graph.yaw_deg[used],
                                 metadata={**graph.metadata, "crop_bbox": list(bbox)})


PRESETS = {
    "tiny": Preset("tiny", _grid(2, 2, (70.0, 50.0)), 12, pano_size=(1024, 512),
                   description="2 x 2 blocks (70 m x 50 m), 69 nodes, 12 queries, 1024x512 panoramas: for tests"),
    "demo": Preset("demo", _grid(5, 4, (120.0, 80.0)), 200,
                   description="5 x 4 blocks (120 m x 80 m), 4.9 km of streets, 473 nodes, 200 queries"),
    "manhattan": Preset("manhattan", _manhattan, 500, textures=TextureOptions(ground_density=5.0),
                        photo_spacing_m=None, description="a 1.2 km box of the real Touchdown graph around Times Square"),
}


# ---------------------------------------------------------------------------------------------------- plan
@dataclass
class Plan:
    """Everything needed to write the data set, computed without rendering (cheap, deterministic)."""

    config: dict
    graph: CityGraph                 # ground truth (yaws: the panoramas'; in photo mode the photos' are in photos)
    stored: CityGraph                # what graph.json holds
    spec: Difficulty
    preset: Preset
    queries: list[QueryPlacement]
    appearance: list[dict]
    query_camera: Camera
    errors_xy: np.ndarray
    errors_yaw: np.ndarray           # stored - true heading, degrees (a flipped heading's error is near +-180)
    photos: list[RefPhoto] | None = None          # reference photo mode: one per node (true camera)
    photo_options: PhotoOptions | None = None     # resolved
    heading_flipped: np.ndarray | None = None     # (N,) bool, difficulties that flip headings (phone) only
    drives: list[DrivePlan] = field(default_factory=list)   # ``n_drives``: the drives, their frames

    def tasks(self) -> list[tuple[str, int]]:
        """Every image to write as (kind, index); a drive frame's index is its place in :attr:`frames`."""
        n = self.graph.num_nodes
        panos = [("pano", i) for i in range(n)] if self.keeps_panoramas else []
        photos = [("photo", i) for i in range(n)] if self.photos is not None else []
        return panos + photos + [("sat", i) for i in range(n)] + [("query", k) for k in range(len(self.queries))] \
            + [("frame", k) for k in range(len(self.frames))]

    @cached_property
    def frames(self) -> list[tuple[DrivePlan, FramePlan]]:
        """Every drive frame, drive by drive, as (drive, frame): the flat index of the ``("frame", k)`` tasks."""
        return [(d, f) for d in self.drives for f in d.frames]

    @property
    def keeps_panoramas(self) -> bool:
        return self.photo_options is None or self.photo_options.keep_panoramas

    def pano_file(self, i: int) -> str:
        """The panorama's path relative to the data set folder (the street image unless in photo mode)."""
        return f"panoramas/{_safe(self.graph.node_ids[i])}.jpg"

    def path(self, out: Path, kind: str, i: int) -> Path:
        if kind == "pano":
            return out / self.pano_file(i)
        if kind == "photo":
            return out / self.stored.street_images[i]
        if kind == "sat":
            return out / self.stored.satellite_images[i]
        if kind == "frame":
            return out / self.frames[i][1].image
        return out / "queries" / f"{self.queries[i].id}.jpg"

    def complete(self, out: Path, kind: str, i: int) -> bool:
        """Whether the image of a task is on disk whole (a corrupt drive frame: its planned bytes)."""
        path = self.path(out, kind, i)
        if kind == "frame" and self.frames[i][1].bad == "corrupt":
            return corrupt_frame_complete(path, self.frames[i][1])
        return _complete_jpeg(path)


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def make_plan(preset_name: str, seed: int, difficulty_name: str = "realistic", fov_deg: float = 90.0,
              data_root: Path | None = None, n_queries: int | None = None,
              reference_photos: bool | PhotoOptions = False, n_drives: int = 0,
              drive_length_m: float = 250.0) -> Plan:
    """Graph, noisy metadata, query placements and appearance for a preset; no rendering.

    ``n_drives``: that many drives of ``drive_length_m`` metres each (:mod:`peng_geo.synth.drives`), frames with
    truth, odometry and compass; 0 leaves the plan (and every file) as without drives.

    ``reference_photos`` (True or :class:`~peng_geo.synth.photos.PhotoOptions`): every node's street image is one
    perspective photo with its own random, seeded camera (heading, pitch, roll, FOV, principal point) instead of its
    panorama; graph.json's ``cameras`` column holds its intrinsics, height and (noisy) pitch/roll. The streets are the
    same as without it, with nodes every ``preset.photo_spacing_m`` (a photo every 5 m on the grid presets), so the
    layout's details and the queries are drawn anew. A difficulty of photo cities (``phone``) implies
    ``reference_photos`` (True when it is False), its metadata errors following the capture passes.
    """
    if preset_name not in PRESETS:
        raise SynthError(f"unknown preset {preset_name!r}; choose one of {sorted(PRESETS)}")
    if not 10.0 <= float(fov_deg) <= 150.0:
        raise SynthError(f"query FOV must lie in [10, 150] degrees, got {fov_deg}")
    if n_queries is not None and int(n_queries) < 0:
        raise SynthError(f"the number of queries must be >= 0, got {n_queries}")
    if isinstance(n_drives, bool) or not isinstance(n_drives, (int, np.integer)) or n_drives < 0:
        raise SynthError(f"the number of drives must be an integer >= 0, got {n_drives!r}")
    preset, spec = PRESETS[preset_name], difficulty(difficulty_name)
    if spec.reference_photos and (reference_photos is False or reference_photos is None):
        reference_photos = True       # phone metadata is a photo city's: its errors follow the capture passes
    photo_mode = reference_photos is not False and reference_photos is not None
    graph = preset.graph(data_root, preset.photo_spacing_m if photo_mode else None)
    layout = build_layout(graph, seed)
    n_q = preset.n_queries if n_queries is None else int(n_queries)
    queries = place_queries(graph, layout, n_q, spec, seed)
    appearance = [appearance_params(spec, np.random.default_rng(np.random.SeedSequence([int(seed), 41, k])))
                  for k in range(n_q)]
    dxy, dyaw, flipped = _metadata_errors(graph, spec, seed)
    lat_s, lon_s = graph.frame.to_latlon(graph.xy + dxy)
    ids = [_safe(i) for i in graph.node_ids]
    photos, options = None, None
    if photo_mode:
        if reference_photos is True:
            reference_photos = PhotoOptions()
        if not isinstance(reference_photos, PhotoOptions):
            raise SynthError(f"reference_photos must be True, False or a PhotoOptions, got {reference_photos!r}")
        options = reference_photos.resolved(preset.photo_size, difficulty_name)
        photos = plan_reference_photos(graph, options, seed)
    if photos is None:
        stored = graph.replace_nodes(lat=lat_s, lon=lon_s, yaw_deg=(graph.yaw_deg + dyaw) % 360,
                                     street_images=[f"panoramas/{i}.jpg" for i in ids],
                                     satellite_images=[f"satellite/{i}.jpg" for i in ids])
    else:
        cameras = [NodeCamera(pitch_deg=p.stored_pitch_deg, roll_deg=p.stored_roll_deg, height_m=CAMERA_HEIGHT_M,
                              fx=p.camera.fx, fy=p.camera.fy, cx=p.camera.cx, cy=p.camera.cy,
                              width=p.camera.width, height=p.camera.height) for p in photos]
        stored = graph.replace_nodes(lat=lat_s, lon=lon_s,
                                     yaw_deg=(np.array([p.yaw_deg for p in photos]) + dyaw) % 360,
                                     street_images=[f"photos/{i}.jpg" for i in ids],
                                     satellite_images=[f"satellite/{i}.jpg" for i in ids], cameras=cameras)
    stored.metadata.update({"synthetic": {"preset": preset_name, "seed": int(seed), "difficulty": difficulty_name},
                            "camera_height_m": CAMERA_HEIGHT_M})   # the renderer's: read from the input, not assumed
    config = {"format": FORMAT, "preset": preset_name, "seed": int(seed), "difficulty": difficulty_name,
              "fov_deg": float(fov_deg), "n_queries": n_q, "pano_size": list(preset.pano_size),
              "query_size": list(preset.query_size), "camera_height_m": CAMERA_HEIGHT_M,
              "satellite": {"size_px": SAT_SIZE_PX, "m_per_px": SAT_M_PER_PX}}
    if options is not None:
        stored.metadata["synthetic"]["reference_photos"] = True
        config["reference_photos"] = options.to_dict()
    drives = plan_drives(graph, layout, spec, seed, int(n_drives), drive_length_m)
    if drives:            # only then: a city without drives keeps its synth.json and manifest byte for byte
        config["drive_options"] = {"count": len(drives), "length_m": float(drive_length_m)}
    return Plan(config=config, graph=graph, stored=stored, spec=spec, preset=preset, queries=queries,
                appearance=appearance, query_camera=Camera.from_fov(fov_deg, *preset.query_size),
                errors_xy=dxy, errors_yaw=dyaw, photos=photos, photo_options=options, heading_flipped=flipped,
                drives=drives)


def _metadata_errors(graph: CityGraph, spec: Difficulty, seed: int) -> tuple[np.ndarray, np.ndarray,
                                                                            np.ndarray | None]:
    """The stored metadata's position (N, 2) and heading (N,) errors of ``spec``, and which headings are flipped by
    180 deg ((N,) bool; None for difficulties that flip none)."""
    if not spec.gnss_per_pass:
        dxy, dyaw = metadata_errors(graph, spec.gnss_sigma_m, spec.gnss_corr_m, spec.yaw_sigma_deg, seed)
    else:
        dxy, dyaw = pass_metadata_errors(graph, capture_passes(graph, seed), spec.gnss_sigma_m, spec.gnss_corr_m,
                                         spec.yaw_sigma_deg, spec.yaw_correlation_m, seed)
    if spec.heading_flip_fraction <= 0:
        return dxy, dyaw, None
    flipped = heading_flips(graph.num_nodes, spec.heading_flip_fraction, seed)
    return dxy, np.asarray(wrap_deg(dyaw + 180.0 * flipped)), flipped


def build_city_for(plan: Plan) -> CityModel:
    """The renderable city of a plan (vehicles moved for query time, a new sky when the difficulty says so)."""
    return build_city(plan.graph, plan.config["seed"], query_vehicles_fn=query_vehicles(plan.spec),
                      texture_options=plan.preset.textures,
                      query_sky_seed=1 if plan.spec.sky_change else None,
                      query_sun_shift_deg=plan.spec.sun_shift_deg)


# ---------------------------------------------------------------------------------------------------- rendering
def render_task(plan: Plan, city: CityModel, kind: str, i: int) -> tuple[np.ndarray, int]:
    """Render one image of the plan -> (RGB uint8, JPEG quality)."""
    if kind == "pano":
        w, h = plan.preset.pano_size
        return render_panorama(city.scene_ref, plan.graph.xy[i], float(plan.graph.yaw_deg[i]), w, h).image, \
            PANO_JPEG_QUALITY
    if kind == "photo":
        return render_reference_photo(city.scene_ref, plan.graph.xy[i], plan.photos[i], plan.preset.pano_size,
                                      float(plan.graph.yaw_deg[i]), plan.photo_options.match_resolution).image, \
            PHOTO_JPEG_QUALITY
    if kind == "sat":
        return render_satellite(city.ortho, plan.stored.xy[i], SAT_SIZE_PX, SAT_M_PER_PX), SAT_JPEG_QUALITY
    if kind == "frame":
        drive, frame = plan.frames[i]
        return render_frame(city.scene_query, plan.query_camera, frame, plan.config["seed"], drive.index,
                            EXCLUDE_VEHICLES_M), frame.appearance["jpeg_quality"]
    q = plan.queries[i]
    img = render_perspective(city.scene_query, plan.query_camera, q.xy, q.yaw_deg,
                             exclude_vehicles_within_m=EXCLUDE_VEHICLES_M).image
    rng = np.random.default_rng(np.random.SeedSequence([plan.config["seed"], 42, i]))
    return degrade(img, plan.appearance[i], rng), plan.appearance[i]["jpeg_quality"]


_WORKER: dict = {}


def _init_worker() -> None:
    cv2.setNumThreads(1)       # one process per core; OpenCV's own threads would oversubscribe


def _run_task(task: tuple[str, int]) -> tuple[str, float]:
    plan, city, out = _WORKER["plan"], _WORKER["city"], _WORKER["out"]
    kind, i = task
    t0 = time.perf_counter()
    img, quality = render_task(plan, city, kind, i)
    if kind == "frame":           # a corrupt frame's bytes are cut short on purpose
        atomic_write_bytes(plan.path(out, kind, i), frame_file_bytes(img, plan.frames[i][1]))
    else:
        save_image(plan.path(out, kind, i), img, jpeg_quality=quality)
    return kind, time.perf_counter() - t0


def _claim_folder(out: Path, config: dict) -> None:
    """Make ``out`` hold the city of ``config``: write its ``synth.json`` into a new or empty folder, accept a folder
    whose ``synth.json`` matches, refuse (``SynthError``) one holding another city or unknown data set files."""
    cfg_path = out / "synth.json"
    if not cfg_path.exists():
        if out.exists() and any((out / n).exists() for n in ("panoramas", "photos", "satellite", "queries",
                                                             "drives", "manifest.json", "graph.json")):
            raise SynthError(f"{out} holds data set files but no synth.json, so it cannot be told which city they "
                             "belong to; use another --out folder or delete this one")
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(cfg_path, config, indent=1)
        return
    try:
        old = json.loads(cfg_path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SynthError(f"{cfg_path} is not valid JSON ({exc}); peng-geo writes it atomically, so this folder was "
                         "not made by `peng-geo synth`: use another --out folder or delete this one") from None
    if old != config:
        diff = sorted(k for k in set(old) | set(config) if old.get(k) != config.get(k)) if isinstance(old, dict) \
            else ["all"]
        raise SynthError(f"{out} already holds a synthetic city generated with other settings ({', '.join(diff)} "
                         "differ); use another --out folder or delete this one")


def _complete_jpeg(path: Path) -> bool:
    """True when ``path`` is a whole JPEG: it starts with the SOI marker and ends with the EOI marker, as every file
    OpenCV writes does. A file cut short (an earlier crash of a non-atomic writer, a full disk, a copy interrupted)
    fails the test without decoding it."""
    try:
        size = path.stat().st_size
        if size < 4:
            return False
        with open(path, "rb") as fh:
            head = fh.read(2)
            fh.seek(-2, os.SEEK_END)
            return head == b"\xff\xd8" and fh.read(2) == b"\xff\xd9"
    except OSError:
        return False


def write_orthophoto(path: Path, ortho: Ortho, frame: LocalFrame) -> Path:
    """The city's whole orthophoto as a GeoTIFF in ``frame``'s projection, pixel for pixel the image the tiles are
    cut from: its top-left pixel's outer corner at (xmin, ymax) of ``ortho.rect`` and square ``ortho.m_per_px``
    pixels (what :func:`~peng_geo.synth.render.render_satellite` assumes, so a tile cut from the file is the tile)."""
    from peng_geo.refine.orthophoto import write_geotiff
    return write_geotiff(path, ortho.image, frame, (ortho.rect[0], ortho.rect[3]), ortho.m_per_px,
                         jpeg_quality=SAT_JPEG_QUALITY)


def _complete_orthophoto(path: Path) -> bool:
    """True when ``path`` opens as a 3-band georeferenced GeoTIFF whose last block decodes: the file is written
    atomically, so only a crash of something else (a copy cut short) fails this, and a truncated TIFF loses its
    last block first."""
    if not path.is_file():
        return False
    try:
        import rasterio
        with rasterio.open(path) as ds:
            if ds.count != 3 or ds.crs is None:
                return False
            windows = [w for _, w in ds.block_windows(1)]
            ds.read(window=windows[-1])
        return True
    except Exception:      # any failure to open or decode: not trusted, rewritten
        return False


def orthophoto_entry(out: Path) -> dict | None:
    """The manifest's record of ``out``'s orthophoto: file (relative), size, CRS, transform, bounds, compression;
    None when there is none."""
    from peng_geo.refine.orthophoto import geotiff_info
    path = out / ORTHOPHOTO_FILE
    if not path.is_file():
        return None
    return {"file": ORTHOPHOTO_FILE, **geotiff_info(path),
            "convention": "north up; CRS x east, y north = the manifest frame's LocalFrame metres"}


def generate_city(out: str | Path, preset: str = "tiny", seed: int = 0, difficulty_name: str = "realistic",
                  fov_deg: float = 90.0, workers: int = 1, data_root: Path | None = None, progress: bool = True,
                  n_queries: int | None = None, reference_photos: bool | PhotoOptions = False,
                  n_drives: int = 0, drive_length_m: float = 250.0) -> dict:
    """Write (or finish writing) a synthetic city into ``out``; returns a summary with timings.

    ``n_drives``: also that many drives of ``drive_length_m`` metres (frames, odometry, compass; see
    :mod:`peng_geo.synth.drives`); a corrupt frame is written cut short on purpose and counts as done when it has
    its planned size.

    ``reference_photos`` (True or a :class:`~peng_geo.synth.photos.PhotoOptions`): every node's street image is
    one perspective photo instead of its panorama (see :func:`make_plan`).

    A rerun with the same arguments renders only the images that are missing or not whole JPEGs; different
    arguments on a folder holding another city raise ``SynthError``. ``manifest.json`` is removed while images
    remain to be rendered and written last, so its presence means the folder is complete.
    """
    out = Path(out)
    plan = make_plan(preset, seed, difficulty_name, fov_deg, data_root, n_queries, reference_photos, n_drives,
                     drive_length_m)
    _claim_folder(out, plan.config)
    pending = [t for t in plan.tasks() if not plan.complete(out, *t)]
    ortho_path = out / ORTHOPHOTO_FILE
    ortho_pending = not _complete_orthophoto(ortho_path)
    summary = {"out": str(out), "images": len(plan.tasks()), "skipped": len(plan.tasks()) - len(pending),
               "orthophoto": "written" if ortho_pending else "already there"}
    t0 = time.perf_counter()
    seconds: dict[str, list[float]] = {"pano": [], "photo": [], "sat": [], "query": [], "frame": []}
    if pending or ortho_pending:
        (out / "manifest.json").unlink(missing_ok=True)
        city = build_city_for(plan)
        summary["build_s"] = time.perf_counter() - t0
        summary["build"] = city.timings
        if ortho_pending:
            t = time.perf_counter()
            write_orthophoto(ortho_path, city.ortho, plan.graph.frame)
            summary["orthophoto_s"] = time.perf_counter() - t
        _WORKER.update(plan=plan, city=city, out=out)
        try:
            for kind, s in _iterate(pending, workers, progress):
                seconds[kind].append(s)
        finally:
            _WORKER.clear()
    summary["render_s"] = time.perf_counter() - t0 - summary.get("build_s", 0.0)
    summary["mean_s"] = {k: float(np.mean(v)) for k, v in seconds.items() if v}
    save_graph(plan.stored, out / "graph.json")
    for d in plan.drives:         # cheap, from the plan: rewritten with the manifest
        atomic_write_bytes(out / "drives" / d.id / ODOMETRY_CSV,
                           odometry_csv(d, float(plan.config["fov_deg"])).encode("utf-8"))
    atomic_write_json(out / "manifest.json", manifest(plan, orthophoto_entry(out)), indent=1)
    summary["total_s"] = time.perf_counter() - t0
    return summary


def _iterate(tasks: list[tuple[str, int]], workers: int, progress: bool):
    from tqdm import tqdm
    bar = tqdm(total=len(tasks), desc="synth", unit="img", disable=not progress)
    try:
        if workers <= 1:
            for t in tasks:
                yield _run_task(t)
                bar.update()
        else:
            ctx = mp.get_context("fork")     # children share the city (hundreds of MB of textures) copy-on-write
            # OpenCV's thread pool does not survive fork (children wait forever on the parent's workers): run
            # OpenCV single-threaded while children exist.
            threads = cv2.getNumThreads()
            cv2.setNumThreads(1)
            try:
                with ctx.Pool(workers, initializer=_init_worker) as pool:
                    for r in pool.imap_unordered(_run_task, tasks, chunksize=2):
                        yield r
                        bar.update()
            finally:
                cv2.setNumThreads(threads)
    finally:
        bar.close()


# ---------------------------------------------------------------------------------------------------- manifest
def _pose_dict(yaw_deg: float, xy: np.ndarray, R: np.ndarray | None = None) -> dict:
    C = np.array([xy[0], xy[1], CAMERA_HEIGHT_M])
    pose = Pose.from_center(camera_rotation(yaw_deg) if R is None else R, C)
    return {"xyz": C.tolist(), "R": pose.R.tolist(), "t": pose.t.tolist()}


def _photo_node(plan: Plan, i: int) -> dict:
    """A node's manifest entry in reference photo mode: the truth of its photo."""
    g, s, p = plan.graph, plan.stored, plan.photos[i]
    return {"id": g.node_ids[i], "index": i, "kind": "primary" if g.is_primary[i] else "secondary",
            "image": s.street_images[i], "panorama": plan.pano_file(i) if plan.keeps_panoramas else None,
            "satellite": s.satellite_images[i], "lat": float(g.lat[i]), "lon": float(g.lon[i]),
            "yaw_deg": p.yaw_deg, "pitch_deg": p.pitch_deg, "roll_deg": p.roll_deg,
            **_pose_dict(p.yaw_deg, g.xy[i], p.R), "camera": p.camera.to_dict(),
            "photo": {"road_deg": p.road_deg, "offset_deg": p.offset_deg, "side": p.side,
                      "hfov_deg": p.camera.hfov_deg},
            "pano_yaw_deg": float(g.yaw_deg[i]),
            "stored": {"lat": float(s.lat[i]), "lon": float(s.lon[i]), "yaw_deg": float(s.yaw_deg[i]),
                       "pitch_deg": p.stored_pitch_deg, "roll_deg": p.stored_roll_deg},
            "error": {"east_m": float(plan.errors_xy[i, 0]), "north_m": float(plan.errors_xy[i, 1]),
                      "yaw_deg": float(plan.errors_yaw[i]), "pitch_deg": p.stored_pitch_deg - p.pitch_deg,
                      "roll_deg": p.stored_roll_deg - p.roll_deg},
            "satellite_centre_xy": s.xy[i].tolist(),
            **({} if plan.heading_flipped is None else {"heading_flipped": bool(plan.heading_flipped[i])})}


def manifest(plan: Plan, orthophoto: dict | None = None) -> dict:
    """The ground truth of every image (JSON-ready); ``orthophoto`` the GeoTIFF's entry (:func:`orthophoto_entry`)."""
    g, s = plan.graph, plan.stored
    nodes = []
    for i in range(g.num_nodes):
        if plan.photos is not None:
            nodes.append(_photo_node(plan, i))
            continue
        nodes.append({"id": g.node_ids[i], "index": i, "kind": "primary" if g.is_primary[i] else "secondary",
                      "panorama": s.street_images[i], "satellite": s.satellite_images[i],
                      "lat": float(g.lat[i]), "lon": float(g.lon[i]), "yaw_deg": float(g.yaw_deg[i]),
                      **_pose_dict(float(g.yaw_deg[i]), g.xy[i]),
                      "stored": {"lat": float(s.lat[i]), "lon": float(s.lon[i]), "yaw_deg": float(s.yaw_deg[i])},
                      "error": {"east_m": float(plan.errors_xy[i, 0]), "north_m": float(plan.errors_xy[i, 1]),
                                "yaw_deg": float(plan.errors_yaw[i])},
                      "satellite_centre_xy": s.xy[i].tolist()})
    queries = []
    for q, app in zip(plan.queries, plan.appearance):
        lat, lon = g.frame.to_latlon(q.xy)
        queries.append({"id": q.id, "image": f"queries/{q.id}.jpg", "lat": float(lat), "lon": float(lon),
                        "yaw_deg": q.yaw_deg, **_pose_dict(q.yaw_deg, q.xy), "camera": plan.query_camera.to_dict(),
                        "edge": q.edge, "along_m": q.along_m, "lateral_m": q.lateral_m, "forward": q.forward,
                        "appearance": app})
    panorama = {"width": plan.preset.pano_size[0], "height": plan.preset.pano_size[1],
                "convention": "StreetLearn: centre column faces yaw_deg, columns clockwise"}
    if plan.photos is not None:
        panorama["convention"] = "StreetLearn: centre column faces pano_yaw_deg, columns clockwise"
        panorama["files"] = plan.keeps_panoramas
    extra = {"orthophoto": orthophoto} if orthophoto is not None else {}
    drives = {"drives": [_drive_entry(plan, d) for d in plan.drives]} if plan.drives else {}
    return {**plan.config, "frame": g.frame.to_dict(), "difficulty_spec": plan.spec.to_dict(),
            "panorama": panorama, **extra, "nodes": nodes, "queries": queries, **drives}


def _drive_entry(plan: Plan, drive: DrivePlan) -> dict:
    """A drive's manifest entry: the drive (``drives.drive_entry``) and the truth of each frame."""
    frames = []
    for f in drive.frames:
        lat, lon = plan.graph.frame.to_latlon(f.xy)
        odo = None if f.odometry is None else {"distance_m": f.odometry.distance_m,
                                              "yaw_change_deg": f.odometry.yaw_change_deg}
        true = None if f.index == 0 else {"distance_m": f.true_distance_m, "yaw_change_deg": f.true_yaw_change_deg}
        frames.append({"id": f.id, "image": f.image, "time_s": f.time_s, "lat": float(lat), "lon": float(lon),
                       "yaw_deg": f.yaw_deg, **_pose_dict(f.yaw_deg, f.xy), "camera": plan.query_camera.to_dict(),
                       "edge": f.edge, "along_m": f.along_m, "lateral_m": f.lateral_m, "forward": f.forward,
                       "odometry": odo, "true_motion": true, "compass_deg": f.compass_deg,
                       "compass_sigma_deg": COMPASS_SIGMA_DEG, "bad": f.bad, "bad_params": f.bad_params,
                       "appearance": f.appearance})
    return drive_entry(drive, frames)


# ---------------------------------------------------------------------------------------------------- loading
@dataclass(frozen=True)
class NodeTruth:
    """A reference node's exact ground truth. ``pose`` world-to-camera in the local frame (centre at the camera
    height), ``stored_*`` the metadata graph.json gives, ``satellite_centre_xy`` (2,) where its tile is centred.

    ``image`` is the node's street image (graph.json's): its panorama, or in reference photo mode its photo, whose
    true ``pose`` (heading ``yaw_deg``, ``pitch_deg``, ``roll_deg``) and intrinsics ``camera`` these are;
    ``panorama`` is then None unless the panoramas were kept, ``pano_yaw_deg`` its centre column's bearing;
    ``heading_flipped`` (difficulties that flip headings, else None) whether ``stored_yaw_deg`` is turned 180 deg."""

    id: str
    index: int
    kind: str
    lat: float
    lon: float
    yaw_deg: float
    pose: Pose
    panorama: Path | None
    satellite: Path
    stored_lat: float
    stored_lon: float
    stored_yaw_deg: float
    satellite_centre_xy: np.ndarray
    image: Path | None = None
    camera: Camera | None = None
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    stored_pitch_deg: float | None = None
    stored_roll_deg: float | None = None
    pano_yaw_deg: float | None = None
    photo: dict | None = None
    heading_flipped: bool | None = None       # phone difficulty: the stored heading is the true one + 180 deg

    @property
    def is_photo(self) -> bool:
        return self.camera is not None


@dataclass(frozen=True)
class QueryTruth:
    """A query image and its exact ground truth: pose (local frame), intrinsics, the edge and metres along it."""

    id: str
    image: Path
    lat: float
    lon: float
    yaw_deg: float
    pose: Pose
    camera: Camera
    edge: int
    along_m: float
    lateral_m: float
    forward: bool
    appearance: dict


@dataclass(frozen=True)
class FrameTruth:
    """One frame of a drive and its exact ground truth: ``pose`` (world-to-camera, local frame, centre at the camera
    height), intrinsics, heading ``yaw_deg``, the edge it is on (``along_m`` from u, ``lateral_m`` left of the u -> v
    centreline, ``forward``: driving u -> v), its time; the sensor readings a tracker gets: ``odometry`` since the
    previous frame (None for the first; its sigmas from the drive's odometry model) and ``compass_deg`` (1-sigma
    ``compass_sigma_deg``); ``true_motion`` the exact (distance_m, yaw_change_deg) since the previous frame (None
    for the first); ``bad`` None or what is wrong with the image (``blur``, ``occlusion``, ``corrupt``: the file
    does not decode), ``bad_params`` its parameters."""

    id: str
    image: Path
    time_s: float
    lat: float
    lon: float
    yaw_deg: float
    pose: Pose
    camera: Camera
    edge: int
    along_m: float
    lateral_m: float
    forward: bool
    odometry: Odometry | None
    true_motion: tuple[float, float] | None
    compass_deg: float
    compass_sigma_deg: float
    bad: str | None
    bad_params: dict | None
    appearance: dict


@dataclass(frozen=True)
class DriveTruth:
    """A drive: ``route`` the edges driven in order (``route_forward``: u -> v), its length along the camera path,
    frame rate, the odometry noise model (``OdometryModel``), the frames; ``truth`` the odometry errors drawn for
    it (``distance_scale_error``, ``gyro_bias_deg_per_s``: for evaluation only)."""

    id: str
    route: list[int]
    route_forward: list[bool]
    length_m: float
    frame_rate_hz: float
    odometry_model: OdometryModel
    frames: list[FrameTruth]
    stop_s: tuple[float, float]
    truth: dict


@dataclass
class SynthCity:
    """A loaded synthetic city: the graph as a user receives it, ground truth for every node and query, and the
    drives (an empty list for a city generated without)."""

    root: Path
    config: dict
    graph: CityGraph
    nodes: list[NodeTruth]
    queries: list[QueryTruth]
    drives: list[DriveTruth] = field(default_factory=list)

    @property
    def orthophoto(self) -> Path | None:
        """The whole city's orthophoto GeoTIFF (``OUT/orthophoto.tif``), None for a city generated without one."""
        entry = self.config.get("orthophoto")
        return _in_city(self.root, entry["file"], "orthophoto file") if entry else None

    @property
    def reference_photos(self) -> bool:
        """True when every node's street image is a perspective photo (``reference_photos`` at generation)."""
        return "reference_photos" in self.config

    def true_graph(self) -> CityGraph:
        """The graph with exact node positions and yaws (and, for reference photos, exact pitch and roll)."""
        columns = {}
        if self.reference_photos:
            columns["cameras"] = [NodeCamera(pitch_deg=n.pitch_deg, roll_deg=n.roll_deg,
                                             height_m=float(n.pose.center[2]), fx=n.camera.fx, fy=n.camera.fy,
                                             cx=n.camera.cx, cy=n.camera.cy, width=n.camera.width,
                                             height=n.camera.height) for n in self.nodes]
        return self.graph.replace_nodes(lat=np.array([n.lat for n in self.nodes]),
                                        lon=np.array([n.lon for n in self.nodes]),
                                        yaw_deg=np.array([n.yaw_deg for n in self.nodes]), **columns)

    def street_image(self, index: int) -> np.ndarray:
        """The node's street image as graph.json names it: its panorama, or its photo."""
        return load_image(self.nodes[index].image)

    def panorama(self, index: int) -> np.ndarray:
        path = self.nodes[index].panorama
        if path is None:
            raise SynthError(f"{self.root}: node {self.nodes[index].id} has no panorama file (a reference photo city "
                             "generated with keep_panoramas=False); use street_image() for its photo")
        return load_image(path)

    def satellite(self, index: int) -> np.ndarray:
        return load_image(self.nodes[index].satellite)

    def query_image(self, k: int) -> np.ndarray:
        return load_image(self.queries[k].image)


def load_synth_city(root: str | Path) -> SynthCity:
    """Load a generated city folder; raises ``SynthError`` when it is incomplete or not a synthetic city."""
    root = Path(root)
    man_path = root / "manifest.json"
    if not man_path.is_file():
        raise SynthError(f"{root}: no manifest.json; the folder is not a synthetic city or its generation did not "
                         "finish (rerun the same `peng-geo synth` command to complete it)")
    try:
        man = json.loads(man_path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SynthError(f"{man_path} is not valid JSON ({exc}); rerun the same `peng-geo synth` command to "
                         "rewrite it") from None
    if not isinstance(man, dict) or man.get("format") != FORMAT:
        raise SynthError(f"{man_path}: format {man.get('format') if isinstance(man, dict) else None!r}, "
                         f"expected {FORMAT!r}")
    graph = load_graph(root / "graph.json")
    try:
        nodes, queries = _truth_from_manifest(root, man)
    except OutsidePathError:
        raise                                   # its own message: the entry, the path, the opt-in
    except (KeyError, TypeError, ValueError, IndexError, SolverInputError) as exc:   # Pose, Camera: wrong shapes
        raise SynthError(f"{man_path}: malformed entry ({type(exc).__name__}: {exc}); rerun the same `peng-geo "
                         "synth` command to rewrite it") from None
    if len(nodes) != graph.num_nodes:
        raise SynthError(f"{root}: manifest has {len(nodes)} nodes but graph.json {graph.num_nodes}")
    try:
        drives = [_drive_truth(root, d) for d in man.get("drives", [])]
    except OutsidePathError:
        raise
    except (KeyError, TypeError, ValueError, IndexError, SolverInputError, QueryError) as exc:
        raise SynthError(f"{man_path}: malformed drive entry ({type(exc).__name__}: {exc}); rerun the same "
                         "`peng-geo synth` command to rewrite it") from None
    return SynthCity(root=root, config={k: man[k] for k in man if k not in ("nodes", "queries", "drives")},
                     graph=graph, nodes=nodes, queries=queries, drives=drives)


def _frame_truth(root: Path, f: dict, model: OdometryModel, previous_time_s: float | None) -> FrameTruth:
    odo = None
    if f["odometry"] is not None:
        d_sigma, y_sigma = model.frame_sigmas(f["odometry"]["distance_m"], f["time_s"] - previous_time_s)
        odo = Odometry(distance_m=f["odometry"]["distance_m"], yaw_change_deg=f["odometry"]["yaw_change_deg"],
                       distance_sigma_m=d_sigma, yaw_sigma_deg=y_sigma,
                       distance_scale_sigma=model.distance_scale_sigma)
    true = f["true_motion"]
    return FrameTruth(id=f["id"], image=_in_city(root, f["image"], f"frame {f['id']!r} image"), time_s=f["time_s"],
                      lat=f["lat"], lon=f["lon"], yaw_deg=f["yaw_deg"], pose=Pose(np.array(f["R"]), np.array(f["t"])),
                      camera=Camera.from_dict(f["camera"]), edge=f["edge"], along_m=f["along_m"],
                      lateral_m=f["lateral_m"], forward=f["forward"], odometry=odo,
                      true_motion=None if true is None else (true["distance_m"], true["yaw_change_deg"]),
                      compass_deg=f["compass_deg"], compass_sigma_deg=f["compass_sigma_deg"], bad=f["bad"],
                      bad_params=f["bad_params"], appearance=f["appearance"])


def _drive_truth(root: Path, d: dict) -> DriveTruth:
    model = OdometryModel(**d["odometry_model"])
    frames, previous = [], None
    for f in d["frames"]:
        frames.append(_frame_truth(root, f, model, previous))
        previous = f["time_s"]
    return DriveTruth(id=d["id"], route=list(d["route"]), route_forward=list(d["route_forward"]),
                      length_m=d["length_m"], frame_rate_hz=d["frame_rate_hz"], odometry_model=model, frames=frames,
                      stop_s=tuple(d["stop_s"]), truth=d["truth"])


_NODE_IMAGE_KEYS = ("panorama", "satellite", "image")   # a photo city's nodes name their photo and may have no panorama


def manifest_image_paths(man: dict) -> list[str]:
    """Every image path a city's manifest names: each node's panorama, satellite tile and photo, each query's image,
    each drive frame's image, the orthophoto (for a derived city that must reach them all,
    :func:`peng_geo.fileio.link_source_images`)."""
    refs = [n[k] for n in man.get("nodes", []) for k in _NODE_IMAGE_KEYS if n.get(k)]
    refs += [q["image"] for q in man.get("queries", [])]
    refs += [f["image"] for d in man.get("drives", []) for f in d["frames"]]
    ortho = man.get("orthophoto")
    if isinstance(ortho, dict) and ortho.get("file"):
        refs.append(ortho["file"])
    return refs


def rename_manifest_images(man: dict, renamed: dict[str, str]) -> None:
    """Replace, in place, every path :func:`manifest_image_paths` lists by ``renamed[path]``."""
    for n in man.get("nodes", []):
        for key in _NODE_IMAGE_KEYS:
            if n.get(key):
                n[key] = renamed[n[key]]
    for q in man.get("queries", []):
        q["image"] = renamed[q["image"]]
    for d in man.get("drives", []):
        for f in d["frames"]:
            f["image"] = renamed[f["image"]]
    ortho = man.get("orthophoto")
    if isinstance(ortho, dict) and ortho.get("file"):
        ortho["file"] = renamed[ortho["file"]]


def _in_city(root: Path, ref: str, what: str) -> Path:
    """A manifest path as the path to open: inside the city folder (``resolve_inside``)."""
    return resolve_inside(root, ref, what=f"{root / 'manifest.json'}: {what}")


def _node_truth(root: Path, n: dict) -> NodeTruth:
    where = f"nodes[{n['index']}] ({n['id']!r})"
    panorama = _in_city(root, n["panorama"], f"{where} panorama") if n["panorama"] is not None else None
    common = dict(id=n["id"], index=n["index"], kind=n["kind"], lat=n["lat"], lon=n["lon"], yaw_deg=n["yaw_deg"],
                  pose=Pose(np.array(n["R"]), np.array(n["t"])), panorama=panorama,
                  satellite=_in_city(root, n["satellite"], f"{where} satellite"),
                  stored_lat=n["stored"]["lat"], stored_lon=n["stored"]["lon"], stored_yaw_deg=n["stored"]["yaw_deg"],
                  satellite_centre_xy=np.array(n["satellite_centre_xy"]))
    if "camera" not in n:
        return NodeTruth(**common, image=panorama, pano_yaw_deg=n["yaw_deg"])
    return NodeTruth(**common, image=_in_city(root, n["image"], f"{where} image"),
                     camera=Camera.from_dict(n["camera"]), pitch_deg=n["pitch_deg"], roll_deg=n["roll_deg"],
                     stored_pitch_deg=n["stored"]["pitch_deg"], stored_roll_deg=n["stored"]["roll_deg"],
                     pano_yaw_deg=n["pano_yaw_deg"], photo=n["photo"],
                     heading_flipped=n.get("heading_flipped"))


def _truth_from_manifest(root: Path, man: dict) -> tuple[list[NodeTruth], list[QueryTruth]]:
    nodes = [_node_truth(root, n) for n in man["nodes"]]
    queries = [QueryTruth(id=q["id"], image=_in_city(root, q["image"], f"query {q['id']!r} image"), lat=q["lat"],
                          lon=q["lon"], yaw_deg=q["yaw_deg"], pose=Pose(np.array(q["R"]), np.array(q["t"])),
                          camera=Camera.from_dict(q["camera"]), edge=q["edge"], along_m=q["along_m"],
                          lateral_m=q["lateral_m"], forward=q["forward"], appearance=q["appearance"])
               for q in man["queries"]]
    return nodes, queries
