"""Compass headings checked against the images and the direction of travel (peng_geo.graph.headings)."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from peng_geo.geo import angle_diff_deg
from peng_geo.graph.headings import ImageEvidence, PairMotion, check_headings, motion_headings, relative_yaw_deg
from peng_geo.graph.images import build_from_images
from peng_geo.imagery import camera_rotation
from solvers import Camera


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
    evidence = ImageEvidence(evidence)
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
        evidence.heading_deg[3])
    assert check.report()["flagged"] == 3 and "2 the images contradict are not used" in check.decision()

    kept = check_headings(compass, travel, evidence, [list(range(8))], names, "compass")
    np.testing.assert_allclose(kept.yaw_deg, compass % 360) and len(kept.stretches) == 2
    travelled = check_headings(compass, travel, evidence, [list(range(8))], names, "travel")
    np.testing.assert_allclose(travelled.yaw_deg, travel)
    # Stretches do not cross sequences: img1 | img2 split.
    split = check_headings(compass, travel, evidence, [[0, 1], [2, 3, 4, 5, 6, 7]], names, "auto")
    assert [s.images for s in split.stretches] == [["img1.jpg"], ["img2.jpg"], ["img6.jpg"]]


def test_relative_rotations_find_flips_that_phone_gnss_bearings_cannot():
    """Phone GNSS 5 m off moves the images' absolute headings by tens of degrees: alone they flag unflipped
    headings and miss flipped ones. The pairs' relative yaws (a degree) tie the compass headings together, and the
    noisy headings only have to say, by majority, which of a group's two labellings is true."""
    rng = np.random.default_rng(4)
    n = 40
    truth = rng.uniform(0, 360, n)
    flipped = np.zeros(n, bool)
    flipped[rng.choice(n, 4, replace=False)] = True
    compass = truth + rng.normal(0, 3, n) + 180.0 * flipped
    motion = truth + rng.normal(0, 45, n)                     # bearings between photos 5 m apart, GNSS 5 m off
    pairs = tuple(PairMotion(k, k + 1, motion[k], motion[k + 1], float(truth[k + 1] - truth[k] + rng.normal(0, 1)),
                             100) for k in range(n - 1))
    names = [f"p{k}" for k in range(n)]
    alone = check_headings(compass, np.full(n, np.nan), ImageEvidence(motion), [list(range(n))], names)
    assert (alone.flagged != flipped).any()                 # motion alone gets some wrong with this noise
    check = check_headings(compass, np.full(n, np.nan), ImageEvidence(motion, pairs), [list(range(n))], names)
    np.testing.assert_array_equal(check.flagged, flipped)
    assert check.report()["flagged_by_relative_rotation"] == 4
    assert max(angle_diff_deg(check.yaw_deg, truth)) < 12.0   # flips turned back: the compass's own precision
    # One wrong relative pose (a repeated facade) cannot flip the chain behind it: it is outvoted.
    bad = list(pairs)
    bad[10] = PairMotion(10, 11, motion[10], motion[11], float(truth[11] - truth[10] + 180.0), 50)
    again = check_headings(compass, np.full(n, np.nan), ImageEvidence(motion, tuple(bad)), [list(range(n))], names)
    assert (again.flagged != flipped).sum() <= 1


def test_relative_yaw_of_a_camera_pair():
    R = camera_rotation(75.0, 5.0) @ camera_rotation(30.0, -3.0).T
    assert relative_yaw_deg(R) == pytest.approx(45.0, abs=0.5)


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
                                                                                               tiny_model, capsys):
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

    # The command line names them too (first and last of the stretch), and says what auto did (in process: the
    # command's exit code and messages are main's; the subprocess paths are tested in test_bad_inputs_cli).
    from peng_geo.cli import main
    capsys.readouterr()
    assert main(["graph", "build", "--from", "images", str(tmp_path / "walk"), "--positions",
                 str(tmp_path / "positions.csv"), "--out", str(tmp_path / "graph.json"), "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert f"{flipped[0]} .. {flipped[-1]}" in err and "not used: their yaw comes from the images" in err, err


@pytest.mark.slow
def test_flipped_stored_headings_of_a_photo_city_are_found_from_its_photos(photo_dir):
    """The tiny photo city (passes both ways, photos facing along or across the road), two of its streets, with
    three stored headings turned by 180 deg: the check of the graph against its photos flags exactly those it can
    judge, none of the others, and turns them back to the truth within degrees."""
    from peng_geo.graph.headings import graph_evidence, graph_heading_check
    from peng_geo.graph.io import load_graph
    from peng_geo.graph.model import CityGraph
    from peng_geo.synth import load_synth_city

    full, city = load_graph(photo_dir / "graph.json"), load_synth_city(photo_dir)
    truth = {n.id: n.yaw_deg for n in city.nodes}
    chains = [[e.u, *e.secondary, e.v] for e in sorted(full.edges, key=lambda e: -e.length_m)[:2]]
    used = sorted({k for c in chains for k in c})
    new = {old: k for k, old in enumerate(used)}
    graph = CityGraph.from_chains(node_ids=[full.node_ids[k] for k in used], lat=full.lat[used], lon=full.lon[used],
                                  chains=[[new[k] for k in c] for c in chains], yaw_deg=full.yaw_deg[used],
                                  street_images=[full.street_images[k] for k in used],
                                  cameras=[full.cameras[k] for k in used], frame=full.frame)
    flipped = np.zeros(graph.num_nodes, bool)
    flipped[[2, graph.num_nodes // 2, graph.num_nodes - 3]] = True
    stored = graph.replace_nodes(yaw_deg=(graph.yaw_deg + 180.0 * flipped) % 360.0)
    check = graph_heading_check(stored, graph_evidence(stored, photo_dir))
    judged = check.flagged | np.isfinite(check.evidence_deg)
    assert judged.sum() >= 0.6 * graph.num_nodes   # 21 of 30 measured (the whole city: 124 of 141)
    assert not (check.flagged & ~flipped).any(), [graph.node_ids[k] for k in np.flatnonzero(check.flagged & ~flipped)]
    assert (check.flagged == flipped)[judged].all() and check.flagged.sum() >= 2
    err = [angle_diff_deg(check.yaw_deg[k], truth[graph.node_ids[k]]) for k in np.flatnonzero(check.flagged)]
    assert max(err) < 6.0, err
