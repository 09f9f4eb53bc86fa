"""Reference photo mode of the synthetic city: every node's street image is one perspective photo (random heading,
pitch, roll, FOV, principal point) cropped from its panorama, with exact truth in the manifest; and the crop geometry
it rests on (``perspective_crop`` with roll and any intrinsics), checked against independent projections."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from peng_geo.errors import SynthError
from peng_geo.geo import angle_diff_deg
from peng_geo.graph.io import load_graph
from peng_geo.imagery import camera_rotation, pano_pixel_from_direction, perspective_crop, yaw_pitch_roll_deg
from peng_geo.synth import PhotoOptions, load_synth_city
from peng_geo.synth.dataset import generate_city, make_plan
from peng_geo.synth.photos import RefPhoto, render_reference_photo
from peng_geo.synth.render import render_panorama, render_panorama_window
from solvers import Camera


def _bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Sample ``img`` (H, W, C) float at pixel coordinates (N, 2) (OpenCV convention), bilinear, (N, C)."""
    m = np.asarray(uv, np.float32).reshape(1, -1, 2)
    return cv2.remap(img.astype(np.float32), m[..., 0], m[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_WRAP)[0]


# ---------------------------------------------------------------------------------------------------- crop geometry
def _coordinate_pano(w: int = 1024) -> np.ndarray:
    """A float32 panorama (w/2, w, 3) whose pixels hold their own (column, row) coordinates: a crop then shows
    exactly which panorama position each of its pixels sampled."""
    v, u = np.mgrid[0:w // 2, 0:w].astype(np.float32)
    return np.dstack([u, v, np.zeros_like(u)])


@pytest.mark.parametrize("yaw, pitch, roll", [(37.0, 8.0, -3.0), (200.0, -5.0, 25.0), (95.0, 14.0, 2.0)])
def test_crop_with_roll_and_off_centre_principal_point_samples_each_pixels_ray(yaw, pitch, roll):
    """Each pixel (u, v) of the crop samples the panorama where ``pano_pixel_from_direction`` puts the world ray
    R^T K^-1 [u, v, 1]; and a world direction projected through the crop's own Camera and pose lands where the
    crop sampled that direction's panorama position."""
    pano = _coordinate_pano()
    pano_yaw = yaw - 10.0             # keep the crop away from the panorama's seam (the coordinate ramp jumps there)
    cam = Camera(fx=410.0, fy=395.0, cx=331.7, cy=226.2, width=640, height=480)   # pp 12 / -13 px off centre
    crop = perspective_crop(pano, pano_yaw, None, yaw, pitch, roll_deg=roll, camera=cam)
    assert crop.image.shape == (480, 640, 3) and crop.camera == cam
    assert np.allclose(crop.pose.R, camera_rotation(yaw, pitch, roll)) and np.allclose(crop.pose.t, 0.0)
    rng = np.random.default_rng(1)
    # 1. pixel -> ray -> panorama pixel (independent of the crop's map code)
    u, v = rng.integers(0, 640, 300), rng.integers(0, 480, 300)
    rays = (crop.pose.R.T @ np.linalg.inv(cam.K) @ np.stack([u, v, np.ones_like(u)]).astype(float)).T
    expected = pano_pixel_from_direction(rays, pano_yaw, 1024, 512)
    assert np.abs(crop.image[v, u, :2] - expected).max() < 1 / 16        # remap's fixed-point weights: 1/32 px
    # 2. world direction -> crop pixel (project through the crop's Camera and pose) -> the sample found there
    dirs = rng.normal(size=(2000, 3))
    px = cam.project((crop.pose.R @ dirs.T).T)
    ok = np.isfinite(px).all(1) & (px[:, 0] > 1) & (px[:, 0] < 638) & (px[:, 1] > 1) & (px[:, 1] < 478)
    assert ok.sum() > 100
    found = _bilinear(crop.image, px[ok])[:, :2]
    assert np.abs(found - pano_pixel_from_direction(dirs[ok], pano_yaw, 1024, 512)).max() < 0.1
    # the rotation's angles read back
    assert np.allclose(yaw_pitch_roll_deg(crop.pose.R), ((yaw % 360), pitch, roll), atol=1e-9)


def test_crop_with_a_centred_camera_and_no_roll_agrees_with_the_level_crop():
    """The general path (a Camera) and the cached level path (hfov + size) cut the same view."""
    pano = _coordinate_pano()
    a = perspective_crop(pano, 0.0, 80.0, 30.0, 6.0, (320, 240)).image
    b = perspective_crop(pano, 0.0, None, 30.0, 6.0, camera=Camera.from_fov(80.0, 320, 240)).image
    c = perspective_crop(pano, 0.0, 80.0, 30.0, 6.0, (320, 240), roll_deg=3.0).image
    assert np.abs(a - b).max() < 1e-3
    assert np.abs(a - c).max() > 3.0, "roll must turn the view"


@pytest.mark.slow
def test_panorama_window_is_pixel_for_pixel_the_panorama(tiny_plan, tiny_model):
    xy, yaw = tiny_plan.graph.xy[7], 31.0
    full = render_panorama(tiny_model.scene_ref, xy, yaw, 512, 256, with_depth=True)
    win = render_panorama_window(tiny_model.scene_ref, xy, yaw, 512, 256, (100, 260), (40, 200), with_depth=True)
    assert np.array_equal(win.image, full.image[40:200, 100:260])
    assert np.array_equal(win.depth, full.depth[40:200, 100:260])
    wrap = render_panorama_window(tiny_model.scene_ref, xy, yaw, 512, 256, (500, 530), (100, 140))   # past the seam
    assert np.array_equal(wrap.image, np.concatenate([full.image[100:140, 500:], full.image[100:140, :18]], axis=1))


# ---------------------------------------------------------------------------------------------------- the data set
@pytest.mark.slow
def test_every_reference_is_a_perspective_photo_of_the_declared_camera(photo_dir):
    city = load_synth_city(photo_dir)
    graph = load_graph(photo_dir / "graph.json")
    man = json.loads((photo_dir / "manifest.json").read_text())
    opts = man["reference_photos"]
    assert city.reference_photos and opts["size"] == [1024, 768] and opts["attitude_sigma_deg"] == 1.0
    assert len(city.nodes) == graph.num_nodes == 141          # the tiny city's streets with a node every 5 m
    for n, cam_stored, street in zip(city.nodes, graph.cameras, graph.street_images):
        assert street.startswith("photos/") and n.image == photo_dir / street
        img = city.street_image(n.index)
        assert img.shape == (768, 1024, 3), "a perspective photo of the declared size, not a panorama"
        c = n.camera
        assert (c.width, c.height) == (1024, 768) and c.fx == c.fy
        assert 60.0 - 1e-9 <= c.hfov_deg <= 100.0 + 1e-9
        assert abs(c.cx - 511.5) <= 0.03 * 1024 + 1e-9 and abs(c.cy - 383.5) <= 0.03 * 768 + 1e-9
        # graph.json: the declared intrinsics and height exactly, pitch/roll as the (noisy) stored metadata
        assert (cam_stored.fx, cam_stored.fy, cam_stored.cx, cam_stored.cy) == (c.fx, c.fy, c.cx, c.cy)
        assert (cam_stored.width, cam_stored.height, cam_stored.height_m) == (1024, 768, 2.5)
        assert np.isclose(cam_stored.pitch_deg, n.stored_pitch_deg) and np.isclose(cam_stored.roll_deg,
                                                                                   n.stored_roll_deg)
        assert -5.0 <= n.pitch_deg <= 15.0 and -3.0 <= n.roll_deg <= 3.0
        # the manifest's pose is the photo's: R = camera_rotation(yaw, pitch, roll), centre at the camera height
        assert np.allclose(n.pose.R, camera_rotation(n.yaw_deg, n.pitch_deg, n.roll_deg), atol=1e-12)
        assert np.allclose(n.pose.center, [*graph.frame.to_xy(n.lat, n.lon), 2.5], atol=1e-6)
        assert np.isclose(graph.yaw_deg[n.index], n.stored_yaw_deg)
    # the stored attitude carries ~1 degree of error, the truth graph none
    dp = np.array([n.stored_pitch_deg - n.pitch_deg for n in city.nodes])
    dr = np.array([n.stored_roll_deg - n.roll_deg for n in city.nodes])
    assert 0.6 < np.std(dp) < 1.5 and 0.6 < np.std(dr) < 1.5
    true = city.true_graph()
    assert all(np.isclose(c.pitch_deg, n.pitch_deg) and np.isclose(c.roll_deg, n.roll_deg)
               for c, n in zip(true.cameras, city.nodes))
    assert np.allclose(true.yaw_deg, [n.yaw_deg for n in city.nodes])


@pytest.mark.slow
def test_headings_follow_two_capture_passes_facing_along_the_road_or_its_side(photo_dir):
    """Two passes, one each way: along an edge the photos' travel direction alternates node by node between the
    road's two ways; ~75 % face it within +-30 deg, the rest the side, 60-90 deg off it, both sides."""
    city = load_synth_city(photo_dir)
    true = city.true_graph()
    side = []
    for n in city.nodes:
        p = n.photo
        assert float(angle_diff_deg(n.yaw_deg, p["road_deg"] + p["offset_deg"])) < 1e-9
        # the travel direction is a road at the node, one way or the other
        if true.is_primary[n.index]:
            roads = [e.bearing_leaving(n.index) for e in true.edges_at(n.index)]
        else:
            e = true.edge_of_secondary(n.index)
            roads = [true.edge_direction_deg(e.index, e.offsets_m[e.secondary.index(n.index)])]
        assert min(min(float(angle_diff_deg(p["road_deg"], r)), float(angle_diff_deg(p["road_deg"], r + 180)))
                   for r in roads) < 1e-6
        if p["side"]:
            assert 60.0 <= abs(p["offset_deg"]) <= 90.0
        else:
            assert abs(p["offset_deg"]) <= 30.0
        side.append(p["side"])
    side = np.array(side)
    assert 0.12 < side.mean() < 0.38, side.mean()
    offsets = np.array([n.photo["offset_deg"] for n in city.nodes])
    assert (offsets[side] > 0).any() and (offsets[side] < 0).any(), "both sides of the road"
    for e in true.edges:      # consecutive photos of an edge travel opposite ways
        ways = [true.edge_direction_deg(e.index, off) for off in e.offsets_m]
        back = [float(angle_diff_deg(city.nodes[k].photo["road_deg"], w)) > 90 for k, w in zip(e.secondary, ways)]
        assert all(a != b for a, b in zip(back, back[1:])), e.index
    firsts = [float(angle_diff_deg(city.nodes[e.secondary[0]].photo["road_deg"], true.edge_direction_deg(
        e.index, e.offsets_m[0]))) > 90 for e in true.edges if e.secondary]
    assert 0 < sum(firsts) < len(firsts), "the first photo's way is drawn per edge"


@pytest.mark.slow
def test_photos_on_disk_show_what_their_true_camera_sees_in_the_panorama(photo_dir):
    """Sample the stored panorama (an independent file, StreetLearn layout) along the rays R^T K^-1 [u, v, 1] of a
    pixel grid of each photo, with the manifest's truth: it matches the photo, and clearly better than with the
    stored (noisy) pitch/roll, with roll ignored, or with the principal point assumed at the centre."""
    city = load_synth_city(photo_dir)
    u, v = np.meshgrid(np.arange(24, 1024, 18), np.arange(24, 768, 18))
    uv = np.stack([u.ravel(), v.ravel()], 1).astype(float)
    err = {"truth": [], "stored": [], "no_roll": [], "centred": []}
    for n in city.nodes:
        # the photo has ~4x the panorama's pixels per degree: blurred to about the panorama's resolution
        photo = cv2.GaussianBlur(city.street_image(n.index).astype(np.float32), (0, 0), 3.0)
        pano = cv2.GaussianBlur(city.panorama(n.index).astype(np.float32), (0, 0), 0.7)
        ph, pw = pano.shape[:2]
        seen = photo[uv[:, 1].astype(int), uv[:, 0].astype(int)]
        c = n.camera
        variants = {"truth": (n.pitch_deg, n.roll_deg, c), "stored": (n.stored_pitch_deg, n.stored_roll_deg, c),
                    "no_roll": (n.pitch_deg, 0.0, c),
                    "centred": (n.pitch_deg, n.roll_deg, Camera.from_fov(c.hfov_deg, c.width, c.height))}
        for name, (pitch, roll, cam) in variants.items():
            R = camera_rotation(n.yaw_deg, pitch, roll)
            rays = (R.T @ np.linalg.inv(cam.K) @ np.column_stack([uv, np.ones(len(uv))]).T).T
            sampled = _bilinear(pano, pano_pixel_from_direction(rays, n.pano_yaw_deg, pw, ph))
            err[name].append(np.mean(np.abs(sampled - seen)))
    med = {k: float(np.median(v)) for k, v in err.items()}
    assert med["truth"] < 4.0, med                     # measured: 1.9 (grey levels); stored 9.5, no roll 7.4,
    for k in ("stored", "no_roll", "centred"):         # centred principal point 13.4
        assert med["truth"] < 0.5 * med[k], med
    assert max(err["truth"]) < 7.0, med


@pytest.mark.slow
def test_facade_points_project_where_the_photo_sees_them(photo_dir, tiny_model):
    """Points on the layout's building fronts, projected through a photo's true camera and pose, land on a pixel
    whose range is the point's distance exactly when the point is visible from the camera centre (decided on the
    panorama, an independent render); the photo rendered from the manifest's truth is the one on disk."""
    city = load_synth_city(photo_dir)
    walls = []
    for b in tiny_model.layout.buildings:
        a, c = b.footprint[b.front], b.footprint[(b.front + 1) % 4]
        for s in (0.15, 0.5, 0.85):
            for z in (1.0, 0.5 * b.height_m, 0.9 * b.height_m):
                walls.append([*(a + s * (c - a)), z])
    X = np.array(walls)
    checked = visible_total = 0
    for n in city.nodes[::9]:
        p = RefPhoto(node=n.index, yaw_deg=n.yaw_deg, pitch_deg=n.pitch_deg, roll_deg=n.roll_deg, camera=n.camera,
                     road_deg=n.photo["road_deg"], offset_deg=n.photo["offset_deg"], side=n.photo["side"],
                     stored_pitch_deg=n.stored_pitch_deg, stored_roll_deg=n.stored_roll_deg)
        C = n.pose.center
        render = render_reference_photo(tiny_model.scene_ref, C[:2], p, (1024, 512), n.pano_yaw_deg,
                                        with_depth=True)
        disk = city.street_image(n.index).astype(float)
        assert np.mean(np.abs(disk - render.image)) < 2.5, "the photo on disk is the one its truth renders"
        px = n.camera.project((n.pose.R @ X.T + n.pose.t[:, None]).T)
        inside = np.isfinite(px).all(1) & (px[:, 0] > 2) & (px[:, 0] < 637) & (px[:, 1] > 2) & (px[:, 1] < 477)
        dist = np.linalg.norm(X - C, axis=1)
        for k in np.flatnonzero(inside & (dist < 120)):
            # visibility from a 5 x 5 patch of a panorama (4096 px wide) rendered on its own round the point's
            # direction: visible when the whole patch sees the point's facade, hidden when all of it sees something
            # nearer; a point on a silhouette (neither) is left out
            col, row = pano_pixel_from_direction((X[k] - C)[None], n.yaw_deg, 4096, 2048)[0]
            col, row = int(round(col)), int(round(row))
            pano_range = render_panorama_window(tiny_model.scene_ref, C[:2], n.yaw_deg, 4096, 2048,
                                                (col - 2, col + 3), (row - 2, row + 3), with_depth=True).depth
            photo_range = render.depth[int(round(px[k, 1])), int(round(px[k, 0]))]
            if np.all(np.abs(pano_range - dist[k]) < 0.05 * dist[k]):
                assert abs(photo_range - dist[k]) < 0.05 * dist[k], (n.id, k, photo_range, dist[k])
                visible_total += 1
            elif np.all(pano_range < 0.95 * dist[k]):
                assert photo_range < dist[k], (n.id, k, photo_range, dist[k])
            else:
                continue
            checked += 1
    assert checked > 30 and visible_total > 10, (checked, visible_total)


@pytest.mark.slow
def test_photo_mode_has_the_same_streets_and_default_mode_is_unchanged(photo_dir, tiny_dir):
    """The photo city's junctions and street shapes are the default city's, with a node every 5 m instead of 10 m;
    the default city has no cameras, no photos and no reference_photos key anywhere."""
    default, photos = (json.loads((d / "manifest.json").read_text()) for d in (tiny_dir, photo_dir))
    g_default, g_photos = (load_synth_city(d).true_graph() for d in (tiny_dir, photo_dir))
    junctions = [n for n in default["nodes"] if n["kind"] == "primary"]
    assert [(n["id"], n["xyz"]) for n in junctions] == [(n["id"], n["xyz"]) for n in photos["nodes"]
                                                        if n["kind"] == "primary"]
    assert len(g_default.edges) == len(g_photos.edges)
    for a, b in zip(g_default.edges, g_photos.edges):
        assert (a.u, a.v) == (b.u, b.v) and np.isclose(a.length_m, b.length_m)
        assert np.allclose(a.shape_xy[[0, -1]], b.shape_xy[[0, -1]])
        assert np.allclose(np.diff(b.offsets_m), 5.0, atol=0.6) and len(b.secondary) >= 2 * len(a.secondary)
    assert "reference_photos" not in default and "reference_photos" not in json.loads(
        (tiny_dir / "synth.json").read_text())
    assert all("camera" not in n and "image" not in n for n in default["nodes"])
    assert not (tiny_dir / "photos").exists()
    g = load_graph(tiny_dir / "graph.json")
    assert all(c is None for c in g.cameras) and all(s.startswith("panoramas/") for s in g.street_images)
    assert "reference_photos" not in g.metadata["synthetic"]
    for n in photos["nodes"]:     # a photo node's panorama is kept, as truth, facing the graph's yaw
        assert (photo_dir / n["panorama"]).is_file()


@pytest.mark.slow
def test_photo_city_resumes_and_refuses_other_settings(photo_dir, tmp_path, capsys):
    from peng_geo.cli import main
    assert main(["synth", "--preset", "tiny", "--seed", "0", "--out", str(photo_dir), "--reference-photos",
                 "--quiet"]) == 0
    assert "435 images (435 already there)" in capsys.readouterr().out
    with pytest.raises(SynthError, match="other settings"):
        generate_city(photo_dir, preset="tiny", seed=0, workers=1, progress=False)


def test_photo_options_are_checked_and_seeded():
    with pytest.raises(SynthError, match="hfov_deg"):
        PhotoOptions(hfov_deg=(100.0, 60.0))
    with pytest.raises(SynthError, match="side_fraction"):
        PhotoOptions(side_fraction=1.5)
    with pytest.raises(SynthError, match="reference_photos"):
        make_plan("tiny", 0, "easy", n_queries=0, reference_photos="yes")
    opts = PhotoOptions(size=(320, 240), side_fraction=1.0, hfov_deg=(70.0, 70.0), principal_offset=0.0)
    a = make_plan("tiny", 3, "easy", n_queries=0, reference_photos=opts)
    b = make_plan("tiny", 3, "easy", n_queries=0, reference_photos=opts)
    assert a.photos == b.photos and a.config["reference_photos"]["size"] == [320, 240]
    assert all(p.side and np.isclose(p.camera.hfov_deg, 70.0) and p.camera.cx == 159.5 for p in a.photos)
    # easy: exact metadata, the stored attitude is the truth
    assert all(p.stored_pitch_deg == p.pitch_deg and p.stored_roll_deg == p.roll_deg for p in a.photos)
    assert [c.width for c in a.stored.cameras] == [320] * a.graph.num_nodes
    c = make_plan("tiny", 4, "easy", n_queries=0, reference_photos=opts)
    assert [p.yaw_deg for p in c.photos] != [p.yaw_deg for p in a.photos]


@pytest.mark.slow
def test_photo_from_the_preset_panorama_matches_the_resolution_matched_photo(tiny_model):
    """``match_resolution=False`` crops the preset's whole panorama; it shows the same view as the default
    (resolution-matched, windowed) photo, only softer."""
    plan = make_plan("tiny", 0, "realistic", n_queries=0, reference_photos=True)
    for i in (0, 20):
        p = plan.photos[i]
        args = (tiny_model.scene_ref, plan.graph.xy[i], p, (1024, 512), float(plan.graph.yaw_deg[i]))
        sharp, soft = render_reference_photo(*args).image, render_reference_photo(*args, match_resolution=False).image
        blur = [cv2.GaussianBlur(x.astype(np.float32), (0, 0), 3.0) for x in (sharp, soft)]   # to ~the pano's scale
        assert np.mean(np.abs(blur[0] - blur[1])) < 4.0
        grad = [np.mean(np.abs(np.diff(x.astype(float), axis=1))) for x in (sharp, soft)]
        assert grad[0] > grad[1], grad
