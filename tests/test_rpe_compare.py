"""The relative pose benchmark (benchmarks.rpe): metrics against hand-computed values, each loader on a small slice
of its data (checked against independent facts about the data), the unavailable listing, outputs' schema, and one
small end-to-end run on the tiny synthetic city."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from benchmarks.rpe import datasets, methods, metrics
from benchmarks.rpe.cache import MatchCache, PairMatches
from solvers import Pose
from synth_fixtures import tiny_dir  # noqa: F401  (pytest fixture)

INF = math.inf


# ---------------------------------------------------------------------------------------------------- metrics
def test_auc_matches_hand_computed_trapezoids():
    # errors 0 and 5, threshold 10: recall 1/2 at 0, rising linearly to 1 at 5, flat to 10:
    # area = 0.5 * 5 * (0.5 + 1) + 5 * 1 = 8.75 -> 0.875
    assert metrics.pose_auc([5.0, 0.0], (10.0,)) == pytest.approx([0.875])
    # one error 2 and one failure, threshold 4: (0,0)->(2,0.5) area 0.5, flat 0.5 to 4 area 1 -> 1.5 / 4
    assert metrics.pose_auc([2.0, INF], (4.0,)) == pytest.approx([0.375])
    # errors 10 and 30 at thresholds 5/10/20: nothing below 5 or 10; at 20 the ramp (0,0)->(10,0.5) gives 2.5 and
    # the flat 0.5 from 10 to 20 gives 5 -> 7.5 / 20; the error beyond the threshold contributes nothing
    assert metrics.pose_auc([30.0, 10.0], (5.0, 10.0, 20.0)) == pytest.approx([0.0, 0.0, 0.375])


def test_failures_are_infinite_errors():
    assert metrics.pose_auc([INF, INF], (5.0, 10.0)) == [0.0, 0.0]
    assert metrics.pose_auc([math.nan], (5.0,)) == [0.0]          # NaN = not estimated = failure
    assert metrics.pose_auc([], (5.0,)) == [0.0]
    assert metrics.robust_quantile([1.0, 2.0, INF], 0.5) == 2.0
    assert metrics.robust_quantile([1.0, INF], 0.5) == INF        # half failed: the median is a failure
    assert metrics.robust_quantile([1.0, 3.0], 0.5) == 2.0
    assert metrics.robust_quantile([0.0, 10.0, 20.0, 30.0, 40.0, 50.0], 0.9) == pytest.approx(45.0)


def test_top_k_counts_at_or_below_each_threshold():
    assert metrics.top_k([0.1, 0.25, 1.0, 6.0, INF], (0.25, 1.0, 5.0)) == pytest.approx([0.4, 0.6, 0.6])
    assert metrics.top_k([], (1.0,)) == [0.0]


def test_summary_of_a_small_hand_made_list():
    errs = [metrics.PoseErrors(0.1, 1.0, 3.0), metrics.PoseErrors(2.0, 4.0, 2.0), metrics.FAILED,
            metrics.PoseErrors(0.3, 0.5, 0.5)]
    s = metrics.summarise(errs)
    assert s["n"] == 4 and s["success_rate"] == 0.75
    assert s["median_pos_err_m"] == pytest.approx((0.3 + 2.0) / 2)
    assert s["top_025m"] == 0.25 and s["top_1m"] == 0.5 and s["top_5m"] == 0.75
    assert s["p90_pos_err_m"] == INF
    assert s["median_rot_err_deg"] == pytest.approx(2.5)
    # AUC errors max(rot, dir) = 3, 4, inf, 0.5; AUC@5 by hand: sorted 0.5, 3, 4 with recalls 1/4, 2/4, 3/4
    area = 0.5 * 0.5 * 0.25 + 2.5 * (0.25 + 0.5) / 2 + 1.0 * (0.5 + 0.75) / 2 + 1.0 * 0.75
    assert s["auc5"] == pytest.approx(100 * area / 5)
    assert metrics.summarise(errs, has_position=False)["median_pos_err_m"] is None


def test_relative_pose_errors_of_known_perturbations():
    truth = Pose(np.eye(3), np.array([0.0, 0.0, 1.0]))
    est = Pose(Rotation.from_euler("y", 10, degrees=True).as_matrix(), np.array([1.0, 0.0, 0.0]))
    rot, direction = metrics.relative_pose_errors(est, truth)
    assert rot == pytest.approx(10.0) and direction == pytest.approx(90.0)
    # scale is not an error: direction only
    assert metrics.relative_pose_errors(Pose(np.eye(3), np.array([0, 0, 7.0])), truth) == pytest.approx((0, 0))


def test_ray_intersection_and_chordal_mean():
    target = np.array([3.0, -1.0, 2.0])
    centres = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    dirs = (target - centres) / np.linalg.norm(target - centres, axis=1, keepdims=True)
    assert np.allclose(methods.intersect_rays(centres, dirs), target, atol=1e-6)
    Ra, Rb = (Rotation.from_euler("z", a, degrees=True).as_matrix() for a in (10, 30))
    assert np.allclose(methods.chordal_mean([Ra, Rb]), Rotation.from_euler("z", 20, degrees=True).as_matrix())


# ---------------------------------------------------------------------------------------------------- loaders
@pytest.fixture(scope="module")
def kitti_root(data_root: Path) -> Path:
    root = data_root / "kitti-seq1"
    if not (root / "poses.txt").is_file():
        pytest.skip(f"{root} (poses.txt, calib.txt, image_l/) is absent")
    return root


@pytest.fixture(scope="module")
def strecha_root(data_root: Path) -> Path:
    root = data_root / "strecha-fountain-p11"
    if not (root / "cameras").is_dir():
        pytest.skip(f"{root} (cameras/, images/) is absent")
    return root


def test_kitti_loader_slice_references_every_10m_queries_between(kitti_root):
    ds = datasets.load_kitti(kitti_root.parent, limit=9)      # a data root works as well as the folder
    assert ds.notes["step"] == 8 and 9.0 < ds.notes["spacing_m"] < 11.0   # ~1.2 m per frame (SOURCE.md)
    assert len(ds.items) == 9 and [it.split for it in ds.items[:5]] == ["val", "test", "test", "test", "val"]
    for it in ds.items:
        a, b, q = it.refs[0].pose.center, it.refs[1].pose.center, it.query.pose.center
        s = np.dot(q - a, b - a) / np.dot(b - a, b - a)
        assert 0.0 < s < 1.0, "the query must lie between its two references"
        # the car drives forward: the next reference lies ahead along the camera's z axis
        ahead = it.refs[0].pose.transform(b[None])[0]
        assert ahead[2] > 0.95 * np.linalg.norm(ahead)
        assert it.query.camera.size == (1226, 370) and it.query.image.is_file()
    assert ds.items[0].refs[0].name.endswith("000000.png") and ds.items[0].query.name.endswith("000001.png")
    assert len(ds.items[0].refs) == 3  # frames 1..7: references 0, 8 and the outer 16 (nothing before 0)
    assert [r.name[-10:-4] for r in ds.items[7].refs] == ["000008", "000016", "000000", "000024"]


def test_strecha_loader_slice_triplets_and_pairs(strecha_root):
    tri = datasets.load_strecha(strecha_root, "triplets", limit=3)
    assert [it.query.name.split("/")[-1] for it in tri.items] == ["0001.jpg", "0002.jpg", "0003.jpg"]
    it = tri.items[1]
    assert [r.name.split("/")[-1] for r in it.refs] == ["0001.jpg", "0003.jpg", "0000.jpg", "0004.jpg"]
    pairs = datasets.load_strecha(strecha_root, "pairs", limit=3)
    assert [len(p.refs) for p in pairs.items] == [1, 1, 1]
    for p in pairs.items:  # SOURCE.md: baselines of neighbouring images 1.4-1.8 m
        assert 1.2 < np.linalg.norm(p.query.pose.center - p.refs[0].pose.center) < 2.0
    # x ~ K R^T (X - C): a point 5 m in front of camera 0 along its optical axis projects to the principal point
    v = pairs.items[0].refs[0]
    X = v.pose.center + 5.0 * v.pose.R[2]
    uv = v.camera.project(v.pose.transform(X[None]))[0]
    assert np.allclose(uv, [v.camera.cx, v.camera.cy], atol=1e-6)


def test_synthetic_loader_crops_are_labelled_with_the_pose_they_were_cut_at(tiny_dir):
    from peng_geo.imagery import perspective_crop
    from peng_geo.synth import load_synth_city
    exact = datasets.load_synthetic(tiny_dir, "exact", limit=3)
    stored = datasets.load_synthetic(tiny_dir, "stored", limit=3)
    city = load_synth_city(tiny_dir)
    man = json.loads((tiny_dir / "manifest.json").read_text())
    by_id = {n["id"]: n for n in man["nodes"]}
    for k, (ie, is_) in enumerate(zip(exact.items, stored.items)):
        q = city.queries[k]
        assert ie.query.true_pose == q.pose and [r.name for r in ie.refs] == [r.name for r in is_.refs]
        for r_e, r_s in zip(ie.refs, is_.refs):
            node = by_id[r_e.name.split("/")[-1]]
            # the same pixels: a crop cut from the TRUE panorama yaw at the bearing the exact pose claims
            bearing = math.degrees(math.atan2(r_e.true_pose.R[2, 0], r_e.true_pose.R[2, 1]))
            pano = city.panorama(node["index"])
            twin = perspective_crop(pano, node["yaw_deg"], q.camera.hfov_deg, bearing % 360,
                                    size=r_e.camera.size).image
            assert np.abs(twin.astype(int) - r_e.load().astype(int)).mean() < 1.0
            # exact: the manifest's camera centre; stored: off by exactly the manifest's metadata error
            assert np.allclose(r_e.pose.center, node["xyz"], atol=1e-6)
            err = np.hypot(node["error"]["east_m"], node["error"]["north_m"])
            assert np.linalg.norm(r_s.pose.center - r_e.pose.center) == pytest.approx(err, abs=1e-3)
        # the first two references bracket the query along its edge
        a, b = (np.array(by_id[r.name.split("/")[-1]]["xyz"][:2]) for r in ie.refs[:2])
        qc = q.pose.center[:2]
        assert 0.0 < np.dot(qc - a, b - a) / np.dot(b - a, b - a) < 1.0


def test_missing_folders_are_reported_not_crashed(tmp_path):
    with pytest.raises(datasets.DatasetUnavailable, match="poses.txt"):
        datasets.load_kitti(tmp_path)
    with pytest.raises(datasets.DatasetUnavailable, match="cameras"):
        datasets.load_strecha(tmp_path)
    with pytest.raises(datasets.DatasetUnavailable, match="manifest.json"):
        datasets.load_synthetic(tmp_path)


# ---------------------------------------------------------------------------------------------------- listing, IO
def test_unavailable_listing_names_every_missing_method_with_its_reason():
    import matchers
    ok, missing = methods.matcher_availability()
    status = matchers.available()
    names = {s.label for s in ok}
    for name in methods.CANDIDATE_MATCHERS:
        assert (name in names) != (name in missing), name
        if status[name] is not True:
            assert missing[name] == status[name] and len(missing[name]) > 20
    assert ("mast3r" in names) != ("mast3r" in missing)
    usable, missing_s = methods.solver_availability()
    from solvers import ABSOLUTE_METHODS, RELATIVE_METHODS
    assert set(usable["absolute"]) | {k.split(":")[1] for k in missing_s if k.startswith("absolute")} == \
        set(ABSOLUTE_METHODS)
    assert set(usable["relative"]) | {k.split(":")[1] for k in missing_s if k.startswith("relative")} == \
        set(RELATIVE_METHODS)


def test_match_cache_round_trip(tmp_path):
    cache = MatchCache(tmp_path / "m.h5")
    m = PairMatches(np.array([[1.5, 2.25]]), np.array([[3.0, 4.0]]), np.array([0.9]), np.array([[0, 7]]), 0.01)
    cache.put("a/q.jpg", "b/r.jpg", m)
    cache.put_extract_time("a/q.jpg", 0.2)
    cache.save()
    again = MatchCache(tmp_path / "m.h5")
    assert ("a/q.jpg", "b/r.jpg") in again and ("b/r.jpg", "a/q.jpg") not in again
    back = again.pairs[("a/q.jpg", "b/r.jpg")]
    assert np.array_equal(back.keypoints0, m.keypoints0) and np.array_equal(back.indices, m.indices)
    assert again.extract_s == {"a/q.jpg": 0.2} and back.match_s == 0.01


# ---------------------------------------------------------------------------------------------------- end to end
def test_tiny_city_end_to_end_rows_schema_and_accuracy(tiny_dir, tmp_path):
    from benchmarks.rpe.report import JSON_FIELDS, write_outputs
    from benchmarks.rpe.runner import run_dataset
    ds = datasets.load_synthetic(tiny_dir, "exact", limit=8)
    results = run_dataset(ds, [methods.MatcherSpec("sift", "sift")], {"absolute": ["pycolmap"], "relative": []},
                          ("tri4",), tmp_path / "cache", log=lambda s: None)
    rows = {r.row["path"]: r.row for r in results}
    assert set(rows) == {"baseline", "tri4"} and rows["tri4"]["n"] == 6  # 2 of 8 items are validation
    # exact poses: wrongly labelled crops would put the query metres off, not decimetres
    assert rows["tri4"]["median_pos_err_m"] < 0.5 and rows["tri4"]["success_rate"] >= 0.8
    write_outputs(tmp_path / "out", results, {"matchers": {"loftr": "weights missing"}}, {})
    doc = json.loads((tmp_path / "out" / "results.json").read_text())
    assert set(JSON_FIELDS) <= set(doc["rows"][0]) and doc["unavailable"]["matchers"]["loftr"] == "weights missing"
    assert (tmp_path / "out" / "results.csv").read_text().count("\n") == 3
    assert (tmp_path / "out" / "cdf_synthetic.png").stat().st_size > 1000
    # a rerun reads every match from the cache (nothing recomputed: same timings)
    again = run_dataset(ds, [methods.MatcherSpec("sift", "sift")], {"absolute": ["pycolmap"], "relative": []},
                        ("tri4",), tmp_path / "cache", log=lambda s: None)
    assert [r.row["median_match_s"] for r in again] == [r.row["median_match_s"] for r in results]
