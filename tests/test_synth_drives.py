"""Drives in the synthetic city (``peng_geo.synth.drives``): routes, speed, per-frame truth, odometry and compass
noise, bad frames, the data set on disk (resumable, byte-identical with any worker count), the loader, the CLI."""
from __future__ import annotations

import json
import math
import shutil

import cv2
import numpy as np
import pytest

from peng_geo.errors import QueryError, SynthError
from peng_geo.geo import wrap_deg
from peng_geo.imagery import camera_rotation
from peng_geo.odometry import Odometry
from peng_geo.synth import load_synth_city
from peng_geo.synth.dataset import generate_city, make_plan, manifest
from peng_geo.synth.drives import ODOMETRY_MODEL, frame_noise_rng, plan_route, render_frame
from peng_geo.synth.layout import build_layout
from peng_geo.synth.queries import degrade
from peng_geo.synth.render import render_perspective

from synth_fixtures import DRIVE_ARGS  # noqa: E402  (the session fixture drive_dir's arguments)


@pytest.fixture(scope="module")
def many():
    """Six 250 m drives on the tiny city, planned (not rendered): enough frames for noise statistics."""
    plan = make_plan("tiny", 0, "realistic", n_queries=0, n_drives=6, drive_length_m=250.0)
    return plan, build_layout(plan.graph, 0)


def _standing(frames) -> np.ndarray:
    return np.array([k > 0 and f.true_distance_m == 0.0 for k, f in enumerate(frames)])


# ---------------------------------------------------------------------------------------------------- planning
def test_routes_follow_the_graph_with_turns_and_straight_on(many):
    plan, _ = many
    g = plan.graph
    turns = straight = 0
    for d in plan.drives:
        assert len(d.route) >= 2 and abs(d.length_m - 250.0) < 5.0
        for (a, fa), (b, fb) in zip(zip(d.route, d.route_forward), zip(d.route[1:], d.route_forward[1:])):
            ea, eb = g.edges[a], g.edges[b]
            junction = ea.v if fa else ea.u
            assert junction == (eb.u if fb else eb.v), "consecutive route edges must share the junction driven through"
            assert a != b, "the tiny grid has no dead end, so no U-turn"
            turn = abs(float(wrap_deg(eb.bearing_leaving(junction) - ea.bearing_leaving(junction) - 180.0)))
            turns += turn > 45.0
            straight += turn < 10.0
        # Each frame's edge is the route's, driven in the route's direction.
        assert all(f.edge in d.route for f in d.frames)
        assert {f.edge: f.forward for f in d.frames} == {e: fw for e, fw in zip(d.route, d.route_forward)
                                                          if e in {f.edge for f in d.frames}}
    assert turns >= 3 and straight >= 1, (turns, straight)


def test_speed_profile_frame_spacing_and_one_stop(many):
    plan, _ = many
    for d in plan.drives:
        f = d.frames
        steps = np.array([x.true_distance_m for x in f[1:]])
        times = np.array([x.time_s for x in f])
        assert np.allclose(np.diff(times), 1.0 / d.frame_rate_hz)
        assert steps.max() <= 5.0 + 1e-9 and steps.min() >= 0.0
        standing = _standing(f)
        assert 3 <= standing.sum() <= 6, "one stop of 3-6 frames"
        stand_idx = np.flatnonzero(standing)
        assert np.all(np.diff(stand_idx) == 1), "the standing frames are one stop"
        for k in stand_idx:
            assert np.array_equal(f[k].xy, f[k - 1].xy) and f[k].odometry.distance_m == 0.0
        # Closer than 1 m only while braking into / pulling away from the stop (below 2 m/s): a few frames at most.
        slow = np.flatnonzero((steps > 0) & (steps < 1.0)) + 1
        assert len(slow) <= 6 and np.all(np.abs(slow - stand_idx.mean()) <= len(stand_idx) / 2 + 5), slow
        # The truth positions agree with the distances travelled (chord <= arc, nearly equal over <= 5 m).
        for a, b in zip(f, f[1:]):
            chord = float(np.linalg.norm(b.xy - a.xy))
            assert chord <= b.true_distance_m + 1e-6 and chord >= 0.97 * b.true_distance_m - 1e-6


def test_frames_stay_in_the_right_hand_lane_of_their_edge(many):
    plan, layout = many
    g = plan.graph
    lane_changes = 0
    for d in plan.drives:
        lat_track = []
        for f in d.frames:
            road = layout.roads[f.edge]
            dist = float(g.distances_to_edges(f.xy)[f.edge])
            assert dist < road.width_m / 2, (f.id, dist)                 # inside the carriageway of its edge
            point, along = g.project_on_edge(f.edge, f.xy)
            assert abs(along - f.along_m) < 1e-6
            e = g.edges[f.edge]
            if 12.0 < f.along_m < e.length_m - 12.0:                    # away from junctions: a lane of its own
                right = -f.lateral_m if f.forward else f.lateral_m
                assert 1.0 <= right <= road.width_m / 2 - 2.4 + 1e-6, (f.id, f.lateral_m)
                assert np.isclose(dist, abs(f.lateral_m), atol=1e-6)
                lat_track.append((f.edge, right))
        # A lane change: on one edge the offset moves by >= 1.2 m.
        by_edge: dict[int, list[float]] = {}
        for e, r in lat_track:
            by_edge.setdefault(e, []).append(r)
        lane_changes += any(max(v) - min(v) > 1.2 for v in by_edge.values())
    assert lane_changes >= 3, "most drives show a lane change away from the junctions"


def test_odometry_and_compass_noise_match_the_recorded_model(many):
    plan, _ = many
    m = ODOMETRY_MODEL
    residuals, compass = [], []
    for d in plan.drives:
        moving = [f for f in d.frames[1:] if f.true_distance_m > 0]
        true = np.array([f.true_distance_m for f in moving])
        meas = np.array([f.odometry.distance_m for f in moving])
        assert np.all(meas >= 0)
        # The per-drive scale error: the ratio of the sums is 1 + scale up to the white noise.
        assert abs(meas.sum() / true.sum() - 1.0 - d.distance_scale_error) < 4 * m.distance_sigma_m * math.sqrt(
            len(true)) / true.sum()
        assert abs(d.distance_scale_error) < 4 * m.distance_scale_sigma
        residuals += (meas - true * (1 + d.distance_scale_error)).tolist()
        # Yaw: the summed changes track the true heading change up to white noise and the gyro bias.
        dyaw_true = np.array([f.true_yaw_change_deg for f in d.frames[1:]])
        dyaw_meas = np.array([f.odometry.yaw_change_deg for f in d.frames[1:]])
        n, T = len(dyaw_true), d.frames[-1].time_s
        assert abs(float(wrap_deg(dyaw_true.sum() - (d.frames[-1].yaw_deg - d.frames[0].yaw_deg)))) < 1e-6
        drift = dyaw_meas.sum() - dyaw_true.sum()
        assert abs(drift - d.gyro_bias_deg_per_s * T) < 4 * m.yaw_sigma_deg * math.sqrt(n)
        assert abs(drift) < 4 * math.hypot(m.yaw_sigma_deg * math.sqrt(n), m.gyro_bias_sigma_deg_per_s * T)
        compass += [float(wrap_deg(f.compass_deg - f.yaw_deg)) for f in d.frames]
    assert 0.7 * m.distance_sigma_m < np.std(residuals) < 1.3 * m.distance_sigma_m
    assert abs(np.mean(compass)) < 1.0 and 4.0 < np.std(compass) < 6.0


def test_bad_frames_are_few_late_and_of_every_kind(many):
    plan, _ = many
    n_bad = n_all = 0
    for d in plan.drives:
        bad = [(f.index, f.bad) for f in d.frames if f.bad]
        idx = [k for k, _ in bad]
        assert min(idx) >= 3 and all(b - a >= 2 for a, b in zip(idx, idx[1:]))
        assert {k for _, k in bad} == {"blur", "occlusion", "corrupt"}
        assert not any(_standing(d.frames)[idx])
        n_bad, n_all = n_bad + len(bad), n_all + len(d.frames)
    assert 0.04 <= n_bad / n_all <= 0.08


def test_drive_arguments_are_checked():
    with pytest.raises(SynthError, match="number of drives"):
        make_plan("tiny", 0, n_queries=0, n_drives=-1)
    with pytest.raises(SynthError, match="drive length"):
        make_plan("tiny", 0, n_queries=0, n_drives=1, drive_length_m=5.0)
    from peng_geo.graph import build_grid_graph
    small = build_grid_graph(1, 1, (25.0, 25.0))
    with pytest.raises(SynthError, match="longer than 30 m"):
        plan_route(small, 100.0, np.random.default_rng(0))


def test_a_city_without_drives_is_unchanged():
    """No drive key anywhere without drives, and a city with drives shares every other byte of its manifest."""
    plain = make_plan("tiny", 0, "realistic", n_queries=2)
    with_drive = make_plan("tiny", 0, "realistic", n_queries=2, n_drives=1, drive_length_m=40.0)
    a, b = manifest(plain), manifest(with_drive)
    assert "drives" not in a and "drive_options" not in a and "drives" not in plain.config
    assert set(b) - set(a) == {"drives", "drive_options"}
    assert json.dumps({k: b[k] for k in a}) == json.dumps(a)
    assert plain.tasks() == with_drive.tasks()[: len(plain.tasks())]
    assert {k for k, _ in with_drive.tasks()[len(plain.tasks()):]} == {"frame"}


def test_odometry_values_are_validated():
    assert Odometry(0.0, -3.5, 0.02, 0.2).yaw_change_deg == -3.5
    for args, msg in (((float("nan"), 0.0), "distance_m must be finite"), ((1.0, math.inf), "must be finite"),
                      ((-0.1, 0.0), "distance_m must be >= 0"), ((1.0, 0.0, -1.0), "distance_sigma_m must be >= 0"),
                      ((True, 0.0), "must be a number"), (("1", 0.0), "must be a number")):
        with pytest.raises(QueryError, match=msg):
            Odometry(*args)


# ---------------------------------------------------------------------------------------------------- on disk
def test_drive_frames_on_disk_load_back_with_their_true_poses(drive_dir, tiny_model):
    """The loader's truth is the frame: re-rendering from the loaded pose gives the file (up to JPEG), a pose 2 deg
    or 0.5 m off does not; sigmas of the odometry come from the recorded model."""
    city = load_synth_city(drive_dir)
    assert len(city.drives) == 1 and city.config["drive_options"] == {"count": 1, "length_m": 60.0}
    d = city.drives[0]
    assert d.id == "d000" and d.frames[0].odometry is None and d.frames[0].id == "d000_f0000"
    assert d.frames[0].image == drive_dir / "drives" / "d000" / "d000_f0000.jpg"
    for f in d.frames:
        assert np.allclose(f.pose.R, camera_rotation(f.yaw_deg), atol=1e-12)
        assert np.allclose(f.pose.center, [*city.graph.frame.to_xy(f.lat, f.lon), 2.5], atol=1e-6)
        assert f.camera == city.queries[0].camera and f.compass_sigma_deg == 5.0
    f3 = d.frames[3]
    dt = f3.time_s - d.frames[2].time_s
    assert np.isclose(f3.odometry.distance_sigma_m, 0.01 * f3.odometry.distance_m + 0.02)
    assert np.isclose(f3.odometry.yaw_sigma_deg, math.hypot(0.2, 0.05 * dt))
    good = next(f for f in d.frames[4:] if f.bad is None)
    k = d.frames.index(good)
    on_disk = cv2.imread(str(good.image))[:, :, ::-1].astype(float)

    def diff(xy, yaw):
        img = render_perspective(tiny_model.scene_query, good.camera, xy, yaw, exclude_vehicles_within_m=3.5).image
        return float(np.abs(degrade(img, good.appearance, frame_noise_rng(0, 0, k)) - on_disk).mean())
    centre = good.pose.center[:2]
    exact = diff(centre, good.yaw_deg)
    assert exact < 3.0
    assert diff(centre, good.yaw_deg + 2.0) > 2 * exact and diff(centre + [0.5, 0.0], good.yaw_deg) > 1.5 * exact


def test_bad_frames_on_disk(drive_dir, tiny_model):
    from matchers import load_image
    from matchers.errors import MatcherError
    city = load_synth_city(drive_dir)
    plan = make_plan("tiny", 0, "realistic", n_queries=1, n_drives=1, drive_length_m=60.0)
    d, frames = city.drives[0], plan.drives[0].frames
    by_kind = {f.bad: f for f in d.frames if f.bad}
    assert set(by_kind) == {"blur", "occlusion", "corrupt"}
    corrupt = by_kind["corrupt"]
    assert corrupt.image.stat().st_size == corrupt.bad_params["bytes"]
    with pytest.raises(MatcherError, match=corrupt.image.name):
        load_image(corrupt.image)

    def sharpness(f) -> float:
        grey = cv2.cvtColor(load_image(f.image), cv2.COLOR_RGB2GRAY)
        return float(cv2.Laplacian(grey, cv2.CV_64F).var())
    blur = by_kind["blur"]
    k = d.frames.index(blur)
    neighbours = [d.frames[j] for j in (k - 1, k + 1) if j < len(d.frames) and d.frames[j].bad is None]
    # A 15-30 px motion blur keeps edges along its direction, so "much lower" is: below half of each sharp
    # neighbour, below a quarter of the drive's median sharp frame.
    median = float(np.median([sharpness(f) for f in d.frames if f.bad is None]))
    assert neighbours and sharpness(blur) < 0.5 * min(sharpness(f) for f in neighbours)
    assert sharpness(blur) < 0.25 * median
    occ = by_kind["occlusion"]
    k = d.frames.index(occ)
    clean = render_frame(tiny_model.scene_query, plan.query_camera, frames[k], 0, 0, 3.5, with_bad=False)
    changed = np.abs(load_image(occ.image).astype(float) - clean).mean(axis=(0, 2)) > 20.0
    side, fraction = occ.bad_params["side"], occ.bad_params["fraction"]
    covered = changed if side == "left" else changed[::-1]
    width = int(np.argmin(covered)) if not covered.all() else len(covered)      # covered columns from that side
    assert width / len(covered) >= 0.5 and abs(width / len(covered) - fraction) < 0.02


def test_a_drive_folder_is_a_sequence_with_its_odometry_csv(drive_dir):
    """drives/<id>/odometry.csv holds the readings of the manifest, one row per frame, in the sequence reader's
    format (so the folder is a sequence as a user brings one)."""
    import csv
    d = load_synth_city(drive_dir).drives[0]
    path = drive_dir / "drives" / d.id / "odometry.csv"
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["image"] for r in rows] == [f.image.name for f in d.frames]
    assert float(rows[0]["distance_m"]) == 0.0 and float(rows[0]["yaw_change_deg"]) == 0.0
    for r, f in zip(rows[1:], d.frames[1:]):
        assert float(r["time_s"]) == f.time_s and float(r["heading"]) == f.compass_deg
        assert (float(r["distance_m"]), float(r["yaw_change_deg"])) == (f.odometry.distance_m,
                                                                          f.odometry.yaw_change_deg)
        assert (float(r["distance_sigma_m"]), float(r["yaw_sigma_deg"])) == (f.odometry.distance_sigma_m,
                                                                              f.odometry.yaw_sigma_deg)
    frames_mod = pytest.importorskip("peng_geo.sequential.frames")
    seq = frames_mod.read_sequence(drive_dir / "drives" / d.id, path)
    assert [fr.query.id for fr in seq.frames] == [f.image.name for f in d.frames]
    assert seq.frames[5].odometry == d.frames[5].odometry


def test_cli_drives_resume_byte_identical_with_two_workers(drive_dir, tmp_path, capsys):
    """A finished city with drives is left alone (the corrupt frame is done, not re-rendered); after losing frames
    (the corrupt one among them) and its manifest, `peng-geo synth --drives 1 ...` on two workers writes exactly
    those frames again, byte for byte what one worker wrote, and the same manifest."""
    from peng_geo.cli import main
    work = tmp_path / "city"
    shutil.copytree(drive_dir, work)
    args = ["synth", "--preset", "tiny", "--drives", "1", "--drive-length-m", "60", "--queries", "1",
            "--out", str(work), "--quiet", "--workers", "2"]
    assert main(args) == 0
    total = len(json.loads((drive_dir / "manifest.json").read_text())["drives"][0]["frames"]) + 69 * 2 + 1
    assert f"{total} images ({total} already there)" in capsys.readouterr().out
    city = load_synth_city(work)
    lost = [f.image for f in city.drives[0].frames if f.bad == "corrupt"] + [f.image for f in
                                                                              city.drives[0].frames[5:9]]
    originals = [p.read_bytes() for p in lost]
    for p in lost:
        p.unlink()
    (work / "manifest.json").unlink()
    assert main(args) == 0
    assert f"({total - len(lost)} already there)" in capsys.readouterr().out
    assert [p.read_bytes() for p in lost] == originals
    assert (work / "manifest.json").read_bytes() == (drive_dir / "manifest.json").read_bytes()


def test_cli_refuses_a_negative_drive_count(tmp_path, capsys):
    from peng_geo.cli import main
    with pytest.raises(SystemExit) as exc:
        main(["synth", "--preset", "tiny", "--drives", "-1", "--out", str(tmp_path / "x"), "--quiet"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--drives" in err
    assert not (tmp_path / "x").exists()
