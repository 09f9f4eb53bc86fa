"""The tracker's metric half (peng_geo.sequential.dead_reckoning) against closed-form motion and Monte-Carlo noise, and
the particle filter past a dead end of the graph."""
from __future__ import annotations

import math

import numpy as np
import pytest

from peng_geo.sequential.dead_reckoning import DeadReckoning


def test_exact_odometry_on_a_circle_lands_on_the_circle():
    """A car on a circle of radius 20 m (clockwise, heading tangent), 1 m steps turning by 1 m / 20 m rad: the chord
    model puts every step exactly on the circle (a chord of the arc, along the mean of the two headings)."""
    r, step = 20.0, 1.0
    dr = DeadReckoning()
    dr.reset(np.array([0.0, 0.0]), np.eye(2) * 1e-6, 0.0, 0.01)   # at (0, 0) heading north; centre at (20, 0)
    turn = math.degrees(step / r)
    for k in range(1, 40):
        chord = 2 * r * math.sin(step / (2 * r))
        dr.predict(chord, turn, 0.0, 0.0)
        a = k * step / r                                          # angle travelled about the centre
        truth = np.array([r - r * math.cos(a), r * math.sin(a)])
        np.testing.assert_allclose(dr.xy, truth, atol=1e-9)
        assert dr.yaw_deg == pytest.approx(math.degrees(a) % 360.0, abs=1e-9)


def test_a_rear_camera_moves_against_its_yaw():
    dr = DeadReckoning()
    dr.reset(np.zeros(2), np.eye(2) * 1e-6, 90.0, 0.1)            # the camera faces east ...
    dr.predict(5.0, 0.0, 0.0, 0.0, mount_deg=180.0)               # ... on a car driving west
    np.testing.assert_allclose(dr.xy, [-5.0, 0.0], atol=1e-12)


def test_monte_carlo_coverage_of_the_prediction():
    """500 simulated drives of 20 frames (4 m, 2 deg turns), odometry noise as stated (distance sigma 0.06 m, yaw
    0.3 deg) plus a direction-of-travel noise of 2 deg: the truth lies inside the predicted 2-sigma region (95.45 %)
    for 93-98 % of the drives at the last frame."""
    rng = np.random.default_rng(0)
    inside = 0
    for _ in range(500):
        dr = DeadReckoning()
        dr.reset(np.zeros(2), np.eye(2) * 0.01, 30.0, 0.2)
        x, y = rng.normal(0, 0.1, 2)
        yaw = 30.0 + rng.normal(0, 0.2)
        for _ in range(20):
            dist, turn = 4.0, 2.0
            slip = rng.normal(0, 2.0)                             # the car's direction off the camera's yaw
            mid = math.radians(yaw + 0.5 * turn + slip)
            x, y = x + dist * math.sin(mid), y + dist * math.cos(mid)
            yaw += turn
            dr.predict(dist + rng.normal(0, 0.06), turn + rng.normal(0, 0.3), 0.06, 0.3, mount_sigma_deg=2.0)
        e = np.array([x, y]) - dr.xy
        inside += float(e @ np.linalg.solve(dr.cov_xy, e)) <= 2.486 ** 2
    assert 0.93 <= inside / 500 <= 0.98, inside / 500


def test_a_fix_pulls_the_estimate_by_the_ratio_of_the_covariances():
    """Prediction at (0, 0) with variance 4 per axis, a fix at (3, 0) with variance 1: the Kalman mean is 4/5 of the
    way, the variance 4 x 1 / 5; a fix's yaw with a tiny sigma (floored at 0.05 deg) sets the yaw."""
    dr = DeadReckoning()
    dr.reset(np.zeros(2), np.eye(2) * 4.0, 10.0, 5.0)
    assert dr.mahalanobis2(np.array([3.0, 0.0]), np.eye(2)) == pytest.approx(9.0 / 5.0)
    dr.update(np.array([3.0, 0.0]), np.eye(2), 20.0, 0.01)
    np.testing.assert_allclose(dr.xy, [2.4, 0.0], atol=1e-9)
    np.testing.assert_allclose(dr.cov_xy, np.eye(2) * 0.8, atol=1e-9)
    assert dr.yaw_deg == pytest.approx(20.0, abs=2e-3) and dr.yaw_sigma_deg == pytest.approx(0.05, abs=1e-3)


def test_a_compass_across_north_pulls_the_yaw_the_short_way():
    dr = DeadReckoning()
    dr.reset(np.zeros(2), np.eye(2), 355.0, 2.0)
    dr.update_yaw(5.0, 2.0)                                       # 10 deg clockwise across north, equal weights
    assert dr.yaw_deg == pytest.approx(0.0, abs=1e-9) or dr.yaw_deg == pytest.approx(360.0, abs=1e-9)


def test_particles_drive_on_past_a_dead_end():
    """A single straight edge 50 m long (a graph that ends where its references end): particles 45 m along it that
    drive 12 m on are 7 m past its end, straight on, not turned back."""
    from peng_geo.geo import LocalFrame
    from peng_geo.graph.model import CityGraph
    from peng_geo.sequential.filter import GraphParticleFilter, TrackerOptions
    frame = LocalFrame(52.5, 13.4)
    xy = np.array([[0.0, 0.0], [0.0, 25.0], [0.0, 50.0]])        # due north
    lat, lon = frame.to_latlon(xy)
    g = CityGraph.from_chains(node_ids=["a", "m", "b"], lat=np.asarray(lat), lon=np.asarray(lon),
                              chains=[[0, 1, 2]], yaw_deg=np.zeros(3), frame=frame)
    f = GraphParticleFilter(g, TrackerOptions(particles=200, lateral_sigma_m=0.5, lateral_walk_m=0.0))
    f.initialise(np.array([0.0, 45.0]), np.eye(2) * 1e-4, 0.0, 1.0)
    f.predict(12.0, 0.0, distance_sigma_m=0.01, yaw_sigma_deg=0.1, compass_deg=0.0, compass_sigma_deg=2.0)
    est = f.estimate()
    assert est.xy[1] == pytest.approx(57.0, abs=0.2) and abs(est.xy[0]) < 0.5


def _scaled_drive(rng, dr, scale_error: float, frames: int, fix_every: int, fix_sigma: float, white: float,
                  scale_sigma: float | None):
    """A straight drive north, 3.6 m steps, whose odometry reports (1 + scale_error) x the true step + N(0, white);
    every ``fix_every`` frames a fix (truth + N(0, fix_sigma^2 I)). Returns the true position at the last frame."""
    y = 0.0
    dr.reset(np.zeros(2), np.eye(2) * fix_sigma ** 2, 0.0, 0.1)
    for k in range(1, frames + 1):
        step = 3.6
        y += step
        reported = step * (1.0 + scale_error) + rng.normal(0.0, white)
        stated = white if scale_sigma is None else white + scale_sigma * reported
        white_part = stated - (0.0 if scale_sigma is None else scale_sigma * reported)
        dr.predict(reported, 0.0, white_part, 0.0, scale_sigma=scale_sigma)
        if k % fix_every == 0 and k < frames:
            dr.update(np.array([0.0, y]) + rng.normal(0.0, fix_sigma, 2), np.eye(2) * fix_sigma ** 2)
    return np.array([0.0, y])


def test_the_odometry_scale_is_estimated_from_the_fixes():
    """A drive whose odometry is 3 % long (prior sigma 1 %: a three-sigma wheel), 5 cm fixes every 4 frames over
    180 m: the scale is recovered within 0.2 % (its stated sigma agrees), and 3 frames after the last fix the
    prediction is within 10 cm where a 3 % scale taken as 1 would be 32 cm off."""
    rng = np.random.default_rng(3)
    dr = DeadReckoning()
    truth = _scaled_drive(rng, dr, 0.03, 52, 4, 0.05, 0.02, 0.01)
    assert 1.0 / dr.scale - 1.0 == pytest.approx(0.03, abs=0.002)
    assert dr.scale_sigma < 0.002 and abs(1.0 / dr.scale - 1.03) < 3 * dr.scale_sigma
    assert np.linalg.norm(dr.xy - truth) < 0.10


def test_without_a_scale_part_the_filter_keeps_the_scale_at_one():
    dr = DeadReckoning()
    _scaled_drive(np.random.default_rng(0), dr, 0.0, 20, 4, 0.05, 0.05, None)
    assert dr.scale == 1.0 and dr.scale_sigma == 0.0


def test_monte_carlo_coverage_with_a_scale_error_per_drive():
    """300 drives, each with its own scale error drawn from the stated 1 % prior, 2 cm white noise, 5 cm fixes every
    4 frames: the truth is inside the predicted 2-sigma region (95.45 %) at the last frame (3 frames after a fix) for
    92-99 % of them; the same drives with the scale taken as per-frame noise (the sigma stated linearly, no scale
    state) are no tighter: the estimated scale's prediction is both honest and sharper."""
    rng = np.random.default_rng(1)
    inside, sharper = 0, 0
    for _ in range(300):
        err = rng.normal(0.0, 0.01)
        seed = int(rng.integers(1 << 30))
        dr = DeadReckoning()
        truth = _scaled_drive(np.random.default_rng(seed), dr, err, 40, 4, 0.05, 0.02, 0.01)
        e = truth - dr.xy
        inside += float(e @ np.linalg.solve(dr.cov_xy, e)) <= 2.486 ** 2
        plain = DeadReckoning()
        rng_plain = np.random.default_rng(seed)
        y = 0.0
        plain.reset(np.zeros(2), np.eye(2) * 0.05 ** 2, 0.0, 0.1)
        for k in range(1, 41):
            y += 3.6
            reported = 3.6 * (1.0 + err) + rng_plain.normal(0.0, 0.02)
            plain.predict(reported, 0.0, 0.02 + 0.01 * reported, 0.0)
            if k % 4 == 0 and k < 40:
                plain.update(np.array([0.0, y]) + rng_plain.normal(0.0, 0.05, 2), np.eye(2) * 0.05 ** 2)
        sharper += np.trace(dr.cov_xy) < np.trace(plain.cov_xy)
    assert 0.92 <= inside / 300 <= 0.99, inside / 300
    assert sharper == 300


def test_a_reset_keeps_the_vehicles_scale():
    dr = DeadReckoning()
    _scaled_drive(np.random.default_rng(5), dr, 0.02, 40, 4, 0.05, 0.02, 0.01)
    k, sk = dr.scale, dr.scale_sigma
    dr.reset(np.array([10.0, 5.0]), np.eye(2) * 0.01, 90.0, 1.0)
    assert dr.scale == k and dr.scale_sigma == sk
    np.testing.assert_allclose(dr.P[3:, :3], 0.0)


def test_a_camera_mounted_off_the_cars_axis_is_estimated_from_the_fixes():
    """A car driving due north whose camera points 1.5 deg right of its travel (the camera's yaw, which the fixes
    give, is 1.5 deg; the car moves along 0 deg), 5 cm fixes every 4 frames: with the offset estimated (prior 2 deg)
    it is recovered within 0.3 deg and the prediction 3 frames after the last fix is within 8 cm; taken as white
    noise of the same 2 deg it would be 28 cm off sideways (3 steps of 3.6 m at 1.5 deg)."""
    rng = np.random.default_rng(4)
    dr = DeadReckoning()
    dr.reset(np.zeros(2), np.eye(2) * 0.05 ** 2, 1.5, 0.1)
    y = 0.0
    for k in range(1, 41):
        y += 3.6
        dr.predict(3.6 + rng.normal(0, 0.02), 0.0, 0.02, 0.05, mount_sigma_deg=0.2, mount_offset_sigma_deg=2.0)
        if k % 4 == 0 and k < 40:
            dr.update(np.array([0.0, y]) + rng.normal(0.0, 0.05, 2), np.eye(2) * 0.05 ** 2, 1.5, 0.1)
    assert dr.mount_offset_deg == pytest.approx(1.5, abs=0.3) and dr.mount_offset_sigma_deg < 0.3
    assert np.linalg.norm(dr.xy - [0.0, y]) < 0.08
