"""The real-photograph benchmark (benchmarks.real_city, benchmarks.real.datasets): the data sets' conversion to an
east-north-up frame checked against independent facts (the raw files read here with numpy), the photo-city files
it writes read back with the product's readers, the noisy metadata's statistics, the plain script on one KITTI query,
and the rows / ratios / failed-step handling. The full benchmark run is not a test (``python -m
benchmarks.real_city``). Real-data tests skip, saying why, when the data root is absent."""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

from benchmarks.real import datasets as real
from benchmarks.real_city import add_ratios, plain_script, run_pipeline, spread_after_fit_m, summary_row, table
from benchmarks.rpe.datasets import View
from peng_geo.geo import LocalFrame
from peng_geo.imagery import camera_rotation, yaw_pitch_roll_deg
from solvers import Camera, Pose


def _folder(data_root: Path, name: str) -> Path:
    folder = data_root / name
    if not folder.is_dir():
        pytest.skip(f"{folder} is absent (the shared data root lacks {name})")
    return folder


@pytest.fixture(scope="module")
def kitti(data_root):
    return real.load_kitti_photos(_folder(data_root, "kitti-seq1"))


@pytest.fixture(scope="module")
def castle(data_root):
    return real.load_strecha_photos(_folder(data_root, "strecha-castle-p19"))


def _raw_kitti_centres(folder: Path) -> np.ndarray:
    rows = [np.array(line.split(), float).reshape(3, 4) for line in (folder / "poses.txt").read_text().splitlines()
            if line.strip()]
    return np.array([T[:, 3] for T in rows])                 # camera-to-world: the centre is the last column


# ---------------------------------------------------------------------------------------------------- KITTI
def test_kitti_split_and_spacing(kitti, data_root):
    assert [kitti.views[i].name.split("/")[-1] for i in kitti.refs] == [f"{k:06d}.png" for k in range(0, 49, 8)]
    assert len(kitti.queries) == 42
    assert all(a < q < b and b - a == 8 for q, a, b in kitti.queries)
    raw = _raw_kitti_centres(data_root / "kitti-seq1")
    assert np.linalg.norm(raw[8] - raw[0]) == pytest.approx(9.6, abs=0.5)          # independent: the raw file
    assert np.linalg.norm(kitti.views[8].pose.center - kitti.views[0].pose.center) == pytest.approx(9.6, abs=0.5)


def test_kitti_enu_keeps_distances_and_faces_north(kitti, data_root):
    raw = _raw_kitti_centres(data_root / "kitti-seq1")
    enu = np.array([v.pose.center for v in kitti.views])
    for i, j in [(0, 8), (3, 41), (10, 50), (0, 50)]:
        assert np.linalg.norm(enu[i] - enu[j]) == pytest.approx(np.linalg.norm(raw[i] - raw[j]), abs=1e-5)
    # (1e-5 m: poses.txt's rotations are orthonormal to ~1e-7 and Pose re-orthonormalises them)
    np.testing.assert_allclose(enu[:, 0], raw[:, 0], atol=1e-5)             # east = x
    np.testing.assert_allclose(enu[:, 1], raw[:, 2], atol=1e-5)             # north = z (forward)
    np.testing.assert_allclose(enu[:, 2], 1.65 - raw[:, 1], atol=1e-5)      # up = -y, camera 1.65 m above the road
    yaw, pitch, roll = yaw_pitch_roll_deg(kitti.views[0].pose.R)
    assert abs((yaw + 180) % 360 - 180) < 1e-6 and abs(pitch) < 1e-6 and abs(roll) < 1e-6   # frame 0 = the axes
    # the car drives forward (north) and the cameras look where it drives, level within a degree
    assert enu[50, 1] > 55 and all(abs(yaw_pitch_roll_deg(v.pose.R)[1]) < 1.0 for v in kitti.views)


def test_kitti_plain_script_on_one_query(kitti):
    q, a, b = next(t for t in kitti.queries if t[0] == 12)
    refs = kitti.reference_views("exact")
    pose, reason, seconds = plain_script(kitti.views[q], refs[a], refs[b])
    assert pose is not None, reason
    err = np.linalg.norm(pose.center - kitti.views[q].true_pose.center)
    assert err < 0.05 and seconds > 0


# ---------------------------------------------------------------------------------------------------- Strecha
def test_castle_cameras_are_upright_and_pitched_up(castle, data_root):
    assert len(castle.refs) == 10 and len(castle.queries) == 9
    assert all(b - a == 2 and q == a + 1 for q, a, b in castle.queries)
    assert np.linalg.det(real.STRECHA_TO_ENU) == pytest.approx(1.0)           # right-handed
    angles = np.array([yaw_pitch_roll_deg(v.pose.R) for v in castle.views])
    assert 8.0 < np.median(angles[:, 1]) < 12.0 and angles[:, 1].min() > 0     # pitched up ~10 deg
    assert np.abs(angles[:, 2]).max() < 5.0                                    # small roll
    # independent: the raw camera file, world z down, so the pitch is asin(-forward_z)
    rows = [ln.split() for ln in (data_root / "strecha-castle-p19" / "cameras" / "0004.jpg.camera")
            .read_text().splitlines() if ln.strip()]
    forward = np.array(rows[4:7], float)[:, 2]                                 # camera-to-world R: column 3
    assert angles[4, 1] == pytest.approx(math.degrees(math.asin(-forward[2])), abs=1e-4)
    c3, c4 = np.array(_raw_centre(data_root, 3)), np.array(rows[7], float)
    assert np.linalg.norm(castle.views[4].pose.center - castle.views[3].pose.center) == pytest.approx(
        np.linalg.norm(c4 - c3), abs=1e-5)                                     # the conversion keeps distances
    assert castle.views[4].pose.center[2] - castle.views[3].pose.center[2] == pytest.approx(c3[2] - c4[2],
                                                                                           abs=1e-5)  # up = -z


def _raw_centre(data_root: Path, k: int) -> list[float]:
    rows = [ln.split() for ln in (data_root / "strecha-castle-p19" / "cameras" / f"{k:04d}.jpg.camera")
            .read_text().splitlines() if ln.strip()]
    return [float(v) for v in rows[7]]


# ---------------------------------------------------------------------------------------------------- the files
def test_written_city_reads_back(kitti, tmp_path):
    from peng_geo.graph.capture import read_positions
    from peng_geo.query_metadata import attach_truth, read_queries, read_truth

    files = real.write_city(kitti, "exact", tmp_path / "city", tmp_path / "queries", seed=0)
    assert sorted(p.name for p in files.city.glob("*.png")) == [f"{k:06d}.png" for k in range(0, 49, 8)]
    assert all(p.is_symlink() and p.resolve().is_relative_to(kitti.source.resolve())
               for p in files.city.glob("*.png"))
    assert not list(files.city.rglob("queries")) and len(read_positions(files.positions)) == 7
    frame = LocalFrame(*real.ORIGIN)
    queries = attach_truth(read_queries(files.queries), read_truth(files.truth, frame))
    assert len(queries) == 42
    for q, (i, _, _) in zip(queries, kitti.queries):
        truth = kitti.views[i].true_pose
        assert q.camera == kitti.views[i].camera
        np.testing.assert_allclose(q.truth.position, truth.center, atol=1e-4)
        np.testing.assert_allclose(q.truth.pose.R, truth.R, atol=1e-8)
        fix = frame.to_xy(q.gnss.lat, q.gnss.lon)
        assert np.linalg.norm(fix - truth.center[:2]) == pytest.approx(20.0, abs=1e-3) and q.gnss.sigma_m == 20.0
        dyaw = (q.heading_deg - yaw_pitch_roll_deg(truth.R)[0] + 180) % 360 - 180
        assert dyaw == pytest.approx(5.0, abs=1e-6) and q.heading_sigma_deg == 5.0


def test_noisy_metadata_statistics():
    cam = Camera.from_fov(90, 64, 48)
    views = [View(f"v{k}", Path("x.png"), cam, p, p) for k in range(3000)
             for p in [Pose.from_center(camera_rotation(30.0, 8.0, -1.0), np.array([k * 1.0, 0.0, 2.0]))]]
    noisy = real.noisy_metadata(views, np.random.default_rng(5))
    e = np.array([v.pose.center - v.true_pose.center for v in noisy])
    np.testing.assert_allclose(e[:, 2], 0.0, atol=1e-9)
    assert e[:, :2].std() == pytest.approx(1.5, rel=0.1)
    lag1 = np.mean([np.corrcoef(e[:-1, k], e[1:, k])[0, 1] for k in range(2)])
    assert lag1 == pytest.approx(0.9, abs=0.03)
    angles = np.array([yaw_pitch_roll_deg(v.pose.R) for v in noisy])
    assert (angles[:, 0] - 30.0).std() == pytest.approx(2.0, rel=0.1)
    np.testing.assert_allclose(angles[:, 1:], [[8.0, -1.0]] * len(noisy), atol=1e-9)
    again = real.noisy_metadata(views, np.random.default_rng(5))
    assert all(a.pose == b.pose for a, b in zip(noisy, again))                 # seeded


# ---------------------------------------------------------------------------------------------------- rows
def test_rows_ratios_and_failures():
    s = {"n_queries": 4, "failures": 1, "median_m": 0.02, "p90_m": 0.05, "max_m": None, "median_rot_deg": 0.1,
         "median_query_s": 0.3}
    rows = [summary_row("kitti", "exact", "baseline", None, {**s, "median_m": 0.01, "failures": 0}),
            summary_row("kitti", "exact", "peng-graph", "sameview", s),
            summary_row("kitti", "exact", "peng-hloc", "hloc", {"error": "precompute failed", "n": 4}),
            summary_row("kitti", "noisy", "peng-graph", "gnss", s)]
    add_ratios(rows)
    assert [r["median_ratio"] for r in rows] == [1.0, pytest.approx(2.0), None, None]
    assert rows[1]["success"] == 3 and rows[2]["success"] == 0 and rows[2]["median_m"] is None
    keys = {"dataset", "variant", "method", "backend", "n", "success", "median_m", "p90_m", "max_m",
            "median_rot_deg", "median_query_s"}
    assert all(keys <= set(r) for r in rows)
    text = table(rows)
    assert "| 2.00 |" in text and "precompute failed" in text and "3/4" in text


def test_a_failing_cli_step_is_a_failed_row(tmp_path):
    files = real.CityFiles(tmp_path / "empty", tmp_path / "empty" / "positions.csv", tmp_path / "q.csv",
                           tmp_path / "t.csv")
    files.city.mkdir()
    rows, info = run_pipeline(files, "exact", tmp_path / "eval", ("sameview", "hloc"), None, 120.0)
    assert info["failed_step"] == "graph build" and "exit 2" in info["error"]
    assert [r["backend"] for r in rows] == ["sameview", "hloc"] and all(r["error"] == info["error"] for r in rows)
    assert not os.path.exists(tmp_path / "eval" / "metrics.json")


def test_spread_after_fit_removes_exactly_what_it_names():
    """Positions off by a shared offset, turn and scale (what correlated GNSS leaves) plus 2 cm of scatter: the
    offset-only spread keeps the turn and scale, the rigid one the scale, the similarity one only the scatter."""
    rng = np.random.default_rng(3)
    truth = np.column_stack([rng.uniform(-3, 3, 30), np.linspace(-30, 30, 30)])
    scatter = rng.normal(0, 0.02, truth.shape)
    turn = math.radians(1.0)
    R = np.array([[math.cos(turn), -math.sin(turn)], [math.sin(turn), math.cos(turn)]])
    est = 1.03 * truth @ R.T + np.array([1.5, -0.7]) + scatter
    s = spread_after_fit_m(est, truth)
    assert s["similarity"] == pytest.approx(np.sqrt(np.mean(np.sum((scatter - scatter.mean(0)) ** 2, 1))), rel=0.1)
    assert s["similarity"] < 0.03 < 0.3 < s["rigid"] < s["offset"]
    assert spread_after_fit_m(est[:2], truth[:2]) == {"offset": None, "rigid": None, "similarity": None}


@pytest.mark.slow
def test_kitti_noisy_references_are_consistent_from_their_images(kitti, tmp_path):
    """KITTI with GNSS 1.5 m off, correlated along the drive: the store chains the references from their images
    (relative rotations, directions and baseline ratios) and fits them to the GNSS, so beyond a shared offset, turn
    and scale they sit within centimetres of the truth, where the GNSS positions scatter by decimetres."""
    from benchmarks.real_city import store_reference_error
    from peng_geo.graph.images import build_from_images
    from peng_geo.graph.io import save_graph
    from peng_geo.references.precompute import precompute
    from peng_geo.references.store import PriorOptions, StoreConfig

    files = real.write_city(kitti, "noisy", tmp_path / "city", tmp_path / "q", seed=0)
    save_graph(build_from_images(files.city, positions=files.positions, order="name"), files.city / "graph.json")
    precompute(files.city, None, StoreConfig(priors=PriorOptions(gnss_sigma_m=1.5, yaw_sigma_deg=2.0)), workers=1,
               progress=False)
    store = store_reference_error(files.city, kitti)
    noisy = kitti.reference_views("noisy", 0).values()
    gnss = spread_after_fit_m(np.array([v.pose.center[:2] for v in noisy]),
                              np.array([v.true_pose.center[:2] for v in noisy]))
    assert store["spread_similarity_m"] < 0.06 and gnss["similarity"] > 0.3, (store, gnss)
    # Not worse than the GNSS itself.
    assert store["median_m"] <= real.reference_metadata_error(kitti, "noisy", 0)["position_median_m"] + 0.05
