"""``refine_city``: correct the references' stored positions and yaws from satellite tiles and relative poses.

Phases (each task's cache file is its "done" marker, written atomically, so a killed run resumes):

0. the stored yaws of photos checked against their images (:mod:`peng_geo.graph.headings`; the evidence cached in
   ``OUT/cache/headings-<graph>.json``): under ``heading_source="auto"`` a heading the images contradict by more
   than 90 deg (a flipped compass) is replaced before any other phase uses it; ``report["heading_check"]``;
1a. per photo, its pitch and roll from its vertical lines (:mod:`peng_geo.refine.attitude`) ->
   ``OUT/cache/attitude-<config>/<node>.json``; the informed photos' cameras carry them from here on (and into the
   refined graph, with ``attitude_sigma_deg``); ``report["attitude"]``;
1. per node, :func:`~peng_geo.refine.satellite.register_to_tile` -> ``OUT/cache/satellite-<config>/<node>.json``;
   its tile is graph.json's, or with ``orthophoto`` one cut from it first (:mod:`peng_geo.refine.orthophoto`,
   ``OUT/cache/orthophoto-<digest>/<node>.png``; a node outside its coverage is a rejected registration);
2. per junction, the crossing relative poses (:mod:`peng_geo.refine.relative`) -> ``OUT/cache/junctions-<config>/``;
   the relative poses along edges are read from the precompute store;
3. the joint adjustment (:mod:`peng_geo.refine.adjust`), then the outputs.

The output folder is a complete city::

    OUT/graph.json          the refined graph (same schema; positions and yaws replaced; image paths source/...,
                            inside OUT like any city's); metadata["refine"] holds per node sigma_xy_m,
                            sigma_yaw_deg, covariance (3 x 3 of x, y m and yaw deg) and the tile centres (tiles stay centred on the original positions);
                            metadata gnss_sigma_m / yaw_sigma_deg become the refined medians, attitude_sigma_deg
                            the source's tilt sigma (photos the lines informed carry their own in their camera)
    OUT/manifest.json       (synthetic cities only) the ground truth, image paths source/... as graph.json's, "stored"
                            values replaced by the refined ones, so ``load_synth_city(OUT)`` works
    OUT/colmap/             cameras.bin, images.bin, points3D.bin (see :mod:`peng_geo.refine.colmap_export`)
    OUT/refine_report.json  per node: shift, sigmas, evidence used / rejected; written last (present = complete)
    OUT/refine.json         the source city and configuration (a rerun with another source is refused)
    OUT/cache/              per-task results of phases 1 and 2
    OUT/source/<entry>      symlinks to the source city's image folders (panoramas/, satellite/, photos/...), absolute
                            targets; hard links or copies of the images where symlinks are refused
"""
from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from peng_geo.errors import RefineError
from peng_geo.fileio import atomic_write_json, link_source_images, resolve_inside
from peng_geo.geo import wrap_deg
from peng_geo.graph.camera import NodeCamera
from peng_geo.graph.headings import ImageEvidence, graph_evidence, graph_heading_check
from peng_geo.graph.io import load_graph
from peng_geo.graph.model import CityGraph
from peng_geo.imagery import load_image, undistort_photo
from peng_geo.references.adjustment import AdjustOptions, Problem, Solution
from peng_geo.references.observations import RelativeObservation, ScaleObservation
from peng_geo.references.store import safe_name
from peng_geo.refine.attitude import (LINES_SOURCE, PhotoAttitude, attitude_report, attitude_task, prior_sigma_deg,
                                      read_attitudes, with_line_attitudes)
from peng_geo.refine.orthophoto import (OrthophotoSource, OrthophotoTiles, cut_orthophoto_tiles, open_orthophoto,
                                        rejected_registration)
from peng_geo.refine.relative import edge_observations, edge_scale_observations, junction_observations
from peng_geo.refine.satellite import (PhotoGeometry, RegistrationResult, SatelliteOptions, is_panorama,
                                      register_to_tile)

FORMAT = "peng-geo/refine"
VERSION = 3                 # 2: photos registered with their own cameras (intrinsics, pitch, roll, height); 3: and
                            # undistorted (k1, k2) first, their tilt from their lines (phase 1a)


@dataclass(frozen=True)
class RefineOptions:
    """Everything ``refine_city`` can be told. ``camera_height_m`` None: the graph's metadata, else 2.5 m.
    ``junctions``: estimate the crossing relative poses (phase 2); ``relative``: use relative poses at all (needs the
    precompute store); ``colmap``: write the COLMAP model (needs the store)."""

    satellite: SatelliteOptions = field(default_factory=SatelliteOptions)
    adjust: AdjustOptions = field(default_factory=AdjustOptions)
    camera_height_m: float | None = None
    junctions: bool = True
    colmap: bool = True
    heading_source: str = "auto"    # photos' stored yaws checked against their images first (graph.headings)
    heading_check: bool = True      # False: phase 0 skipped, the stored yaws used unchecked
    attitude_from_lines: bool = True     # phase 1a: photos' pitch and roll from their vertical lines (refine.attitude)
    attitude_prior_sigma_deg: float | None = None   # the stored tilt's sigma when neither its camera nor the graph
                                                    # says; None: refine.attitude.ASSUMED_PRIOR_SIGMA_DEG, announced

    def __post_init__(self) -> None:
        if self.heading_source not in ("auto", "compass"):   # a graph keeps no direction of travel
            raise RefineError(f"heading_source must be 'auto' or 'compass', got {self.heading_source!r}")
        sigma = self.attitude_prior_sigma_deg
        if sigma is not None and not (isinstance(sigma, (int, float)) and 0.0 < sigma <= 20.0):
            raise RefineError(f"attitude_prior_sigma_deg must be in (0, 20] degrees, got "
                              f"{self.attitude_prior_sigma_deg!r}")

    def to_dict(self) -> dict[str, Any]:
        return {"satellite": self.satellite.to_dict(), "adjust": self.adjust.to_dict(),
                "camera_height_m": self.camera_height_m, "junctions": self.junctions, "colmap": self.colmap,
                "heading_source": self.heading_source, "heading_check": self.heading_check,
                "attitude_from_lines": self.attitude_from_lines,
                "attitude_prior_sigma_deg": self.attitude_prior_sigma_deg}


# ---------------------------------------------------------------------------------------------------- tasks
def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:12]


def satellite_task(pano: str, tile: str, yaw_deg: float, height_m: float, opts: dict, cache: str,
                   node: int, camera: NodeCamera | None = None) -> tuple[str, int, float, str]:
    """Register one node and write its cache file; ``camera`` its metadata when the graph has some: a photo is then
    projected with its own intrinsics, pitch, roll and height. Returns ("satellite", node, seconds, error or '')."""
    start = time.perf_counter()
    try:
        try:
            tile_rgb = load_image(tile)
        except Exception as exc:  # an unreadable tile is a rejected registration, not a failed task
            result = RegistrationResult(np.zeros(2), np.eye(2) * 1e6, 0.0, float("nan"), 0.0, 0.0, False,
                                        f"the satellite tile cannot be read ({type(exc).__name__}: {exc})")
        else:
            street, sat_opts = load_image(pano), SatelliteOptions(**opts)
            photo = PhotoGeometry.resolve(camera, street.shape[1::-1], sat_opts)
            if camera is not None and not is_panorama(street):   # projected as the pinhole it is once undistorted
                street = undistort_photo(street, photo.camera, camera.k1, camera.k2)
            if camera is not None and camera.height_m is not None:
                height_m = camera.height_m
            result = register_to_tile(street, tile_rgb, yaw_deg, height_m, sat_opts, photo)
        atomic_write_json(cache, result.to_dict())
        return "satellite", node, time.perf_counter() - start, ""
    except Exception as exc:
        return "satellite", node, time.perf_counter() - start, f"{type(exc).__name__}: {exc}"


@lru_cache(maxsize=2)
def _worker_store(city: str, root: str):
    from peng_geo.references.store import ReferenceStore
    store = ReferenceStore.open(city, root)
    return store, store.config.make_matcher()


def junction_task(city: str, root: str, cache: str, junction: int) -> tuple[str, int, float, str]:
    """Crossing relative poses of one junction -> its cache file. Returns ("junction", node, seconds, error)."""
    start = time.perf_counter()
    try:
        store, matcher = _worker_store(city, root)
        obs = junction_observations(store, matcher, junction)
        atomic_write_json(cache, [o.to_dict() for o in obs])
        return "junction", junction, time.perf_counter() - start, ""
    except Exception as exc:
        return "junction", junction, time.perf_counter() - start, f"{type(exc).__name__}: {exc}"


# ---------------------------------------------------------------------------------------------------- inputs
def tile_centres_xy(graph: CityGraph) -> np.ndarray:
    """Where each node's satellite tile is centred (N, 2): the graph's positions, or those recorded by an earlier
    refinement (tiles keep the positions they were fetched for)."""
    meta = graph.metadata.get("refine") or {}
    lat, lon = meta.get("tile_centre_lat"), meta.get("tile_centre_lon")
    if isinstance(lat, list) and isinstance(lon, list) and len(lat) == len(lon) == graph.num_nodes:
        return graph.frame.to_xy(np.array(lat, float), np.array(lon, float))
    return graph.xy.copy()


def _resolve(city: Path, ref: str | None, what: str) -> Path | None:
    """A graph.json image path of ``city`` as the path to open: confined to the city (``resolve_inside``)."""
    return None if ref is None else resolve_inside(city, ref, what=f"{city / 'graph.json'}: {what}")


def _check_out(city: Path, out: Path, source: dict) -> None:
    """Refuse to write into the city itself or into a folder holding something else."""
    from peng_geo.locks import LOCK_NAME
    if out.resolve() == city.resolve():
        raise RefineError(f"the output folder {out} is the city folder itself: give another --out (the original "
                          "graph.json must stay as it is)", )
    if out.exists() and not out.is_dir():
        raise RefineError(f"the output path {out} is a file; give a folder")
    marker = out / "refine.json"
    if marker.is_file():
        old = json.loads(marker.read_text(encoding="utf-8"))
        if old.get("source_graph_sha256") != source["source_graph_sha256"]:
            raise RefineError(f"{out} holds a refinement of another city or graph version; use another --out "
                              "folder or delete this one")
    elif out.is_dir() and any(p.name != LOCK_NAME for p in out.iterdir()):   # the CLI's lock file is not content
        raise RefineError(f"{out} is not empty and holds no refine.json: refusing to write a refined city there")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(marker, source, indent=1)


def _read_registrations(paths: dict[int, Path]) -> dict[int, RegistrationResult]:
    out = {}
    for node, p in paths.items():
        try:
            out[node] = RegistrationResult.from_dict(json.loads(p.read_text(encoding="utf-8")))
        except (OSError, ValueError, KeyError) as exc:
            raise RefineError(f"cache file {p} is unreadable ({exc}); delete it and rerun") from None
    return out


# ---------------------------------------------------------------------------------------------------- the job
def refine_city(city: str | Path, out_dir: str | Path, options: RefineOptions | None = None, *,
                store_dir: str | Path | None = None, workers: int = 1, scheduler: str | None = None,
                progress: bool = True, orthophoto: str | Path | None = None) -> dict[str, Any]:
    """Refine ``city``'s reference positions and yaws into the city folder ``out_dir`` (layout: module docstring).

    ``orthophoto``: a GeoTIFF (any CRS) or a folder of XYZ tiles to cut every node's satellite tile from, instead of
    graph.json's satellite images (:mod:`peng_geo.refine.orthophoto`); the report's ``satellite_source`` says which.

    ``store_dir``: the precompute store (default ``city/refstore``); needed for the relative poses and the COLMAP
    export unless ``options.adjust.use_relative`` and ``options.colmap`` are False. ``workers`` local processes or a
    dask ``scheduler`` ("local" or an address) run phases 1-2. Returns the summary written to refine_report.json.
    """
    from peng_geo.tasks import run_tasks

    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise RefineError(f"workers must be a positive integer, got {workers!r}")
    opts = options or RefineOptions()
    t0 = time.perf_counter()
    city, out = Path(city), Path(out_dir)
    graph_path = city / "graph.json"
    if not graph_path.is_file():
        raise RefineError(f"{city} is not a city folder: it holds no graph.json")
    graph = load_graph(graph_path)
    store = _open_store(city, store_dir, opts)
    if opts.satellite.photo_hfov_deg is None:   # photos: the FOV the store assumed for them (one setting, not two)
        fov = store.config.views.photo_fov_deg if store is not None else 90.0
        opts = replace(opts, satellite=replace(opts.satellite, photo_hfov_deg=fov))
    height = float(opts.camera_height_m if opts.camera_height_m is not None
                   else graph.metadata.get("camera_height_m", 2.5))
    sha = hashlib.sha256(graph_path.read_bytes()).hexdigest()
    ortho_source = open_orthophoto(orthophoto) if orthophoto is not None else None   # bad: fails before OUT exists
    _check_out(city, out, {"format": FORMAT, "version": VERSION, "source": str(city.resolve()),
                           "source_graph_sha256": sha, "options": opts.to_dict()})
    timings: dict[str, float] = {}

    # Phase 0: the stored yaws checked against the photos (a flipped compass would mislead every later phase).
    t = time.perf_counter()
    graph, headings = (_checked_headings(city, graph, out, sha, opts.heading_source, progress) if opts.heading_check
                       else (graph, {"skipped": True, "replaced": 0}))
    timings["headings_s"] = time.perf_counter() - t

    # Phase 1a: the photos' pitch and roll from their vertical lines (registration and the store both need them).
    t = time.perf_counter()
    failures: dict[str, dict] = {"attitude": {}, "satellite": {}, "junctions": {}}
    graph, attitudes, prior_sources = _line_attitudes(city, graph, out, sha, opts, workers, scheduler, progress,
                                                      failures)
    timings["attitude_s"] = time.perf_counter() - t

    # Phase 1: satellite registration per node (tiles from graph.json, or cut from the orthophoto first).
    t = time.perf_counter()
    ortho = _orthophoto_tiles(ortho_source, graph, out, opts, sha, workers, scheduler, progress)
    source_key = [ortho.digest] if ortho is not None else []      # graph.json's tiles: the key it always had
    if headings["replaced"]:                                        # yaws the check changed: their own registrations
        source_key.append(_digest(np.round(graph.yaw_deg, 6).tolist()))
    if attitudes:                                                   # tilts the lines changed: their own registrations
        source_key.append(_digest({str(i): a.to_dict() for i, a in sorted(attitudes.items())}))
    sat_dir = out / "cache" / f"satellite-{_digest([sha, opts.satellite.to_dict(), height, VERSION] + source_key)}"
    sat_dir.mkdir(parents=True, exist_ok=True)
    sat_files, sat_args, missing = {}, [], {}
    for i in range(graph.num_nodes):
        pano = _resolve(city, graph.street_images[i], f"node {graph.node_ids[i]!r} street_image")
        tile = (_resolve(city, graph.satellite_images[i], f"node {graph.node_ids[i]!r} satellite_image")
                if ortho is None else ortho.tiles.get(i))
        if pano is None or tile is None and (ortho is None or i not in ortho.rejected):
            missing[i] = "no street image" if pano is None else \
                ortho.failed.get(i, "no satellite tile") if ortho is not None else "no satellite tile"
            continue
        sat_files[i] = sat_dir / f"{safe_name(graph.node_ids[i])}.json"
        if sat_files[i].is_file():
            continue
        if tile is None:        # outside the orthophoto: a rejected registration with its reason
            atomic_write_json(sat_files[i], rejected_registration(ortho.rejected[i]).to_dict())
        else:
            sat_args.append((str(pano), str(tile), float(graph.yaw_deg[i]), height, opts.satellite.to_dict(),
                             str(sat_files[i]), i, graph.cameras[i]))
    for _, node, _, err in run_tasks(satellite_task, sat_args, workers, scheduler, progress, "satellite"):
        if err:
            failures["satellite"][graph.node_ids[node]] = err
    for nid in failures["satellite"]:
        sat_files.pop(graph.index_of(nid), None)
        missing[graph.index_of(nid)] = "registration failed: " + failures["satellite"][nid]
    registrations = _read_registrations({i: p for i, p in sat_files.items() if p.is_file()})
    timings["satellite_s"] = time.perf_counter() - t

    # Phase 2: relative poses (edges from the store, junction crossings computed here).
    t = time.perf_counter()
    observations, scales = _edge_evidence(store, opts)
    observations += _junction_evidence(store, out, opts, workers, scheduler, progress, failures)
    timings["relative_s"] = time.perf_counter() - t

    # Phase 3: the joint adjustment.
    t = time.perf_counter()
    tiles = tile_centres_xy(graph)
    accepted = {i: r for i, r in registrations.items() if r.accepted}
    problem = Problem(graph, tiles, accepted, observations, height, opts.adjust, scales,
                      view_tilts_deg=photo_view_tilts(store, graph, observations))
    solution = problem.solve()
    timings["adjust_s"] = time.perf_counter() - t

    t = time.perf_counter()
    refined = refined_graph(graph, solution, tiles, city, out, problem.opts.accuracy(graph).tilt_sigma_deg)
    from peng_geo.graph.io import save_graph
    save_graph(refined, out / "graph.json")
    if (city / "manifest.json").is_file():
        _write_manifest(city, out, refined)
    colmap = None
    if opts.colmap and store is not None:
        from peng_geo.refine.colmap_export import export_colmap
        colmap = export_colmap(store, graph.xy + solution.dxy, solution.dyaw, height, out / "colmap")
    timings["outputs_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t0
    report = _report(graph, solution, registrations, missing, problem, observations, failures, colmap, timings,
                     opts, height)
    report["heading_check"] = headings
    report["attitude"] = (attitude_report(attitudes, failures["attitude"], prior_sources)
                          if opts.attitude_from_lines else {"skipped": True})
    report["satellite_source"] = ortho.report() if ortho is not None else {"kind": "tiles",
                                                                           "from": "graph.json satellite_images"}
    atomic_write_json(out / "refine_report.json", report, indent=1)
    return report


def _checked_headings(city: Path, graph: CityGraph, out: Path, sha: str, heading_source: str,
                      progress: bool) -> tuple[CityGraph, dict]:
    """The graph with the yaws the heading check replaces (``auto``: flips the photos contradict), and the check's
    report (plus ``replaced``: how many yaws changed). The images' evidence is cached per source graph."""
    from tqdm import tqdm

    path = out / "cache" / f"headings-{_digest([sha, VERSION, 2])}.json"
    if path.is_file():
        evidence = ImageEvidence.from_dict(json.loads(path.read_text(encoding="utf-8")))
    else:
        def bar(items):
            return tqdm(items, desc="heading check", unit="img", disable=not progress, leave=False)
        evidence = graph_evidence(graph, city, bar)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(path, evidence.to_dict())
    check = graph_heading_check(graph, evidence, heading_source)
    replaced = np.isin(check.origin, ("reversed", "images"))
    report = {**check.report(), "replaced": int(replaced.sum())}
    if not replaced.any():
        return graph, report
    return graph.replace_nodes(yaw_deg=np.where(replaced, check.yaw_deg, graph.yaw_deg)), report


def _line_attitudes(city: Path, graph: CityGraph, out: Path, sha: str, opts: RefineOptions, workers: int,
                    scheduler: str | None, progress: bool,
                    failures: dict) -> tuple[CityGraph, dict[int, PhotoAttitude], dict[int, str]]:
    """Phase 1a (:mod:`peng_geo.refine.attitude`): every street image's tilt from its lines, one cache file per node
    (keyed by the source graph and the options), the graph with the informed photos' cameras tilted so, and where
    each node's prior sigma came from (``prior_sigma_deg``'s source). Skipped (graph as given, nothing estimated)
    without ``attitude_from_lines``."""
    from peng_geo.tasks import run_tasks

    if not opts.attitude_from_lines:
        return graph, {}, {}
    fov = opts.satellite.photo_hfov_deg if opts.satellite.photo_hfov_deg is not None else 90.0
    key = [sha, VERSION, opts.attitude_prior_sigma_deg, fov, opts.satellite.photo_pitch_deg]
    folder = out / "cache" / f"attitude-{_digest(key)}"
    folder.mkdir(parents=True, exist_ok=True)
    files, args, prior_sources = {}, [], {}
    for i in range(graph.num_nodes):
        image = _resolve(city, graph.street_images[i], f"node {graph.node_ids[i]!r} street_image")
        if image is None:
            continue
        files[i] = folder / f"{safe_name(graph.node_ids[i])}.json"
        sigma, prior_sources[i] = prior_sigma_deg(graph.cameras[i], graph.metadata, opts.attitude_prior_sigma_deg)
        if not files[i].is_file():
            args.append((str(image), graph.cameras[i], sigma, fov, opts.satellite.photo_pitch_deg, str(files[i]), i))
    for _, node, _, err in run_tasks(attitude_task, args, workers, scheduler, progress, "attitude"):
        if err:     # that photo keeps its stored tilt; the report names it
            failures["attitude"][graph.node_ids[node]] = err
            files.pop(node, None)
    attitudes = read_attitudes({i: p for i, p in files.items() if p.is_file()})
    return with_line_attitudes(graph, attitudes), attitudes, prior_sources


def _orthophoto_tiles(source: OrthophotoSource | None, graph: CityGraph, out: Path, opts: RefineOptions, sha: str,
                      workers: int, scheduler: str | None, progress: bool) -> OrthophotoTiles | None:
    """With an orthophoto: the tile of every node that has a street image, cut from it (cached); else None."""
    if source is None:
        return None
    nodes = [i for i in range(graph.num_nodes) if graph.street_images[i] is not None]
    return cut_orthophoto_tiles(source, graph, tile_centres_xy(graph), nodes, out / "cache",
                                opts.satellite.m_per_px, sha, workers, scheduler, progress)


def _open_store(city: Path, store_dir: str | Path | None, opts: RefineOptions):
    from peng_geo.references.store import ReferenceStore
    if not opts.adjust.use_relative and not opts.colmap:
        return None
    try:
        return ReferenceStore.open(city, store_dir)
    except RefineError:
        raise
    except Exception as exc:
        raise RefineError(f"{exc}", hint="or refine without relative poses and COLMAP export: "
                          "RefineOptions(adjust=AdjustOptions(use_relative=False), colmap=False)",
                          cli_hint="or pass --no-relative --no-colmap") from None


def photo_view_tilts(store, graph: CityGraph,
                     observations: list[RelativeObservation]) -> dict[str, tuple[float, float]]:
    """(pitch, roll) degrees of every photo view in ``observations``: its camera's in ``graph`` (after phase 1a,
    the tilt read from its lines), else its view's own; panorama crops are level and not listed."""
    from solvers import yaw_pitch_roll_deg

    out: dict[str, tuple[float, float]] = {}
    seen: set[str] = set()                 # each view read once (most views are in several observations)
    for o in observations:
        for name, node in ((o.view_a, o.node_a), (o.view_b, o.node_b)):
            if name in seen:
                continue
            seen.add(name)
            view = store.view(name)
            if view.is_crop:
                continue
            cam = graph.cameras[node]
            _, pitch, roll = yaw_pitch_roll_deg(view.pose.R)
            out[name] = (cam.pitch_deg if cam is not None and cam.pitch_deg is not None else pitch,
                         cam.roll_deg if cam is not None and cam.roll_deg is not None else roll)
    return out


def _edge_evidence(store, opts: RefineOptions) -> tuple[list[RelativeObservation], list[ScaleObservation]]:
    """Along every edge, from the store (no matching): its relative poses and its spacing ratios, both from one
    read of the edge's priors."""
    if store is None or not opts.adjust.use_relative:
        return [], []
    observations, scales = [], []
    for e in range(len(store.graph.edges)):
        observations += edge_observations(store, e)
        if opts.adjust.use_scale:
            scales += edge_scale_observations(store, e)      # the store's cached prior of the same edge
    return observations, scales


def _junction_evidence(store, out: Path, opts: RefineOptions, workers: int, scheduler: str | None, progress: bool,
                       failures: dict) -> list[RelativeObservation]:
    """The crossing relative poses of every junction (matched here; one cache file per junction)."""
    from peng_geo.tasks import run_tasks

    if store is None or not opts.adjust.use_relative or not opts.junctions:
        return []
    g = store.graph
    jdir = out / "cache" / f"junctions-{_digest([store.meta['graph_sha256'], store.meta['config']])}"
    jdir.mkdir(parents=True, exist_ok=True)
    files = {int(j): jdir / f"{safe_name(g.node_ids[int(j)])}.json" for j in g.primary_indices()}
    args = [(str(store.city), str(store.root), str(p), j) for j, p in files.items() if not p.is_file()]
    for _, j, _, err in run_tasks(junction_task, args, workers, scheduler, progress, "junctions"):
        if err:
            failures["junctions"][g.node_ids[j]] = err
    obs = []
    for p in files.values():
        if p.is_file():
            obs += [RelativeObservation.from_dict(d) for d in json.loads(p.read_text(encoding="utf-8"))]
    return obs


# ---------------------------------------------------------------------------------------------------- outputs
def refined_graph(graph: CityGraph, sol: Solution, tiles: np.ndarray, city: Path, out: Path,
                  tilt_sigma_deg: float) -> CityGraph:
    """The graph with refined positions and yaws, image paths inside ``out`` (``source/...``, links to the original
    images), per-node sigmas in metadata; each node's camera as ``graph`` holds it (the photos' tilts from their
    lines, phase 1a; intrinsics and height as the source gave them: losing them would turn every photo into an
    assumed level 90 deg pinhole). Metadata ``attitude_sigma_deg`` becomes ``tilt_sigma_deg``, the source's pitch and
    roll sigma: refinement moves positions and yaws, so the refined yaw sigma says nothing of a tilt the lines did not
    inform (a camera they did carries its own)."""
    xy = graph.xy + sol.dxy
    lat, lon = graph.frame.to_latlon(xy)
    tlat, tlon = graph.frame.to_latlon(tiles)
    # The refined city names the source's images through OUT/source/ (links, nothing copied: fileio's
    # link_source_images explains the choice), so its paths stay inside its own folder and it loads, precomputes and
    # localises under the same confinement as any city; a relpath back into the source (../city/...) would not.
    linked = link_source_images(out, city, [*graph.street_images, *graph.satellite_images],
                                what=f"{city / 'graph.json'}: an image path")
    meta = dict(graph.metadata)
    s_xy = float(np.median(sol.sigma_xy))
    s_yaw = float(np.median(sol.sigma_yaw))
    meta.update(gnss_sigma_m=max(round(s_xy, 4), 0.02), yaw_sigma_deg=max(round(s_yaw, 4), 0.02),
                attitude_sigma_deg=float(tilt_sigma_deg),
                refine={"sigma_xy_m": np.round(sol.sigma_xy, 4).tolist(),
                        "sigma_yaw_deg": np.round(sol.sigma_yaw, 4).tolist(),
                        "covariance": [[[float(f"{v:.6g}") for v in row] for row in c] for c in sol.covariance],
                        "tile_centre_lat": np.asarray(tlat).tolist(), "tile_centre_lon": np.asarray(tlon).tolist(),
                        "prior_gnss_sigma_m": graph.metadata.get("gnss_sigma_m"),
                        "prior_yaw_sigma_deg": graph.metadata.get("yaw_sigma_deg")})
    chains = [[e.u, *e.secondary, e.v] for e in graph.edges] + [[i] for i in graph.isolated_primaries()]
    shapes = [None if e.shape_xy.shape == (len(c), 2) and np.allclose(e.shape_xy, graph.xy[c], atol=1e-6)
              else e.shape_xy for e, c in zip(graph.edges, chains)]
    return CityGraph.from_chains(node_ids=graph.node_ids, lat=np.asarray(lat), lon=np.asarray(lon), chains=chains,
                                 yaw_deg=(graph.yaw_deg + sol.dyaw) % 360.0,
                                 street_images=[None if r is None else linked[r] for r in graph.street_images],
                                 satellite_images=[None if r is None else linked[r] for r in graph.satellite_images],
                                 shapes_xy=shapes if any(s is not None for s in shapes) else None,
                                 frame=graph.frame, metadata=meta, cameras=graph.cameras)


def _write_manifest(city: Path, out: Path, refined: CityGraph) -> None:
    """The synthetic city's manifest for ``out``: its image paths through ``out/source/`` as the graph's, the
    refined values as "stored"."""
    from peng_geo.synth.dataset import manifest_image_paths, rename_manifest_images

    man = json.loads((city / "manifest.json").read_text(encoding="utf-8"))
    # the orthophoto too, so that load_synth_city(OUT).orthophoto exists
    rename_manifest_images(man, link_source_images(out, city, manifest_image_paths(man),
                                                   what=f"{city / 'manifest.json'}: an image path"))
    xy_true = None
    for n in man.get("nodes", []):
        i = n["index"]
        # refinement moves positions and yaws, and a photo's pitch and roll where its lines said (phase 1a)
        cam = refined.cameras[i]
        tilt = {k: getattr(cam, k) for k in ("pitch_deg", "roll_deg")
                if cam is not None and cam.sources.get(k) == LINES_SOURCE and k in n["stored"]}
        n["stored"] = {**n["stored"], "lat": float(refined.lat[i]), "lon": float(refined.lon[i]),
                       "yaw_deg": float(refined.yaw_deg[i]), **tilt}
        xy_true = refined.frame.to_xy(n["lat"], n["lon"])
        n["error"] = {**n.get("error", {}), "east_m": float(refined.xy[i, 0] - xy_true[0]),
                      "north_m": float(refined.xy[i, 1] - xy_true[1]),
                      "yaw_deg": float(wrap_deg(refined.yaw_deg[i] - n["yaw_deg"]))}
    man["refined_from"] = str(city.resolve())
    atomic_write_json(out / "manifest.json", man)


def _report(graph: CityGraph, sol: Solution, regs: dict[int, RegistrationResult], missing: dict[int, str],
            problem: Problem, observations: list[RelativeObservation], failures: dict, colmap: dict | None,
            timings: dict, opts: RefineOptions, height: float) -> dict[str, Any]:
    n = graph.num_nodes
    rel_count, rel_down = np.zeros(n, int), np.zeros(n, int)
    for o, w in zip(problem.obs, sol.relative_weight):
        for node in (o.node_a, o.node_b):
            rel_count[node] += 1
            rel_down[node] += int(w < 0.25)
    scale_count = np.zeros(n, int)
    for o in problem.scales:
        scale_count[[o.node_a, o.node_b, o.node_c]] += 1
    nodes = []
    for i in range(n):
        r = regs.get(i)
        if r is None:
            sat = {"status": "missing", "reason": missing.get(i, "no registration")}
        elif not r.accepted:
            sat = {"status": "rejected", "reason": r.reason, "peak": r.peak, "ratio": r.ratio}
        else:
            w = float(sol.satellite_weight[i])
            sat = {"status": "used" if w >= 0.25 else "outlier", "weight": round(w, 4), "peak": r.peak,
                   "ratio": r.ratio, "sigma_m": float(math.sqrt(np.linalg.eigvalsh(r.cov_m2)[-1])),
                   "dyaw_deg": r.dyaw_deg}
            if sat["status"] == "outlier":
                sat["reason"] = "disagrees with the other evidence (down-weighted by the robust loss)"
        used = sat["status"] == "used"
        nodes.append({"id": graph.node_ids[i], "dx_m": float(sol.dxy[i, 0]), "dy_m": float(sol.dxy[i, 1]),
                      "shift_m": float(np.hypot(*sol.dxy[i])), "dyaw_deg": float(sol.dyaw[i]),
                      "sigma_xy_m": float(sol.sigma_xy[i]), "sigma_yaw_deg": float(sol.sigma_yaw[i]),
                      "satellite": sat, "relative": {"observations": int(rel_count[i]),
                                                     "down_weighted": int(rel_down[i]),
                                                     "scale_ratios": int(scale_count[i])},
                      "prior_fallback": not used})
    shift = np.hypot(sol.dxy[:, 0], sol.dxy[:, 1])
    accuracy = problem.opts.accuracy(graph)
    status = [nd["satellite"]["status"] for nd in nodes]
    sources = [o.source for o in observations]
    return {"format": FORMAT, "version": VERSION, "nodes_total": n, "camera_height_m": height,
            "prior_sigmas": {"gnss_sigma_m": accuracy.position_sigma_m, "yaw_sigma_deg": accuracy.yaw_sigma_deg},
            "satellite": {s: status.count(s) for s in ("used", "rejected", "outlier", "missing")},
            "relative": {"edge": sources.count("edge"), "junction": sources.count("junction"),
                         "down_weighted": int(np.sum(sol.relative_weight < 0.25)),
                         "scale_ratios": len(problem.scales),
                         "scale_down_weighted": int(np.sum(sol.scale_weight < 0.25))},
            "shift_m": {"median": float(np.median(shift)), "p90": float(np.percentile(shift, 90)),
                        "max": float(shift.max())},
            "sigma_xy_m": {"median": float(np.median(sol.sigma_xy)), "p90": float(np.percentile(sol.sigma_xy, 90))},
            "sigma_yaw_deg": {"median": float(np.median(sol.sigma_yaw))},
            "adjustment": sol.info, "colmap": colmap, "failures": failures, "timings": timings,
            "options": opts.to_dict(), "nodes": nodes}
