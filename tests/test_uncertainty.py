"""The covariance of a fix (peng_geo.localise.uncertainty) against independent truth: Monte-Carlo PnP on exact
synthetic geometry, hand-computed reference terms, the calibration summary on known distances, the edge files'
round trip, and the tiny city's fixes end to end."""
from __future__ import annotations

import math

import numpy as np
import pytest

from peng_geo.evaluate import calibration, record, synth_queries
from peng_geo.localise.uncertainty import (SIGMA_LEVELS, ellipse_axes, fix_uncertainty, mahalanobis_distance,
                                           mahalanobis_radius, pose_covariance, reference_covariance)
from solvers import Camera, Pose, camera_rotation, estimate_absolute_pose


def _scene(rng: np.random.Generator, n: int = 150):
    """A level camera at (3, -2, 2.5) facing north-east, and n points 6-40 m in front of it."""
    camera = Camera.from_fov(90.0, 640, 480)
    pose = Pose.from_center(camera_rotation(40.0, 2.0, -1.0), np.array([3.0, -2.0, 2.5]))
    depth = rng.uniform(6.0, 40.0, n)
    pix = np.stack([rng.uniform(20, 620, n), rng.uniform(20, 460, n)], axis=1)
    rays = np.stack([(pix[:, 0] - camera.cx) / camera.fx, (pix[:, 1] - camera.cy) / camera.fy, np.ones(n)], axis=1)
    points = (rays * depth[:, None]) @ pose.R + pose.center     # camera -> world: R^T x + C
    return camera, pose, pix, points


def test_the_radius_of_each_sigma_level_is_the_chi_square_quantile():
    """A 2-D Gaussian's region holding p has Mahalanobis radius sqrt(-2 ln(1 - p)): 95.45 % -> 2.486."""
    assert mahalanobis_radius(SIGMA_LEVELS[2]) == pytest.approx(2.4860, abs=1e-3)
    assert mahalanobis_radius(SIGMA_LEVELS[1]) == pytest.approx(1.5152, abs=1e-3)
    rng = np.random.default_rng(3)
    d = np.linalg.norm(rng.standard_normal((200_000, 2)), axis=1)
    for p in SIGMA_LEVELS.values():
        assert np.mean(d <= mahalanobis_radius(p)) == pytest.approx(p, abs=0.003)


def test_ellipse_axes_of_an_east_west_covariance():
    major, minor, bearing = ellipse_axes(np.diag([4.0, 1.0]), SIGMA_LEVELS[2])
    assert major == pytest.approx(2.0 * 2.486, abs=1e-2) and minor == pytest.approx(2.486, abs=1e-2)
    assert bearing == pytest.approx(90.0, abs=1e-6)                # the major axis points east
    assert mahalanobis_distance([2.0, 0.0], np.diag([4.0, 1.0])) == pytest.approx(1.0)
    assert mahalanobis_distance([1.0, 0.0], np.zeros((2, 2))) == math.inf


def test_pose_covariance_matches_monte_carlo_pnp():
    """Pixels with 1 px Gaussian noise, PnP solved 300 times: the predicted centre covariance is the empirical one
    within 25 %, and ~95 % of the solutions fall in the predicted 2-sigma region."""
    rng = np.random.default_rng(0)
    camera, truth, pix, points = _scene(rng)
    centres, predicted, dist = [], [], []
    for k in range(300):
        noisy = pix + rng.normal(0.0, 1.0, pix.shape)
        res = estimate_absolute_pose(noisy, points, camera, method="opencv-sqpnp", max_error_px=6.0, seed=k)
        assert res.success
        cov, yaw_var, sigma_px = pose_covariance(res.pose, noisy[res.inliers], points[res.inliers], camera)
        assert 0.8 < sigma_px < 1.2                               # the scatter it measured is the noise put in
        centres.append(res.pose.center[:2])
        predicted.append(cov)
        dist.append(mahalanobis_distance(res.pose.center[:2] - truth.center[:2], cov))
    empirical = np.cov(np.array(centres).T)
    mean_pred = np.mean(predicted, axis=0)
    assert np.trace(mean_pred) == pytest.approx(np.trace(empirical), rel=0.25)
    assert np.mean(np.array(dist) <= mahalanobis_radius(SIGMA_LEVELS[2])) == pytest.approx(0.9545, abs=0.04)


def test_pose_covariance_refuses_points_behind_the_camera():
    rng = np.random.default_rng(1)
    camera, truth, pix, points = _scene(rng, 20)
    behind = truth.center + 2.0 * (truth.center - points)
    cov, yaw_var, _ = pose_covariance(truth, pix, behind, camera)
    assert np.all(np.isinf(cov)) and math.isinf(yaw_var)


def test_reference_covariance_is_the_mean_plus_the_yaw_lever():
    """Two references with covariances diag(1, 4, 0) and diag(3, 0, 0) deg^2 -> mean diag(2, 2); a yaw sigma of
    1 deg at 10 m east of the references' centre adds (10 m x 1 deg in radians)^2 to the north variance."""
    a, b = np.diag([1.0, 4.0, 0.0]), np.diag([3.0, 0.0, 0.0])
    cov, yaw_var = reference_covariance([a, b], np.array([[0.0, -1.0], [0.0, 1.0]]), np.array([10.0, 0.0]))
    np.testing.assert_allclose(cov, np.diag([2.0, 2.0]), atol=1e-12)
    assert yaw_var == 0.0
    c = np.diag([0.0, 0.0, 1.0])
    cov, yaw_var = reference_covariance([c, c], np.array([[0.0, -1.0], [0.0, 1.0]]), np.array([10.0, 0.0]))
    assert cov[1, 1] == pytest.approx((10.0 * math.radians(1.0)) ** 2) and cov[0, 0] == pytest.approx(0.0)
    assert yaw_var == pytest.approx(1.0)


def test_a_fix_adds_both_parts():
    rng = np.random.default_rng(2)
    camera, truth, pix, points = _scene(rng)
    noisy = pix + rng.normal(0, 0.5, pix.shape)
    ref = np.diag([0.25, 0.25, 0.0])
    u = fix_uncertainty(truth, noisy, points, camera, [ref, ref], truth.center[None, :2])
    np.testing.assert_allclose(u.covariance_en, u.pose_covariance_en + np.diag([0.25, 0.25]), atol=1e-12)
    assert np.all(np.linalg.eigvalsh(u.pose_covariance_en) > 0) and u.yaw_sigma_deg > 0


def test_calibration_counts_truths_inside_each_region():
    recs = [{"mahalanobis": d, "covariance_en": [[1.0, 0.0], [0.0, 1.0]]} for d in (0.5, 1.4, 1.6, 2.4, 3.0, 9.0)]
    recs.append({"mahalanobis": None, "covariance_en": None})                 # a failure: not counted
    cal = calibration(recs)
    assert cal["n"] == 6
    assert cal["within_1sigma_pct"] == pytest.approx(100 * 2 / 6)        # radius 1.515
    assert cal["within_2sigma_pct"] == pytest.approx(100 * 4 / 6)        # radius 2.486
    assert cal["within_3sigma_pct"] == pytest.approx(100 * 5 / 6)        # radius 3.439
    assert cal["median_sigma_m"] == pytest.approx(1.0)


def test_edge_files_keep_each_nodes_covariance(tmp_path):
    from peng_geo.references.edge_prior import EdgePrior, read_edge_prior, write_edge_prior
    cov = {3: np.diag([0.5, 0.7, 1.9]), 8: np.array([[1.0, 0.2, 0.1], [0.2, 2.0, 0.0], [0.1, 0.0, 0.3]])}
    prior = EdgePrior(4, {"forward": [], "backward": []}, {}, {"forward": [], "backward": []},
                      {"forward": None, "backward": None}, {}, {}, cov)
    write_edge_prior(tmp_path / "e4.h5", prior)
    back = read_edge_prior(tmp_path / "e4.h5", 4)
    assert sorted(back.node_covariance) == [3, 8]
    for n in cov:
        np.testing.assert_allclose(back.node_covariance[n], cov[n])


@pytest.mark.slow
def test_tiny_city_fixes_carry_a_covariance_that_holds_their_errors(tiny_store):
    """Every fix of the tiny realistic city has a positive-definite covariance; the store's nodes have the per-edge
    adjustment's marginal covariances (below the metadata's 1.5 m where pairs tie them together); and the truths
    lie inside the fixes' 3-sigma regions for at least 80 % of the fixes (12 queries: a loose bound; the demo's
    calibration figures are in the README)."""
    from peng_geo.localise.config import PipelineConfig
    from peng_geo.pipeline import PEnG
    from peng_geo.references.store import ReferenceStore
    from peng_geo.synth import load_synth_city
    city_dir, store_dir, _ = tiny_store
    store = ReferenceStore.open(city_dir, store_dir)
    sigmas = [math.sqrt(c[0, 0]) for e in range(len(store.graph.edges)) if store.edge_prior(e) is not None
              for c in store.edge_prior(e).node_covariance.values()]
    assert sigmas and max(sigmas) <= 1.5 + 1e-6 and min(sigmas) < 1.5
    city = load_synth_city(city_dir)
    peng = PEnG(store, PipelineConfig(retrieval="oracle"))
    recs = [record(peng.localise_query(q), q) for q in synth_queries(city)]
    fixed = [r for r in recs if r["success"]]
    assert len(fixed) >= 0.9 * len(recs)
    for r in fixed:
        assert np.all(np.linalg.eigvalsh(np.array(r["covariance_en"])) > 0) and r["yaw_sigma_deg"] > 0
    assert calibration(recs)["within_3sigma_pct"] >= 80.0
