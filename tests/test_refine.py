"""Reference map refinement on the tiny synthetic city, against the manifest's exact truth (no mocks)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from peng_geo.graph.io import load_graph
from peng_geo.graph.model import CityGraph
from peng_geo.imagery import camera_rotation, load_image, save_image
from peng_geo.refine import RefineError, RefineOptions, SatelliteOptions, node_errors, refine_city, register_to_tile
from peng_geo.synth import load_synth_city
from synth_fixtures import city_part

PRIOR_SIGMA_M = 1.5      # the realistic city's GNSS sigma, the adjustment's default prior


@pytest.fixture(scope="module")
def refined(tiny_store, tmp_path_factory):  # noqa: F811
    city, store, _ = tiny_store
    out = tmp_path_factory.mktemp("refined") / "tiny-refined"
    report = refine_city(city, out, store_dir=store, workers=2, progress=False)
    return city, store, out, report


def test_refined_positions_and_yaws_beat_the_stored_metadata(refined):
    city, _, out, _ = refined
    before_m, before_deg = node_errors(city, load_synth_city(city).graph)
    after_m, after_deg = node_errors(city, load_graph(out / "graph.json"))
    assert np.median(before_m) > 1.0                       # the task is real: metre-level stored errors
    assert np.median(after_m) <= 0.15 and np.percentile(after_m, 90) <= 0.5
    assert np.median(after_deg) <= 0.3 < np.median(before_deg)


def test_no_node_worse_than_its_prior_by_two_sigma_and_sigmas_cover_the_errors(refined):
    city, _, out, report = refined
    before_m, _ = node_errors(city, load_synth_city(city).graph)
    after_m, _ = node_errors(city, load_graph(out / "graph.json"))
    assert np.all(after_m <= before_m + 2 * PRIOR_SIGMA_M)
    sigma = np.array([n["sigma_xy_m"] for n in report["nodes"]])
    assert np.all(sigma > 0) and np.mean(after_m <= 3 * sigma) >= 0.8


def test_refined_graph_keeps_the_schema_and_resolves_images(refined):
    city, _, out, _ = refined
    old, new = load_graph(city / "graph.json"), load_graph(out / "graph.json")
    assert new.node_ids == old.node_ids and len(new.edges) == len(old.edges)
    assert [(e.u, e.v, e.secondary) for e in new.edges] == [(e.u, e.v, e.secondary) for e in old.edges]
    sig = new.metadata["refine"]["sigma_xy_m"]
    assert len(sig) == new.num_nodes and all(s > 0 for s in sig)
    for ref in new.street_images[:5] + new.satellite_images[:5]:
        assert ref.startswith("source/") and (out / ref).is_file()     # inside OUT: loads with no opt-in
    assert (out / "source" / "panoramas").is_symlink() and not (out / "source" / "refined").exists()
    # The refined folder is a synthetic city too: truth loads with the refined values as "stored".
    truth = load_synth_city(out)
    assert truth.nodes[0].stored_lat == pytest.approx(float(new.lat[0]))
    assert load_image(truth.queries[0].image).shape[2] == 3


def test_a_refined_city_precomputes_and_localises_through_its_links(refined, tmp_path):
    """A refined city is a city like any other under the confinement of input paths: a store is built from the
    images reached through OUT/source/, and a query localises against it (the nodes of one query's edge, as a city
    of their own beside the refined one: seconds, not the whole city's precompute)."""
    from dataclasses import replace

    from peng_geo import PEnG, PipelineConfig
    from peng_geo.evaluate import synth_queries
    from peng_geo.graph.io import save_graph
    from peng_geo.references.precompute import precompute
    _, _, out, _ = refined
    g = load_graph(out / "graph.json")                  # no opt-in: every path is inside OUT
    q = synth_queries(load_synth_city(out), limit=1)[0]
    edge = g.edges[q.truth.edge]
    chain = [edge.u, *edge.secondary, edge.v]
    part = tmp_path / "part"
    part.mkdir()
    (part / "source").symlink_to(out / "source", target_is_directory=True)   # a link inside the folder: followed
    meta = {k: v for k, v in g.metadata.items() if k != "refine"}            # its per-node lists are the city's
    save_graph(CityGraph.from_chains(node_ids=[g.node_ids[i] for i in chain], lat=g.lat[chain], lon=g.lon[chain],
                                     chains=[list(range(len(chain)))], yaw_deg=g.yaw_deg[chain], frame=g.frame,
                                     street_images=[g.street_images[i] for i in chain], metadata=meta),
               part / "graph.json")
    precompute(part, workers=1, progress=False)
    fix = PEnG(part, PipelineConfig(retrieval="oracle")).localise_query(replace(q, truth=replace(q.truth, edge=0)))
    assert fix.success, fix.reason
    assert np.linalg.norm(fix.position[:2] - q.truth.position[:2]) < 1.0


def test_colmap_export_opens_matches_graph_and_reprojects(refined):
    pycolmap = pytest.importorskip("pycolmap")
    from peng_geo.references.store import ReferenceStore
    city, store_dir, out, report = refined
    rec = pycolmap.Reconstruction(str(out / "colmap"))
    graph = load_graph(out / "graph.json")
    store = ReferenceStore.open(city, store_dir)
    assert rec.num_images() == len(store.all_views()) and rec.num_points3D() > 1000
    xy = graph.xy
    threshold = store.config.priors.triangulation_max_error_px
    worst = 0.0
    for image in rec.images.values():
        view = store.view(Path(image.name).stem)
        pose = image.cam_from_world()
        R, t = pose.rotation.matrix(), pose.translation
        centre = -R.T @ t
        assert np.allclose(centre, [*xy[view.node], 2.5], atol=1e-3)
        expected_yaw = view.heading_deg + (graph.yaw_deg[view.node] - store.graph.yaw_deg[view.node])
        assert np.allclose(R, camera_rotation(expected_yaw), atol=1e-6)
        cam = rec.cameras[image.camera_id]
        for p2 in image.points2D:
            if p2.has_point3D():
                X = rec.points3D[p2.point3D_id].xyz
                worst = max(worst, float(np.linalg.norm(cam.img_from_cam(R @ X + t) - p2.xy)))
    assert worst <= threshold + 1e-6


def test_rerun_resumes_from_the_cache(refined, tmp_path):
    city, store, out, report = refined
    again = refine_city(city, out, store_dir=store, workers=1, progress=False)
    assert again["timings"]["satellite_s"] < 0.2 * report["timings"]["satellite_s"]
    a, b = report["nodes"], again["nodes"]
    assert [n["dx_m"] for n in a] == pytest.approx([n["dx_m"] for n in b], abs=1e-9)


def _corrupt_copy(city: Path, folder: Path) -> tuple[Path, dict[str, str]]:
    """A copy of ``city`` (same graph.json, so the store still fits) whose satellite folder has three bad tiles."""
    folder.mkdir()
    for name in ("graph.json", "manifest.json", "synth.json"):
        shutil.copy(city / name, folder / name)
    for sub in ("panoramas", "queries"):
        (folder / sub).symlink_to((city / sub).resolve())
    shutil.copytree(city / "satellite", folder / "satellite")
    graph = load_graph(city / "graph.json")
    sec = [int(i) for i in graph.secondary_indices()]
    bad = {graph.node_ids[sec[3]]: "blank", graph.node_ids[sec[20]]: "noise", graph.node_ids[sec[35]]: "other"}
    rng = np.random.default_rng(0)
    for nid, how in bad.items():
        path = folder / graph.satellite_images[graph.index_of(nid)]
        tile = load_image(path)
        if how == "blank":
            tile = np.full_like(tile, 128)
        elif how == "noise":
            tile = rng.integers(0, 256, tile.shape, dtype=np.uint8)
        else:   # a tile from the far side of the city
            far = int(np.argmax(np.linalg.norm(graph.xy - graph.xy[graph.index_of(nid)], axis=1)))
            tile = load_image(city / graph.satellite_images[far])
        save_image(path, tile)
    return folder, bad


def test_corrupted_tiles_fall_back_to_priors_flagged(tiny_store, tmp_path):  # noqa: F811
    city, store, _ = tiny_store
    bad_city, bad = _corrupt_copy(city, tmp_path / "bad-city")
    opts = RefineOptions(junctions=False, colmap=False)
    report = refine_city(bad_city, tmp_path / "out", opts, store_dir=store, workers=2, progress=False)
    by_id = {n["id"]: n for n in report["nodes"]}
    before_m, _ = node_errors(city, load_synth_city(city).graph)
    after_m, _ = node_errors(city, load_graph(tmp_path / "out" / "graph.json"))
    graph = load_graph(city / "graph.json")
    for nid in bad:
        node = by_id[nid]
        assert node["prior_fallback"] and node["satellite"]["status"] in ("rejected", "outlier"), node
        i = graph.index_of(nid)
        assert after_m[i] <= before_m[i] + 2 * PRIOR_SIGMA_M
    assert by_id[[k for k, v in bad.items() if v == "blank"][0]]["satellite"]["reason"].startswith("the satellite "
                                                                                                   "tile is blank")


def test_registration_recovers_a_known_tile_shift(tiny_dir):  # noqa: F811
    """Shift a tile by a known number of pixels: the registered offset moves by exactly that (truth by construction)."""
    city = load_synth_city(tiny_dir)
    n = city.nodes[5]
    pano, tile = load_image(n.panorama), load_image(n.satellite)
    opts = SatelliteOptions(yaw_range_deg=0)
    base = register_to_tile(pano, tile, city.graph.yaw_deg[5], 2.5, opts)
    shifted = register_to_tile(pano, np.roll(tile, (10, -15), axis=(0, 1)), city.graph.yaw_deg[5], 2.5, opts)
    # Content moved 15 px west and 10 px south: the camera appears 3 m further west and 2 m further south.
    assert base.accepted and shifted.accepted
    assert np.allclose(shifted.offset_m - base.offset_m, [-3.0, -2.0], atol=0.1)
    truth = n.pose.center[:2] - n.satellite_centre_xy
    assert np.linalg.norm(base.offset_m - truth) < 0.3


def test_a_perspective_photo_registers_to_its_tile(tiny_dir):  # noqa: F811
    """A reference that is a perspective photo (cut here from the panorama, looking 20 deg down the road) sees only
    the ground in its view; it still finds the camera on the tile, and a known tile shift moves it by exactly that."""
    from peng_geo.imagery import perspective_crop

    city = load_synth_city(tiny_dir)
    n, yaw = city.nodes[5], float(city.graph.yaw_deg[5])
    photo = perspective_crop(load_image(n.panorama), yaw, 90.0, yaw, -20.0, (640, 480)).image
    tile = load_image(n.satellite)
    opts = SatelliteOptions(yaw_range_deg=0, photo_hfov_deg=90.0, photo_pitch_deg=-20.0)
    base = register_to_tile(photo, tile, yaw, 2.5, opts)
    shifted = register_to_tile(photo, np.roll(tile, (10, -15), axis=(0, 1)), yaw, 2.5, opts)
    assert base.accepted and shifted.accepted
    assert np.allclose(shifted.offset_m - base.offset_m, [-3.0, -2.0], atol=0.1)
    assert np.linalg.norm(base.offset_m - (n.pose.center[:2] - n.satellite_centre_xy)) < 0.3
    # Looking up at the sky it sees no ground: rejected, saying which settings to check.
    skyward = register_to_tile(photo, tile, yaw, 2.5, SatelliteOptions(yaw_range_deg=0, photo_hfov_deg=40.0,
                                                                     photo_pitch_deg=30.0))
    assert not skyward.accepted and "no ground" in skyward.reason and "--photo-pitch" in skyward.reason


def test_bad_options_and_folders_are_refused(tiny_store, tmp_path):  # noqa: F811
    city, store, _ = tiny_store
    with pytest.raises(RefineError, match="yaw_step_deg"):
        SatelliteOptions(yaw_step_deg=0)
    with pytest.raises(RefineError, match="city folder itself"):
        refine_city(city, city, store_dir=store, progress=False)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x.txt").write_text("x")
    with pytest.raises(RefineError, match="not empty"):
        refine_city(city, tmp_path / "busy", store_dir=store, progress=False)
    with pytest.raises(RefineError, match="workers"):
        refine_city(city, tmp_path / "o", workers=0)


def _straight_road_problem(use_scale: bool, spacings_m: np.ndarray | None = None, ratio_sign: float = 1.0):
    """A straight east-bound road of 11 references (10 m apart, or ``spacings_m`` (10,)) whose stored positions drift
    along the road by up to 1.8 m; only the two junctions have (exact) satellite fixes; relative poses and spacing
    ratios are exact (``ratio_sign`` -1 flips every log ratio: a planted sign slip). Returns the true positions
    (11, 2) and the solved ones."""
    from peng_geo.geo import LocalFrame
    from peng_geo.references.adjustment import AdjustOptions, Problem, _rotations
    from peng_geo.references.observations import RelativeObservation, ScaleObservation
    from peng_geo.refine.satellite import RegistrationResult

    spacings_m = np.full(10, 10.0) if spacings_m is None else np.asarray(spacings_m, dtype=float)
    true_xy = np.column_stack([np.concatenate([[0.0], np.cumsum(spacings_m)]), np.zeros(11)])
    drift = 1.5 * np.sin(np.linspace(0.0, np.pi, 11)) + 0.3
    stored_xy = true_xy + np.column_stack([drift, np.zeros(11)])
    frame = LocalFrame(52.52, 13.40)
    lat, lon = frame.to_latlon(stored_xy)
    graph = CityGraph.from_chains(node_ids=[f"n{i}" for i in range(11)], lat=lat, lon=lon,
                                  chains=[list(range(11))], yaw_deg=np.full(11, 90.0), frame=frame,
                                  metadata={"gnss_sigma_m": 1.5, "yaw_sigma_deg": 2.0})
    stored_xy = graph.xy
    registrations = {i: RegistrationResult(true_xy[i] - stored_xy[i], np.eye(2) * 1e-4, 0.0, float("nan"), 1.0,
                                           3.0, True, "") for i in (0, 10)}
    R_cam = _rotations(np.array([90.0]))[0]
    relative = [RelativeObservation(f"n{i}", f"n{i + 1}", i, i + 1, 90.0, 90.0, np.eye(3),
                                    R_cam @ np.array([1.0, 0.0, 0.0]), 200, "edge") for i in range(10)]
    # log |C_c - C_b| / |C_b - C_a| of each consecutive triplet (a, b, c) = (i, i + 1, i + 2)
    scales = [ScaleObservation(i, i + 1, i + 2, ratio_sign * float(np.log(spacings_m[i + 1] / spacings_m[i])), 0.003,
                               50) for i in range(9)]
    problem = Problem(graph, stored_xy, registrations, relative, 2.5, AdjustOptions(use_scale=use_scale), scales)
    solution = problem.solve()
    return true_xy, stored_xy + solution.dxy


def test_spacing_ratios_carry_the_junction_fixes_along_a_straight_road():
    # Directions of collinear cameras say nothing about their spacing: without the ratios the mid-block drift stays.
    true_xy, without = _straight_road_problem(use_scale=False)
    assert np.max(np.hypot(*(without - true_xy).T)) > 0.5
    true_xy, with_ratios = _straight_road_problem(use_scale=True)
    assert np.max(np.hypot(*(with_ratios - true_xy).T)) < 0.1      # the GNSS prior still pulls a little


def test_unequal_spacings_are_recovered_and_a_flipped_ratio_sign_is_not():
    """References 7, 13, 7, 13, ... m apart (log ratios +-0.62, not the 0 of equal spacing): the ratios as measured put
    every reference within 0.1 m; the same ratios with their sign flipped (a slip in which camera is a, which c) cannot
    be satisfied together with the junction fixes and leave metres of error."""
    spacings = np.array([7.0, 13.0] * 5)
    true_xy, solved = _straight_road_problem(True, spacings)
    assert np.max(np.hypot(*(solved - true_xy).T)) < 0.1
    true_xy, flipped = _straight_road_problem(True, spacings, ratio_sign=-1.0)
    assert np.max(np.hypot(*(flipped - true_xy).T)) > 1.0


def test_spacing_ratios_measured_from_the_store_match_the_true_spacing(tiny_store):  # noqa: F811
    from peng_geo.references.store import ReferenceStore
    from peng_geo.refine.relative import edge_scale_observations

    city, store_dir, _ = tiny_store
    store = ReferenceStore.open(city, store_dir)
    truth = load_synth_city(city)
    true_xy = np.array([n.pose.center[:2] for n in truth.nodes])
    obs = [o for e in range(len(store.graph.edges)) for o in edge_scale_observations(store, e)]
    assert len(obs) >= 20
    true_log = np.array([np.log(np.linalg.norm(true_xy[o.node_c] - true_xy[o.node_b])
                                / np.linalg.norm(true_xy[o.node_b] - true_xy[o.node_a])) for o in obs])
    error = np.abs(np.array([o.log_ratio for o in obs]) - true_log)
    # The stored positions are metres off (ratios up to ~30 % wrong); the measured ones are within about 1 %.
    stored_log = np.array([np.log(np.linalg.norm(store.graph.xy[o.node_c] - store.graph.xy[o.node_b])
                                  / np.linalg.norm(store.graph.xy[o.node_b] - store.graph.xy[o.node_a])) for o in obs])
    assert np.median(np.abs(stored_log - true_log)) > 0.05
    assert np.median(error) < 0.01 and np.mean(error < 3 * 1.5 * np.array([o.sigma for o in obs])) >= 0.8


@pytest.mark.slow
def test_photos_register_with_their_own_cameras_and_an_attitude_from_their_lines(photo_dir):  # noqa: F811
    """Reference photos at varied FOV, principal point, pitch (-5 to 15 deg) and roll, registered over every 6th
    node (truth: the manifest's true minus stored position) four ways. The stored pitch and roll are ~1 deg off,
    which moves a photo's ground 10-20 m ahead by metres. Projected with each photo's own camera from graph.json and
    its pitch and roll from its vertical lines (the default), they land on their tile far closer than with the
    correlation search over pitch and roll alone, which is itself closer than the stored attitude as given; and with
    their own cameras far more often than with one assumed camera (a 90 deg level pinhole). (Measured on the whole
    city: median 0.25 m with the lines, 0.84 m with the search alone; on these 24 nodes see the assertions.)"""
    from peng_geo.refine.attitude import photo_attitude, with_line_attitudes
    from peng_geo.refine.satellite import PhotoGeometry

    city = load_synth_city(photo_dir)
    graph = load_graph(photo_dir / "graph.json")
    ways = {"lines": (SatelliteOptions(), True), "search": (SatelliteOptions(), True),
            "stored": (SatelliteOptions(attitude_range_deg=0.0), True), "assumed": (SatelliteOptions(), False)}
    err: dict[str, list[float]] = {name: [] for name in ways}
    for n in city.nodes[::6]:
        street, tile = load_image(n.image), load_image(n.satellite)
        truth = n.pose.center[:2] - n.satellite_centre_xy
        tilted = with_line_attitudes(graph, {n.index: photo_attitude(street, graph.cameras[n.index], 2.0)})
        for name, (opts, own_camera) in ways.items():
            camera = (tilted if name == "lines" else graph).cameras[n.index]
            photo = PhotoGeometry.resolve(camera, street.shape[1::-1], opts) if own_camera else None
            if photo is not None and name != "lines":
                assert photo.camera.size == (1024, 768) and np.isclose(photo.pitch_deg, n.stored_pitch_deg)
                assert photo.attitude_sigma_deg is None       # unknown: the search covers attitude_range_deg
            r = register_to_tile(street, tile, n.stored_yaw_deg, 2.5, opts, photo)
            err[name].append(float(np.linalg.norm(r.offset_m - truth)) if r.accepted else np.inf)
    close = {name: int(np.sum(np.array(e) < 1.0)) for name, e in err.items()}
    assert close["search"] >= 0.25 * len(city.nodes[::6]) and close["search"] >= 2 * close["assumed"], close
    assert close["lines"] >= close["search"], close
    med = {name: float(np.median(e)) for name, e in err.items()}
    assert med["lines"] < 0.5 and med["lines"] < 0.6 * med["search"], med
    assert med["search"] < 0.6 * med["stored"], med


@pytest.mark.slow
def test_a_refined_photo_city_keeps_its_cameras_tilts_them_by_their_lines_and_cuts_the_errors(  # noqa: F811
        photo_dir, tmp_path):
    """Refining a photo city without a store (satellite only) uses most registrations, writes a city that loads as a
    synthetic city (the refined manifest keeps the photo fields), keeps the photos' posed cameras (intrinsics,
    height), replaces their stored pitch and roll (~1 deg off) by their lines' with a sigma that covers the truth,
    and cuts the references' position error against the truth. Two edges (29 nodes) of the photo city, not all 141: the
    registrations are per node, so the whole city tells nothing more (measured: 17 of 29 used, median error 1.19 m ->
    0.49 m; the whole city: 101 of 141, 1.87 m -> 0.55 m, in 178 s instead of 31 s)."""
    from peng_geo.evaluate import reference_position_errors
    from peng_geo.refine import AdjustOptions

    part = city_part(photo_dir, tmp_path / "part", edges=[0, 1])
    graph = load_graph(part / "graph.json")
    assert graph.num_nodes >= 25 and all(c is not None for c in graph.cameras)
    out = tmp_path / "refined"
    report = refine_city(part, out, RefineOptions(adjust=AdjustOptions(use_relative=False), colmap=False,
                                                  heading_check=False), workers=2, progress=False)
    assert report["satellite"]["used"] > 0.4 * graph.num_nodes
    refined = load_graph(out / "graph.json")
    keep = ("fx", "fy", "cx", "cy", "width", "height", "height_m")
    assert all([getattr(a, f) for f in keep] == [getattr(b, f) for f in keep]      # photos stay posed cameras
               for a, b in zip(refined.cameras, graph.cameras))
    tilted = [c.sources.get("pitch_deg") == "lines" and c.attitude_sigma_deg is not None for c in refined.cameras]
    assert sum(tilted) >= 0.9 * graph.num_nodes and report["attitude"]["from_lines"] == sum(tilted)
    # nothing states the stored tilt's accuracy here: the assumed 2 deg is used and announced
    from peng_geo.refine.attitude import assumed_prior_warning
    assert report["attitude"]["prior_sigma_from"] == {"camera": 0, "graph": 0, "configured": 0,
                                                      "assumed": graph.num_nodes}
    warning = assumed_prior_warning(report["attitude"])
    assert f"of {graph.num_nodes} photo(s) state no accuracy: 2 deg assumed" in warning
    city, out_city = load_synth_city(part), load_synth_city(out)
    tilt_before = np.array([abs(n.stored_pitch_deg - n.pitch_deg) for n in city.nodes])
    tilt_after = np.array([abs(c.pitch_deg - n.pitch_deg) for c, n in zip(refined.cameras, city.nodes)])
    sigma = np.array([c.attitude_sigma_deg or np.inf for c in refined.cameras])
    assert np.median(tilt_after) < 0.3 * np.median(tilt_before), (np.median(tilt_before), np.median(tilt_after))
    assert np.mean(tilt_after <= 3 * sigma) >= 0.85
    assert np.allclose([n.stored_pitch_deg for n in out_city.nodes], [c.pitch_deg for c in refined.cameras])
    before = reference_position_errors(city)
    after = reference_position_errors(out_city)          # the refined manifest keeps photo fields
    assert np.median(after) < 0.6 * np.median(before), (np.median(before), np.median(after))
