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
from solvers import Pose, SolverInputError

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


def test_reference_offset_is_the_norm_of_the_mean_horizontal_offset():
    assert metrics.reference_offset_m(np.array([[1.0, 0.0], [3.0, 0.0]])) == pytest.approx(2.0)
    # height ignored; offsets in opposite directions cancel (a shared shift is what a method inherits)
    assert metrics.reference_offset_m(np.array([[1.0, 1.0, 5.0], [-1.0, 1.0, 0.0]])) == pytest.approx(1.0)
    assert metrics.reference_offset_m(np.array([[2.0, 0.0], [-2.0, 0.0]])) == pytest.approx(0.0)
    with pytest.raises(ValueError, match="reference offsets"):
        metrics.reference_offset_m(np.zeros((0, 2)))


def test_metadata_offset_of_the_stored_city_follows_the_manifest_errors(tiny_dir):
    man = json.loads((tiny_dir / "manifest.json").read_text())
    error_of = {n["id"]: np.array([n["error"]["east_m"], n["error"]["north_m"]]) for n in man["nodes"]}
    assert datasets.metadata_offset(datasets.load_synthetic(tiny_dir, "exact", limit=8)) is None
    stored = datasets.load_synthetic(tiny_dir, "stored", limit=8)
    expected = [np.linalg.norm(np.mean([error_of[r.name.split("/")[-1]] for r in it.refs], axis=0))
                for it in stored.split("test")]
    got = datasets.metadata_offset(stored)
    assert len(expected) == 6 and got["median_m"] == pytest.approx(np.median(expected), abs=1e-3)
    assert got["p90_m"] == pytest.approx(np.percentile(expected, 90), abs=1e-3) and got["median_m"] > 0.1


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
                          ("tri4", "mle", "mle-index", "map"), tmp_path / "cache", log=lambda s: None)
    rows = {r.row["path"]: r.row for r in results}
    assert set(rows) == {"baseline", "tri4", "mle", "mle-index", "map"} and rows["tri4"]["n"] == 6  # 2 are val
    # exact poses: wrongly labelled crops would put the query metres off, not decimetres
    for path in ("tri4", "mle", "mle-index", "map"):
        assert rows[path]["median_pos_err_m"] < 0.5 and rows[path]["success_rate"] >= 0.8, path
    # reference-only work is offline: the 2D-3D path matches the query once, so it charges less online
    assert rows["map"]["median_offline_s"] > 0 and rows["map"]["median_match_s"] < rows["tri4"]["median_match_s"]
    write_outputs(tmp_path / "out", results, {"matchers": {"loftr": "weights missing"}}, {})
    doc = json.loads((tmp_path / "out" / "results.json").read_text())
    assert set(JSON_FIELDS) <= set(doc["rows"][0]) and doc["unavailable"]["matchers"]["loftr"] == "weights missing"
    assert (tmp_path / "out" / "results.csv").read_text().count("\n") == 6
    assert (tmp_path / "out" / "cdf_synthetic.png").stat().st_size > 1000
    # a rerun reads every match from the cache (the files are not rewritten, the same matches give the same
    # errors); only the online seconds are measured again, side by side
    caches = sorted((tmp_path / "cache").rglob("*.h5"))
    stamps = [p.stat().st_mtime_ns for p in caches]
    again = run_dataset(ds, [methods.MatcherSpec("sift", "sift")], {"absolute": ["pycolmap"], "relative": []},
                        ("tri4",), tmp_path / "cache", log=lambda s: None)
    assert [p.stat().st_mtime_ns for p in caches] == stamps and len(caches) == 4
    assert [r.row["median_pos_err_m"] for r in again] == [r.row["median_pos_err_m"] for r in results[:2]]
    assert all(r.row["median_match_s"] > 0 for r in again)



# ---------------------------------------------------------------------------------------------------- query-size sweep
def test_query_size_sweep_candidates_follow_the_query_native_size():
    for name in methods.QUERY_SWEEP_MATCHERS:
        for long_side, sizes in ((640, [320, 400, 480, 640]), (1241, [620, 776, 931, 1241])):
            members = methods.query_sweep(name).sweep_members(long_side)
            assert [m.query_px for m in members] == sizes and all(m.family == f"{name}-qval" for m in members)
            for m in members[:-1]:  # downscaled queries: own caches (their query features differ)
                assert dict(m.query_config) == {"resize_max": m.query_px} and m.cache_name == f"{name}-q{m.query_px}"
                assert m.create(query=True).config.resize_max == m.query_px and \
                    m.create().config.resize_max is None  # references stay at full resolution
            full = members[-1]  # the full-size query is the plain matcher: it shares that row's cache
            assert full.query_config == () and full.cache_name == methods.MatcherSpec(name, name).cache_name


def test_pick_query_size_takes_the_smallest_query_within_the_baseline_validation_error():
    from benchmarks.rpe.runner import pick_query_size
    budget = (0.025, -1.0)  # baseline: 2.5 cm median on validation, all solved
    assert pick_query_size([(0.031, -1.0), (0.024, -1.0), (0.020, -1.0)], budget) == 1
    assert pick_query_size([(0.025, -1.0), (0.010, -1.0)], budget) == 0  # "no worse" includes equal
    # the same median but fewer solved is worse than the baseline
    assert pick_query_size([(0.025, -0.9), (0.030, -1.0), (0.020, -1.0)], budget) == 2
    # none within the budget (or no budget): the most accurate on validation
    assert pick_query_size([(0.05, -1.0), (0.03, -1.0), (0.04, -1.0)], budget) == 1
    assert pick_query_size([(0.05, -1.0), (0.03, -1.0)], None) == 1
    # no validation items: the full-size query
    assert pick_query_size([None, None, None], budget) == 2


def test_query_size_sweep_reports_the_member_chosen_on_validation_as_its_own_row(tiny_dir, tmp_path):
    from dataclasses import replace

    from benchmarks.rpe.runner import run_dataset
    ds = datasets.load_synthetic(tiny_dir, "exact", limit=5)   # items 0 and 4 validate, 1-3 are the test
    assert [it.split for it in ds.items] == ["val", "test", "test", "test", "val"]
    solvers = {"absolute": ["pycolmap"], "relative": []}
    logged: list[str] = []
    rows = [r.row for r in run_dataset(ds, [methods.query_sweep("sift")], solvers, ("map",), tmp_path / "cache",
                                       log=logged.append)]
    assert [(r["matcher"], r["path"]) for r in rows] == [("baseline", "baseline"), ("sift-qval", "map")]
    sweep = rows[1]
    long_side = max(max(it.query.camera.width, it.query.camera.height) for it in ds.items)
    members = {m.query_px: m for m in methods.query_sweep("sift").sweep_members(long_side)}
    assert sweep["query_px"] in members
    assert any("sift-qval / map / pycolmap: query" in line and "baseline" in line for line in logged)
    # the row is the chosen member's own test result: the same threshold, the same errors
    alone = run_dataset(ds, [replace(members[sweep["query_px"]], family="")], solvers, ("map",),
                        tmp_path / "cache", log=lambda s: None)[1].row
    assert alone["threshold_px"] == sweep["threshold_px"]
    assert alone["median_pos_err_m"] == sweep["median_pos_err_m"] and alone["auc10"] == sweep["auc10"]


# ---------------------------------------------------------------------------------------------------- ML paths
def _scene(seed: int, n_points: int = 150, noise_px: float = 0.5):
    """Known geometry: points 8-40 m ahead, four references 5 m apart on the x axis looking +z, the query between
    the middle two; every projection with Gaussian pixel noise. Returns (cam, ref poses, query pose, points,
    noisy pixels per view (5, N, 2), the query last)."""
    from solvers import Camera
    rng = np.random.default_rng(seed)
    cam = Camera(320.0, 320.0, 319.5, 239.5, 640, 480)
    X = np.c_[rng.uniform(-12, 12, n_points), rng.uniform(-4, 3, n_points), rng.uniform(8, 40, n_points)]
    refs = [Pose.from_center(np.eye(3), np.array([x, 0.0, 0.0])) for x in (-5.0, 0.0, 5.0, 10.0)]
    yaw = Rotation.from_euler("y", 3, degrees=True).as_matrix()
    query = Pose.from_center(yaw, np.array([2.1, 0.2, 0.4]))
    px = np.stack([cam.project(p.transform(X)) for p in (*refs, query)])
    return cam, refs, query, X, px + rng.normal(0, noise_px, px.shape)


def test_triangulate_tracks_is_exact_without_noise_and_nan_for_single_observations():
    from solvers.bundle import Observations, triangulate_tracks
    cam, refs, _, X, _ = _scene(0)
    px = np.stack([cam.project(p.transform(X)) for p in refs])
    n = len(X)
    # point i seen by views 0..(i % 4) (one to four views): the one-view points cannot be placed
    obs = [(i, v) for i in range(n) for v in range(i % 4 + 1)]
    o = Observations([i for i, _ in obs], [v for _, v in obs], np.array([px[v, i] for i, v in obs]))
    got = triangulate_tracks(o, [(cam, p) for p in refs], n)
    single = np.arange(n) % 4 == 0
    assert np.all(np.isnan(got[single])) and np.allclose(got[~single], X[~single], atol=1e-6)


def test_joint_refinement_beats_two_view_triangulation_plus_pnp():
    """The ML estimate (all four references' and the query's observations, reference poses fixed) must be more
    accurate than triangulating the two nearest references and running PnP on the same noisy pixels, and exact
    without noise."""
    from solvers import estimate_absolute_pose, triangulate
    from solvers.bundle import Observations, refine_structure, triangulate_ml
    plain, ml = [], []
    for seed in range(6):
        cam, refs, query, X, px = _scene(seed)
        n = len(X)
        X2, ok = triangulate(px[1], px[2], cam, refs[1], cam, refs[2], min_triangulation_angle_deg=0.0)
        pnp = estimate_absolute_pose(px[4][ok], X2[ok], cam, "poselib", seed=0, max_error_px=2.0)
        plain.append(np.linalg.norm(pnp.pose.center - query.center))
        views = [(cam, p) for p in refs]
        o = Observations(np.repeat(np.arange(n), 4), np.tile(np.arange(4), n), px[:4].transpose(1, 0, 2).reshape(-1, 2))
        Xml, valid, _ = triangulate_ml(o, views, n, max_error_px=4.0, min_angle_deg=0.0)
        idx = np.flatnonzero(valid)
        local = np.full(n, -1)
        local[idx] = np.arange(len(idx))
        keep = valid[o.point]
        joint = Observations(np.r_[local[o.point[keep]], np.arange(len(idx))], np.r_[o.view[keep], np.full(len(idx), 4)],
                             np.r_[o.pixels[keep], px[4][idx]])
        _, pose, _ = refine_structure(Xml[idx], joint, views + [(cam, pnp.pose)], free_view=4, scale_px=2.0)
        ml.append(np.linalg.norm(pose.center - query.center))
    assert np.median(ml) < 0.8 * np.median(plain) and sum(a < b for a, b in zip(ml, plain)) >= 4, (ml, plain)
    # noise-free: back to the truth from a start about as far off as PnP's (a few pixels; the Cauchy loss has a
    # basin, not a global guarantee: from 0.3 m off it stalls)
    cam, refs, query, X, _ = _scene(0)
    px = np.stack([cam.project(p.transform(X)) for p in (*refs, query)])
    n = len(X)
    o = Observations(np.repeat(np.arange(n), 5), np.tile(np.arange(5), n), px.transpose(1, 0, 2).reshape(-1, 2))
    start = Pose.from_center(query.R @ Rotation.from_rotvec([0.002, -0.002, 0.001]).as_matrix(), query.center + 0.05)
    _, pose, err = refine_structure(X + 0.02, o, [(cam, p) for p in refs] + [(cam, start)], free_view=4,
                                    max_nfev=200)
    assert np.linalg.norm(pose.center - query.center) < 1e-5 and np.max(err) < 1e-4


def test_joint_refinement_reaches_the_robust_minimum_that_scipy_reaches():
    """Independent check of the Schur-complement LM: scipy's least_squares (trf, its own soft_l1 loss) on the same
    cost, from the same start, with outliers among the pixels, ends at no lower cost than ours, and both poses
    agree to a millimetre."""
    from scipy.optimize import least_squares
    from solvers.bundle import Observations, refine_structure
    cam, refs, query, X, px = _scene(2, n_points=80, noise_px=0.7)
    px[4, :8] += 25.0                                              # outliers in the query
    n = len(X)
    o = Observations(np.repeat(np.arange(n), 5), np.tile(np.arange(5), n), px.transpose(1, 0, 2).reshape(-1, 2))
    start = Pose.from_center(query.R @ Rotation.from_rotvec([0.003, 0.002, -0.001]).as_matrix(), query.center + 0.08)
    views = [(cam, p) for p in refs] + [(cam, start)]
    X0 = X + np.random.default_rng(0).normal(0, 0.05, X.shape)
    Xr, pose, _ = refine_structure(X0, o, views, free_view=4, scale_px=1.0, max_nfev=200)

    def residuals(x):
        R = Rotation.from_rotvec(x[:3]).as_matrix() @ start.R
        P = [p for p in refs] + [Pose(R, x[3:6])]
        Xs = x[6:].reshape(-1, 3)
        return np.concatenate([cam.project(P[v].transform(Xs[o.point[o.view == v]])) - o.pixels[o.view == v]
                               for v in range(5)]).ravel()

    ref = least_squares(residuals, np.r_[np.zeros(3), start.t, X0.ravel()], loss="soft_l1", f_scale=1.0,
                        method="trf", x_scale="jac", max_nfev=2000, ftol=1e-12, xtol=1e-12)
    mine = np.r_[Rotation.from_matrix(pose.R @ start.R.T).as_rotvec(), pose.t, Xr.ravel()]
    cost = lambda x: np.sum(2 * (np.sqrt(1 + residuals(x) ** 2) - 1))
    assert cost(mine) <= cost(ref.x) * (1 + 1e-6)
    assert np.linalg.norm(pose.center - Pose(Rotation.from_rotvec(ref.x[:3]).as_matrix() @ start.R, ref.x[3:6]).center) < 1e-3
    with pytest.raises(SolverInputError, match="loss must be one of"):
        refine_structure(X0, o, views, free_view=4, loss="tukey")


def test_tracks_join_references_drop_inconsistent_ones_and_link_the_query():
    from benchmarks.rpe.tracks import build_tracks, link_query, track_descriptors
    cam, refs, _, X, px = _scene(1, n_points=6, noise_px=0.0)
    views = [(cam, p) for p in refs[:3]]

    def pm(a: int, b: int, idx: list[tuple[int, int]], kp_a: np.ndarray, kp_b: np.ndarray) -> PairMatches:
        i = np.array(idx)
        return PairMatches(kp_a[i[:, 0]], kp_b[i[:, 1]], np.ones(len(i)), i, 0.0)

    # feature f of every reference is point f, plus reference 0's feature 6 that reference 2's feature 5 also
    # matches (no mutual check): point 5's track then holds two features of one image, inconsistent, dropped
    kp0 = np.r_[px[0], px[0][5:6] + 40.0]
    pairs = [(0, 1, pm(0, 1, [(f, f) for f in range(6)], kp0, px[1])),
             (2, 0, pm(2, 0, [(0, 0), (1, 1), (5, 5), (5, 6)], px[2], kp0))]
    tm = build_tracks(pairs, views, max_error_px=2.0, min_angle_deg=0.0)
    assert tm.num_valid == 5
    valid_pts = tm.points[tm.valid]
    assert np.allclose(np.sort(valid_pts[:, 2]), np.sort(X[:5, 2]), atol=1e-6)
    # the query: features 10..12 match points 0..2 (feature 10 through two references); feature 13 matches
    # point 4 in reference 0 and point 3 in reference 1 (a tie: the nearer reference, listed first, wins);
    # feature 14 matches point 3 in reference 1 only
    qpx = np.arange(30, dtype=float).reshape(15, 2)

    def qm(idx: list[tuple[int, int]], kp_ref: np.ndarray) -> PairMatches:
        i = np.array(idx)
        return PairMatches(qpx[i[:, 0]], kp_ref[i[:, 1]], np.ones(len(i)), i, 0.0)

    q0 = qm([(10, 0), (11, 1), (12, 2), (13, 4)], kp0)
    q1 = qm([(10, 0), (13, 3), (14, 3)], px[1])
    q_px, tid, keys = link_query(tm, [(0, q0), (1, q1)])
    point_of = {int(k): int(np.argmin(np.linalg.norm(X - tm.points[t], axis=1))) for k, t in zip(keys, tid)}
    assert point_of == {10: 0, 11: 1, 12: 2, 13: 4, 14: 3}
    assert np.array_equal(q_px[list(keys).index(13)], qpx[13])
    # one descriptor per valid track: the normalised mean (float), the bitwise majority (binary)
    d = {v: np.eye(8, dtype=np.float32)[:7] * 512 for v in range(3)}
    ids, desc = track_descriptors(tm, d)
    assert list(ids) == list(np.flatnonzero(tm.valid)) and np.allclose(np.linalg.norm(desc, axis=1), 512)
    b = {v: np.packbits(np.eye(8, dtype=bool)[:7] | (v == 0), axis=1) for v in range(3)}
    _, bits = track_descriptors(tm, b)
    assert bits.dtype == np.uint8 and bits.shape == (5, 1)
    # points 0, 1 are seen by all three references (reference 0's all-ones against two single-bit copies: the
    # single bit wins), points 2-4 by references 0 and 1 only (a 1-1 tie per bit counts as set: all ones)
    point = [int(np.argmin(np.linalg.norm(X - tm.points[t], axis=1))) for t in ids]
    expected = [np.packbits(np.eye(8, dtype=bool)[f])[0] if f < 2 else 0xFF for f in point]
    assert bits[:, 0].tolist() == expected


def test_outer_references_pair_with_the_nearer_near_reference():
    from benchmarks.rpe.mle import ref_pairs
    cam = _scene(0)[0]

    def item(xs: list[float]) -> datasets.Item:
        views = [datasets.View(f"r{x}", Path("x.png"), cam, Pose.from_center(np.eye(3), np.array([x, 0, 0])),
                               Pose.from_center(np.eye(3), np.array([x, 0, 0]))) for x in xs]
        return datasets.Item("i", views[0], tuple(views), "test")

    assert ref_pairs(item([0.0, 10.0, -10.0, 20.0])) == [(0, 1), (2, 0), (1, 3)]
    assert ref_pairs(item([0.0, 10.0, 20.0])) == [(0, 1), (1, 2)]  # KITTI's first interval: no reference before


def test_online_time_excludes_reference_only_matches():
    cam = _scene(0)[0]
    views = [datasets.View(n, Path("x.png"), cam, Pose(), Pose()) for n in ("q", "a", "b")]
    it = datasets.Item("i", views[0], (views[1], views[2]), "test")
    times = {("q", "a"): 0.1, ("q", "b"): 0.2, ("a", "b"): 0.4}

    class Prov:
        def get(self, a: str, b: str) -> PairMatches:
            return PairMatches(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), None, times[(a, b)])

        def match_s(self, a: str, b: str) -> float:
            return self.get(a, b).match_s

        def extract_s(self, name: str) -> float:
            return 1.0 if name == "q" else 9.0

    assert methods.match_seconds(it, Prov(), "tri2") == pytest.approx(1.3)
    assert methods.offline_seconds(it, Prov(), "tri2") == pytest.approx(0.4)
    assert methods.match_seconds(it, Prov(), "baseline") == pytest.approx(1.3)


# ---------------------------------------------------------------------------------------------------- arguments
@pytest.mark.parametrize("argv, mentions", [
    (["--out", "{file}"], ("--out", "is a file")),
    (["--out", "/proc/peng-geo-test/results"], ("--out", "cannot write")),
    (["--synth-queries", "-1"], ("--synth-queries", "-1")),
    (["--limit", "0"], ("--limit",)),
    (["--synth-root", "{tmp}/absent"], ("--synth-root", "not found")),
    (["--synth-root", "{tmp}"], ("--synth-root", "manifest.json")),
    (["--data-root", "{tmp}/absent"], ("--data-root", "not found")),
    (["--matchers", "sift", "nope"], ("--matchers", "'nope'", "sift")),
    (["--solvers", "nope"], ("--solvers", "'nope'", "poselib")),
], ids=["out-file", "out-readonly", "negative-queries", "zero-limit", "missing-synth-root", "not-a-city",
        "missing-data-root", "unknown-matcher", "unknown-solver"])
def test_bad_arguments_fail_at_once_in_one_line(argv, mentions, tmp_path, capsys):
    """The CLI's failure contract: one line on stderr naming the flag, exit 2, before any work (no file made)."""
    from benchmarks.rpe_compare import main
    (tmp_path / "notes.txt").write_text("x")
    before = sorted(tmp_path.rglob("*"))
    values = {"file": tmp_path / "notes.txt", "tmp": tmp_path}
    try:
        code = main([a.format(**values) for a in argv])
    except SystemExit as exc:       # argparse's own usage errors
        code = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "Traceback" not in err[0], err
    assert all(m in err[0] for m in mentions), err[0]
    assert sorted(tmp_path.rglob("*")) == before
