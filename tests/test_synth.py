"""The synthetic city: data set on disk, determinism, resumability, exact geometry of panoramas, queries and
satellite tiles."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from peng_geo.errors import SynthError
from peng_geo.imagery import camera_rotation, pano_pixel_from_direction
from peng_geo.synth import load_synth_city
from peng_geo.synth.dataset import generate_city, render_task
from peng_geo.synth.render import Scene, render_panorama, render_perspective, render_satellite, walls_from_footprints
from peng_geo.synth.textures import GroundRaster, TextureAtlas
from solvers import Camera, Pose


# ---------------------------------------------------------------------------------------------------- data set
def test_tiny_city_on_disk_is_complete_and_loads(tiny_dir):
    city = load_synth_city(tiny_dir)
    assert city.graph.num_nodes == 69 and len(city.nodes) == 69 and len(city.queries) == 12
    for n in city.nodes:
        assert n.panorama.is_file() and n.satellite.is_file()
    pano = city.panorama(0)
    assert pano.shape == (512, 1024, 3)
    assert city.satellite(0).shape == (250, 250, 3)
    for k, q in enumerate(city.queries):
        img = city.query_image(k)
        assert img.shape == (q.camera.height, q.camera.width, 3)
        assert np.isclose(q.camera.hfov_deg, 90.0)
    assert not list(tiny_dir.rglob(".*.tmp")), "no temp file may survive a finished run"


def test_queries_lie_between_reference_nodes_with_consistent_ground_truth(tiny_dir):
    city = load_synth_city(tiny_dir)
    true_graph = city.true_graph()
    spec = city.config["difficulty_spec"]
    for q in city.queries:
        xy = true_graph.frame.to_xy(q.lat, q.lon)
        assert np.allclose(q.pose.center[:2], xy, atol=1e-6) and np.isclose(q.pose.center[2], 2.5)
        # Never at a reference node: at least 1.5 m along the edge from every node of its edge.
        e = true_graph.edges[q.edge]
        stops = np.array([0.0, *e.offsets_m, e.length_m])
        assert np.min(np.abs(stops - q.along_m)) >= 1.5 - 1e-9
        # The edge point at along_m plus the lateral offset is the camera position.
        lat, lon = true_graph.edge_point(q.edge, q.along_m)
        centre = true_graph.frame.to_xy(lat, lon)
        assert np.isclose(np.linalg.norm(xy - centre), abs(q.lateral_m), atol=1e-3)
        assert np.allclose(q.pose.R, camera_rotation(q.yaw_deg), atol=1e-9)
        # Not at any reference node of any edge either, and facing along the road (u -> v when forward).
        assert np.min(np.linalg.norm(true_graph.xy - xy, axis=1)) >= 1.5 - 1e-9
        road = true_graph.edge_direction_deg(q.edge, q.along_m) + (0.0 if q.forward else 180.0)
        assert abs((q.yaw_deg - road + 180) % 360 - 180) <= spec["yaw_jitter_deg"] + 1e-9


def test_realistic_metadata_is_noisy_and_truth_is_exact(tiny_dir):
    city = load_synth_city(tiny_dir)
    from peng_geo.graph import build_grid_graph
    exact = build_grid_graph(2, 2, (70.0, 50.0), rotation_deg=29.0, secondary_spacing_m=10.0)
    truth = np.array([[n.lat, n.lon] for n in city.nodes])
    assert np.allclose(truth, np.stack([exact.lat, exact.lon], 1), atol=1e-12)
    err = city.graph.xy - exact.xy
    assert 0.5 < np.std(err) < 3.0, "realistic references carry ~1.5 m GNSS-like error"
    recorded = np.array([[n.stored_lat, n.stored_lon] for n in city.nodes])
    assert np.allclose(recorded, np.stack([city.graph.lat, city.graph.lon], 1), atol=1e-12)
    yaw_err = (city.graph.yaw_deg - exact.yaw_deg + 180) % 360 - 180
    assert 0.5 < np.std(yaw_err) < 5.0


def test_gnss_errors_are_correlated_along_a_drive():
    """Consecutive references of one edge (10 m apart, 60 m correlation length) share most of their error: the
    step between neighbours is far smaller than independent errors would give (sqrt(2) sigma)."""
    from peng_geo.synth.dataset import PRESETS
    from peng_geo.synth.noise import metadata_errors
    graph = PRESETS["demo"].graph(None)
    dxy, dyaw = metadata_errors(graph, 1.5, 60.0, 2.0, seed=0)
    steps = np.concatenate([np.diff(dxy[list(e.secondary)], axis=0) for e in graph.edges])
    sec = np.concatenate([list(e.secondary) for e in graph.edges])
    assert 1.2 < np.std(dxy[sec]) < 1.8 and 1.6 < np.std(dyaw) < 2.4
    assert np.std(steps) < 0.75 * np.std(dxy[sec]), "neighbouring GNSS fixes must share most of their error"


def test_easy_metadata_is_exact():
    from peng_geo.synth.dataset import make_plan
    plan = make_plan("tiny", 0, "easy")
    assert np.allclose(plan.stored.xy, plan.graph.xy, atol=1e-6)
    assert np.allclose(plan.stored.yaw_deg, plan.graph.yaw_deg)


def test_rerun_resumes_and_same_seed_gives_identical_bytes(tiny_dir, tmp_path):
    """Copy the finished city, delete some images and the manifest (as a crash would leave it), rerun in this
    process with one worker: only the missing images are rendered, and they are byte-identical to the ones the
    two-process run wrote."""
    import shutil
    work = tmp_path / "tiny"
    shutil.copytree(tiny_dir, work)
    victims = [work / "panoramas" / "E3S2.jpg", work / "satellite" / "J1_1.jpg", work / "queries" / "q00003.jpg"]
    originals = [v.read_bytes() for v in victims]
    victims[0].unlink()
    victims[1].write_bytes(originals[1][: len(originals[1]) // 2])          # cut short: must not be trusted
    victims[2].write_bytes(b"")
    (work / "manifest.json").unlink()
    (work / "panoramas" / ".E3S2.jpg.tmp").write_bytes(b"half a file")     # a crash mid-write
    summary = generate_city(work, preset="tiny", seed=0, difficulty_name="realistic", workers=1, progress=False)
    assert summary["skipped"] == summary["images"] - 3
    for v, data in zip(victims, originals):
        assert v.read_bytes() == data
    assert (work / "manifest.json").read_bytes() == (tiny_dir / "manifest.json").read_bytes()


def test_rerun_with_other_settings_is_refused(tiny_dir, tmp_path):
    import shutil
    work = tmp_path / "tiny"
    shutil.copytree(tiny_dir, work)
    with pytest.raises(SynthError, match="other settings"):
        generate_city(work, preset="tiny", seed=1, workers=1, progress=False)


def test_an_interrupted_rerun_leaves_no_manifest_claiming_a_complete_city(tiny_dir, tmp_path, monkeypatch):
    """A finished city loses an image; the rerun that would restore it crashes: the old manifest must be gone, so
    the loader says the folder is incomplete instead of handing out a missing image."""
    import shutil
    from peng_geo.synth import dataset
    work = tmp_path / "tiny"
    shutil.copytree(tiny_dir, work)
    (work / "queries" / "q00001.jpg").unlink()

    def crash(plan):
        raise KeyboardInterrupt
    monkeypatch.setattr(dataset, "build_city_for", crash)
    with pytest.raises(KeyboardInterrupt):
        generate_city(work, preset="tiny", seed=0, difficulty_name="realistic", workers=1, progress=False)
    with pytest.raises(SynthError, match="did not finish"):
        load_synth_city(work)


def test_folders_not_made_for_this_city_are_refused(tiny_dir, tmp_path):
    import shutil
    bad_cfg = tmp_path / "bad_cfg"
    bad_cfg.mkdir()
    (bad_cfg / "synth.json").write_text("{\"format\": \"peng")
    with pytest.raises(SynthError, match="not valid JSON"):
        generate_city(bad_cfg, preset="tiny", seed=0, workers=1, progress=False)
    foreign = tmp_path / "foreign"
    (foreign / "panoramas").mkdir(parents=True)
    with pytest.raises(SynthError, match="no synth.json"):
        generate_city(foreign, preset="tiny", seed=0, workers=1, progress=False)
    with pytest.raises(SynthError, match=">= 0"):
        generate_city(tmp_path / "neg", preset="tiny", seed=0, n_queries=-1, progress=False)
    assert not (tmp_path / "neg").exists()


def test_a_corrupt_manifest_is_reported_not_trusted(tiny_dir, tmp_path):
    import shutil
    work = tmp_path / "tiny"
    shutil.copytree(tiny_dir, work)
    man = work / "manifest.json"
    text = man.read_text()
    man.write_text(text[: len(text) // 2])
    with pytest.raises(SynthError, match="not valid JSON"):
        load_synth_city(work)
    doc = json.loads(text)
    del doc["queries"][0]["along_m"]
    man.write_text(json.dumps(doc))
    with pytest.raises(SynthError, match="malformed entry"):
        load_synth_city(work)


def test_panoramas_on_disk_are_taken_at_the_true_pose_with_the_streetlearn_yaw(tiny_dir, tiny_model):
    """A perspective crop of a panorama file (cut by ``peng_geo.imagery`` at the manifest's true yaw) matches a
    direct render from the manifest's true pose, and clearly less one from the noisy stored pose of graph.json."""
    from peng_geo.imagery import perspective_crop
    city = load_synth_city(tiny_dir)
    cam = Camera.from_fov(90.0, 320, 240)
    worst = max(city.nodes, key=lambda n: np.hypot(*city.graph.xy[n.index] - n.pose.center[:2]))
    assert np.hypot(*city.graph.xy[worst.index] - worst.pose.center[:2]) > 1.0
    for look in (-90.0, 0.0, 90.0):
        yaw = worst.yaw_deg + look
        crop = perspective_crop(city.panorama(worst.index), worst.yaw_deg, 90.0, yaw, size=(320, 240)).image
        diffs = []
        for xy in (worst.pose.center[:2], city.graph.xy[worst.index]):
            view = render_perspective(tiny_model.scene_ref, cam, xy, yaw).image
            diffs.append(np.mean(np.abs(crop.astype(float) - view)))
        assert diffs[0] < 5.0 and diffs[0] < 0.3 * diffs[1], (look, diffs)


def test_sky_has_no_seam_where_the_azimuth_wraps():
    from peng_geo.synth.textures import sky_texture
    sky = sky_texture(np.random.default_rng(3), 150.0, 52.0, 0.6).astype(float)
    step = np.abs(np.diff(sky, axis=1)).mean(axis=(0, 2))
    wrap = np.abs(sky[:, 0] - sky[:, -1]).mean()
    assert wrap < 3 * np.median(step) + 0.5, (wrap, np.median(step))


def test_query_placement_on_a_too_dense_graph_fails_clearly():
    from peng_geo.graph import build_grid_graph
    from peng_geo.synth.layout import build_layout
    from peng_geo.synth.queries import DIFFICULTIES, place_queries
    graph = build_grid_graph(1, 1, (40.0, 40.0), secondary_spacing_m=2.5)
    with pytest.raises(SynthError, match="placed only"):
        place_queries(graph, build_layout(graph, 0), 5, DIFFICULTIES["easy"], 0)


def test_different_seed_gives_a_different_city(tiny_plan, tiny_model):
    from peng_geo.synth.layout import build_layout
    a, b = build_layout(tiny_plan.graph, 0), build_layout(tiny_plan.graph, 1)
    assert len(a.buildings) != len(b.buildings) or not np.allclose(a.buildings[0].footprint, b.buildings[0].footprint)


def test_render_is_deterministic_in_process(tiny_plan, tiny_model):
    a, _ = render_task(tiny_plan, tiny_model, "query", 0)
    b, _ = render_task(tiny_plan, tiny_model, "query", 0)
    assert np.array_equal(a, b)


def test_buildings_stay_out_of_road_corridors(tiny_model):
    """No building footprint intrudes into a carriageway or sidewalk, heights lie in [5, 80] m."""
    from peng_geo.synth.layout import _Corridors, _footprint_samples
    lay = tiny_model.layout
    corr = _Corridors(lay.roads)
    assert len(lay.buildings) > 40
    for b in lay.buildings:
        assert 5.0 <= b.height_m <= 80.0
        assert not corr.intrudes(_footprint_samples(b.footprint, 0.5), tolerance_m=0.35)


# ---------------------------------------------------------------------------------------------------- geometry
def _box_scene(footprint: np.ndarray, height: float) -> Scene:
    """One white box on a black ground under a black sky, no haze: the box's silhouette is the only edge."""
    atlas = TextureAtlas()
    white = atlas.add(np.full((8, 8, 3), 255, np.uint8), 1.0)
    black = atlas.add(np.zeros((8, 8, 3), np.uint8), 1.0)
    atlas.freeze()
    walls = walls_from_footprints([footprint], [height], [[white] * 4], lambda n: np.ones(len(n)))
    return Scene(walls=walls, atlas=atlas, ground_tex=black, ground_rect=(-500, -500, 500, 500), sky_tex=black,
                 haze_m=1e12)


def _silhouette_corner(mask: np.ndarray, side: str) -> tuple[float, float]:
    """Locate the top corner of a box's left (or right) silhouette edge in a binary image: the vertical edge's
    column boundary, and the top edge's row boundary fitted over the 12 columns next to it and evaluated there."""
    cols = np.flatnonzero(mask.any(axis=0))
    edge_col = cols[0] if side == "left" else cols[-1]
    u = edge_col - 0.5 if side == "left" else edge_col + 0.5
    near = np.arange(edge_col + 1, edge_col + 13) if side == "left" else np.arange(edge_col - 12, edge_col)
    tops = np.array([np.flatnonzero(mask[:, c])[0] - 0.5 for c in near])
    fit = np.polyfit(near.astype(float), tops, 2)
    return u, float(np.polyval(fit, u))


@pytest.mark.parametrize("yaw", [3.0, 95.0, 300.0])
def test_facade_corner_lands_on_the_predicted_panorama_pixel(yaw):
    # Counter-clockwise footprint ahead of the camera, its south wall seen nearly head-on: the corners of the
    # silhouette are where that wall's top edge meets its vertical edges.
    fp = np.array([[-6.1, 13.7], [6.3, 14.1], [6.0, 26.0], [-6.4, 26.2]])
    height = 21.0
    scene = _box_scene(fp, height)
    C = np.array([0.3, -0.7])
    img = render_panorama(scene, C, yaw, 1664, 832).image
    mask = img[:, :, 0] > 127
    for side, pick in (("left", np.argmin), ("right", np.argmax)):
        # The silhouette's left (right) edge is the footprint corner with the smallest (largest) relative bearing.
        rel = (np.degrees(np.arctan2(fp[:, 0] - C[0], fp[:, 1] - C[1])) - yaw + 180) % 360 - 180
        corner = np.array([*fp[pick(rel)], height])
        expected = pano_pixel_from_direction((corner - [C[0], C[1], 2.5])[None], yaw, 1664, 832)[0]
        found = _silhouette_corner(mask, side)
        assert np.hypot(found[0] - expected[0], found[1] - expected[1]) < 1.0, (side, found, expected)


@pytest.mark.parametrize("fov", [70.0, 90.0, 120.0])
def test_facade_corner_lands_on_the_predicted_query_pixel(fov):
    fp = np.array([[-6.1, 13.7], [6.3, 14.1], [6.0, 26.0], [-6.4, 26.2]])
    height = 8.3                       # the top corners stay inside even the 70-degree view
    scene = _box_scene(fp, height)
    C, yaw = np.array([-0.2, 0.4]), 7.0
    cam = Camera.from_fov(fov, 640, 480)
    img = render_perspective(scene, cam, C, yaw).image
    mask = img[:, :, 0] > 127
    pose = Pose.from_center(camera_rotation(yaw), np.array([C[0], C[1], 2.5]))
    for side, pick in (("left", np.argmin), ("right", np.argmax)):
        rel = (np.degrees(np.arctan2(fp[:, 0] - C[0], fp[:, 1] - C[1])) - yaw + 180) % 360 - 180
        corner = np.array([*fp[pick(rel)], height])
        expected = cam.project((pose.R @ corner + pose.t)[None])[0]
        found = _silhouette_corner(mask, side)
        assert np.hypot(found[0] - expected[0], found[1] - expected[1]) < 1.0, (side, found, expected)


def test_occlusion_is_exact_a_near_low_box_hides_a_far_tall_one_only_below_its_top():
    """A 6 m box 10 m ahead in front of a 30 m box 40 m ahead: straight ahead, the rows between the near box's top
    and the far box's top see the far box, rows below the near top see the near box."""
    atlas = TextureAtlas()
    red = atlas.add(np.tile(np.array([255, 0, 0], np.uint8), (4, 4, 1)))
    green = atlas.add(np.tile(np.array([0, 255, 0], np.uint8), (4, 4, 1)))
    black = atlas.add(np.zeros((4, 4, 3), np.uint8))
    atlas.freeze()
    near = np.array([[-3.0, 10.0], [3.0, 10.0], [3.0, 14.0], [-3.0, 14.0]])[::-1].copy()
    far = np.array([[-8.0, 40.0], [8.0, 40.0], [8.0, 50.0], [-8.0, 50.0]])[::-1].copy()
    from peng_geo.synth.layout import _ccw
    near, far = _ccw(near)[0], _ccw(far)[0]
    walls = walls_from_footprints([near, far], [6.0, 30.0], [[red] * 4, [green] * 4], lambda n: np.ones(len(n)))
    scene = Scene(walls=walls, atlas=atlas, ground_tex=black, ground_rect=(-100, -100, 100, 100), sky_tex=black,
                  haze_m=1e12)
    cam = Camera.from_fov(60.0, 400, 400)
    img = render_perspective(scene, cam, np.zeros(2), 0.0).image
    col = img[:, 200]
    f = cam.fy
    row_near_top = cam.cy - f * (6.0 - 2.5) / 10.0
    row_far_top = cam.cy - f * (30.0 - 2.5) / 40.0
    row_near_bottom = cam.cy + f * 2.5 / 10.0
    r = np.arange(400)
    assert np.all(col[(r > row_near_top + 1) & (r < row_near_bottom - 1), 0] > 200)        # near box: red
    assert np.all(col[(r > row_far_top + 1) & (r < row_near_top - 1), 1] > 200)            # far box: green
    assert np.all(col[r < row_far_top - 1].max(axis=1) < 30)                                # sky above
    assert np.all(col[r > row_near_bottom + 1].max(axis=1) < 30)                            # ground below


def test_satellite_tile_scale_and_north_alignment(tiny_model):
    """Two roofs on a black ground, one 12 m x 6 m north-east of the tile centre and one 5 m x 8 m south-west:
    their centres must sit at column 124.5 + east / 0.2 and row 124.5 - north / 0.2 (north up, east right, 0.2 m
    per pixel) within half a pixel, and their extents match to the anti-aliased edge pixel."""
    from scipy import ndimage
    from peng_geo.synth.city import build_ortho
    from peng_geo.synth.layout import Building
    lay = tiny_model.layout
    c = np.array([3.0, -2.0])
    rects = [(5.0, 17.0, 8.0, 14.0), (-20.0, -15.0, -19.0, -11.0)]        # x0, x1, y0, y1 relative to c
    buildings = [Building(index=k, footprint=c + np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]), height_m=20.0,
                          front=0, style=0, seed=k + 1) for k, (x0, x1, y0, y1) in enumerate(rects)]
    one = dataclasses.replace(lay, buildings=buildings, vehicles=[])
    ground = GroundRaster(image=np.zeros((800, 800, 3), np.uint8), rect=(-50.0, -50.0, 50.0, 50.0), density=8.0)
    tile = render_satellite(build_ortho(one, ground, []), c, 250, 0.2).astype(float).mean(axis=2)
    labels, n = ndimage.label(tile > 25)
    assert n == 2
    found = []
    for k in (1, 2):
        rows, cols = np.nonzero(labels == k)
        found.append((cols.mean(), rows.mean(), cols.max() - cols.min() + 1, rows.max() - rows.min() + 1))
    for x0, x1, y0, y1 in rects:
        ex, ey = 124.5 + (x0 + x1) / 2 / 0.2, 124.5 - (y0 + y1) / 2 / 0.2
        best = min(found, key=lambda f: np.hypot(f[0] - ex, f[1] - ey))
        assert np.hypot(best[0] - ex, best[1] - ey) < 0.5, (best, ex, ey)
        assert abs(best[2] - (x1 - x0) / 0.2) <= 2 and abs(best[3] - (y1 - y0) / 0.2) <= 2, best


def test_satellite_tiles_on_disk_are_centred_on_the_stored_position(tiny_dir):
    man = json.loads((tiny_dir / "manifest.json").read_text())
    city = load_synth_city(tiny_dir)
    for n in man["nodes"][:5]:
        stored = city.graph.xy[n["index"]]
        assert np.allclose(n["satellite_centre_xy"], stored, atol=1e-6)


def test_cli_synth_resumes_a_finished_city(tiny_dir, capsys):
    from peng_geo.cli import main
    assert main(["synth", "--preset", "tiny", "--seed", "0", "--out", str(tiny_dir), "--quiet"]) == 0
    assert "150 images (150 already there)" in capsys.readouterr().out
    assert main(["synth", "--preset", "tiny", "--seed", "3", "--out", str(tiny_dir), "--quiet"]) == 2
