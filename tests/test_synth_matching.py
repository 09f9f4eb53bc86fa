"""The synthetic imagery gives a matcher realistic work: enough correct SIFT matches between neighbouring views
(checked against the exact ground truth), and fewer when the difficulty is harder."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from peng_geo.imagery import camera_rotation
from peng_geo.synth.dataset import EXCLUDE_VEHICLES_M, build_city_for, make_plan
from peng_geo.synth.queries import appearance_params, degrade
from peng_geo.synth.realism import match_stats
from peng_geo.synth.render import render_perspective
from solvers import Camera, Pose

CAM = Camera.from_fov(90.0, 640, 480)


def _pose(xy: np.ndarray, yaw: float) -> Pose:
    return Pose.from_center(camera_rotation(yaw), np.array([xy[0], xy[1], 2.5]))


def _neighbours_10m(plan):
    """Two consecutive secondary nodes ~10 m apart on the longest edge and the road bearing there."""
    g = plan.graph
    e = max(g.edges, key=lambda e: e.length_m)
    a, b = e.secondary[1], e.secondary[2]
    return g.xy[a], g.xy[b], g.edge_direction_deg(e.index, e.offsets_m[1])


@pytest.mark.slow
def test_two_views_of_a_facade_10m_apart_give_over_100_correct_sift_matches(tiny_plan, tiny_model):
    xa, xb, road = _neighbours_10m(tiny_plan)
    assert 9.0 < np.linalg.norm(xb - xa) < 11.0
    for side in (-90.0, 70.0):                      # the facades on either side of the street
        yaw = road + side
        ra = render_perspective(tiny_model.scene_ref, CAM, xa, yaw, with_depth=True)
        rb = render_perspective(tiny_model.scene_ref, CAM, xb, yaw)
        st = match_stats(ra.image, ra.depth, CAM, _pose(xa, yaw), rb.image, CAM, _pose(xb, yaw))
        print(f"side {side:+.0f}: {st.matches} matches, {st.correct} correct ({st.ratio:.0%}), "
              f"{st.epipolar_ok} epipolar-consistent")
        assert st.epipolar_ok >= 100 and st.correct >= 100
        assert st.ratio > 0.5, "aliasing or repetition would make most matches wrong"


@pytest.mark.slow
def test_a_hard_query_has_fewer_correct_matches_than_an_easy_one_at_the_same_pose(tiny_plan, tiny_model):
    easy_plan, hard_plan = make_plan("tiny", 0, "easy"), make_plan("tiny", 0, "hard")
    easy, hard = build_city_for(easy_plan), build_city_for(hard_plan)
    g = tiny_plan.graph
    totals = {"easy": 0, "hard": 0}
    for k, e in enumerate([e for e in g.edges if len(e.secondary) >= 4][:3]):
        ref = e.secondary[1]
        along = e.offsets_m[1] + 4.0                   # 4 m past the reference, between it and the next one
        lat, lon = g.edge_point(e.index, along)
        xy = g.frame.to_xy(lat, lon)
        yaw = g.edge_direction_deg(e.index, along) + 35.0
        rr = render_perspective(tiny_model.scene_ref, CAM, g.xy[ref], yaw, with_depth=True)
        for name, model, spec in (("easy", easy, easy_plan.spec), ("hard", hard, hard_plan.spec)):
            img = render_perspective(model.scene_query, CAM, xy, yaw, exclude_vehicles_within_m=EXCLUDE_VEHICLES_M).image
            params = appearance_params(spec, np.random.default_rng(k))
            img = degrade(img, params, np.random.default_rng(100 + k))
            ok, buf = cv2.imencode(".jpg", img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, params["jpeg_quality"]])
            img = cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1]
            st = match_stats(rr.image, rr.depth, CAM, _pose(g.xy[ref], yaw), img, CAM, _pose(xy, yaw))
            totals[name] += st.correct
    print(totals)
    assert totals["hard"] < 0.6 * totals["easy"], "hard must cost a matcher clearly more than easy"
