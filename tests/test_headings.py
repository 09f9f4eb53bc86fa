"""Compass headings checked against the images and the direction of travel (peng_geo.graph.headings)."""
from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from peng_geo.geo import angle_diff_deg
from peng_geo.graph.headings import check_headings, motion_headings
from peng_geo.graph.images import build_from_images
from peng_geo.imagery import camera_rotation
from solvers import Camera
from synth_fixtures import tiny_model, tiny_plan  # noqa: F401  (pytest fixtures)


@pytest.mark.parametrize("yaw_i, yaw_j, bearing, pitch", [(30, 200, 80, 0), (0, 0, 0, -8), (350, 95, 10, 5),
                                                          (120, 300, 270, 12)])
def test_motion_headings_recover_both_cameras_from_their_relative_pose(yaw_i, yaw_j, bearing, pitch):
    """Cameras built with camera_rotation at known positions: their relative pose and the bearing between them
    give back both headings, forwards, sideways or backwards, tilted or not."""
    c_i = np.array([3.0, -2.0, 1.6])
    c_j = c_i + 6.0 * np.array([np.sin(np.radians(bearing)), np.cos(np.radians(bearing)), 0.02])
    R_i, R_j = camera_rotation(yaw_i, pitch), camera_rotation(yaw_j, -pitch)
    R, t = R_j @ R_i.T, R_j @ (c_i - c_j)     # x_j = R x_i + t
    h_i, h_j = motion_headings(R, 0.37 * t, bearing)   # any scale of t
    assert angle_diff_deg(h_i, yaw_i) < 1.5 and angle_diff_deg(h_j, yaw_j) < 1.5


def test_check_headings_flags_stretches_and_each_source_chooses_as_documented():
    names = [f"img{k}.jpg" for k in range(8)]
    truth = np.array([10, 12, 15, 80, 85, 90, 95, 100], float)
    compass = truth.copy()
    compass[[1, 2]] += 180.0                       # a flipped stretch the images see
    compass[6] += 170.0                            # flipped too, but the images give nothing there
    evidence = truth + 3.0
    evidence[6] = np.nan
    travel = np.full(8, 20.0)
    travel[5] = 170.0                              # a camera facing away from its travel: not a compass error
    check = check_headings(compass, travel, evidence, [list(range(8))], names, "auto")
    assert [s.images for s in check.stretches] == [["img1.jpg", "img2.jpg"], ["img6.jpg"]]
    assert [s.against for s in check.stretches] == ["images", "travel"]
    np.testing.assert_array_equal(check.flagged, [0, 1, 1, 0, 0, 0, 1, 0])
    np.testing.assert_allclose(check.yaw_deg[[1, 2]], truth[[1, 2]])   # flips the images see: turned back
    assert check.yaw_deg[6] == pytest.approx(compass[6] % 360)                 # only travel disagrees: kept
    assert list(check.origin) == ["compass"] + ["reversed"] * 2 + ["compass"] * 5
    # A contradicted heading that is no flip (90 deg off) takes the images' heading.
    odd = compass.copy()
    odd[3] = truth[3] + 100.0
    assert check_headings(odd, travel, evidence, [list(range(8))], names, "auto").yaw_deg[3] == pytest.approx(
        evidence[3])
    assert check.report()["flagged"] == 3 and "2 the images contradict are not used" in check.decision()

    kept = check_headings(compass, travel, evidence, [list(range(8))], names, "compass")
    np.testing.assert_allclose(kept.yaw_deg, compass % 360) and len(kept.stretches) == 2
    travelled = check_headings(compass, travel, evidence, [list(range(8))], names, "travel")
    np.testing.assert_allclose(travelled.yaw_deg, travel)
    # Stretches do not cross sequences: img1 | img2 split.
    split = check_headings(compass, travel, evidence, [[0, 1], [2, 3, 4, 5, 6, 7]], names, "auto")
    assert [s.images for s in split.stretches] == [["img1.jpg"], ["img2.jpg"], ["img6.jpg"]]


def _street_sequence(folder: Path, plan, model, yaw_offsets: list[float]) -> tuple[list[str], np.ndarray]:
    """Photos every 3 m along the tiny city's longest edge, facing the road's direction plus each offset (forward,
    or the facades to the side); returns (names, true yaws)."""
    cam = Camera.from_fov(70.0, 480, 360)
    g = plan.graph
    e = max(g.edges, key=lambda e: e.length_m)
    names, yaws = [], []
    folder.mkdir(parents=True, exist_ok=True)
    for k, off in enumerate(yaw_offsets):
        s = 6.0 + 3.0 * k
        xy, road = _along(e.shape_xy, s), g.edge_direction_deg(e.index, s)
        yaw = (road + off) % 360
        img = render_perspective_image(model, cam, xy, yaw)
        name = f"p{k:02d}.jpg"
        Image.fromarray(img).save(folder / name, quality=92)
        lat, lon = g.frame.to_latlon(xy)
        names.append((name, float(lat), float(lon), k))
        yaws.append(yaw)
    return names, np.array(yaws)


def _along(shape_xy: np.ndarray, s: float) -> np.ndarray:
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(shape_xy, axis=0), axis=1))])
    return np.array([np.interp(s, cum, shape_xy[:, 0]), np.interp(s, cum, shape_xy[:, 1])])


def render_perspective_image(model, cam, xy, yaw):
    from peng_geo.synth.render import render_perspective
    return render_perspective(model.scene_ref, cam, xy, yaw).image


def _positions(path: Path, rows, headings) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["name", "lat", "lon", "heading", "time", "hfov"])
        for (name, lat, lon, k), h in zip(rows, headings):
            w.writerow([name, f"{lat:.9f}", f"{lon:.9f}", f"{h % 360:.2f}", f"{k:.1f}", "70"])


@pytest.mark.slow
def test_a_compass_180_deg_off_for_half_the_images_is_flagged_at_build_with_the_images_named(tmp_path, tiny_plan,
                                                                                               tiny_model):
    """A walk along a street, forwards and at the facades to the side; the compass of the first half is 180 deg
    off. The build names exactly those images; auto takes their yaw from the images (within a few degrees of the
    truth), compass keeps them, and the sideways photos are not mistaken for flips."""
    offsets = [0, 10, -80, -75, -85, 0, 5, 80, 75, 85, 0, -10]   # forwards, then facades on the left, ...
    rows, truth = _street_sequence(tmp_path / "walk", tiny_plan, tiny_model, offsets)
    compass = truth + np.where(np.arange(len(truth)) < len(truth) // 2, 180.0, 0.0)
    _positions(tmp_path / "positions.csv", rows, compass)
    flipped = [r[0] for r in rows[:len(truth) // 2]]

    g = build_from_images(tmp_path / "walk", positions=tmp_path / "positions.csv")
    check = g.metadata["build"]["heading_check"]
    assert [n for s in check["flagged_stretches"] for n in s["images"]] == flipped
    assert all(s["against"] == "images" for s in check["flagged_stretches"])
    yaw = dict(zip(g.node_ids, g.yaw_deg))
    err = [angle_diff_deg(yaw[name], t) for (name, *_), t in zip(rows, truth)]
    assert max(err) < 8.0, err
    assert check["yaw_from"] == {"compass": len(truth) - len(flipped), "reversed": len(flipped), "images": 0,
                                 "travel": 0}

    kept = build_from_images(tmp_path / "walk", positions=tmp_path / "positions.csv", heading_source="compass")
    assert kept.metadata["build"]["heading_check"]["flagged"] == len(flipped)
    assert all(angle_diff_deg(dict(zip(kept.node_ids, kept.yaw_deg))[n], t) > 170 for n, t in
               zip(flipped, truth))

    # The command line names them too (first and last of the stretch), and says what auto did.
    out = tmp_path / "graph.json"
    r = subprocess.run([sys.executable, "-m", "peng_geo.cli", "graph", "build", "--from", "images",
                        str(tmp_path / "walk"), "--positions", str(tmp_path / "positions.csv"), "--out", str(out),
                        "--no-progress"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert f"{flipped[0]} .. {flipped[-1]}" in r.stderr and "not used: their yaw comes from the images" in r.stderr
