"""Geodesy against geographiclib's published examples, and the LocalFrame against geographiclib itself."""
import math

import numpy as np
import pytest
from geographiclib.geodesic import Geodesic
from hypothesis import given, settings
from hypothesis import strategies as st

from peng_geo.errors import GeoError
from peng_geo.geo import (LocalFrame, angle_diff_deg, destination, distance_m, fast_initial_bearing_deg,
                          initial_bearing_deg)


def test_published_jfk_to_heathrow():
    # GeographicLib documentation example: JFK (40.6, -73.8) to LHR (51.6, -0.5) is 5551.759400 km, azimuth 51.198883.
    assert distance_m(40.6, -73.8, 51.6, -0.5) == pytest.approx(5551759.400, abs=1e-3)
    assert initial_bearing_deg(40.6, -73.8, 51.6, -0.5) == pytest.approx(51.198883, abs=1e-6)


def test_published_wellington_to_salamanca():
    # GeographicLib documentation example: the nearly antipodal pair is 19959679.267 m apart.
    assert distance_m(-41.32, 174.81, 40.96, -5.50) == pytest.approx(19959679.267, abs=1e-3)


def test_bearing_is_clockwise_from_north():
    lat, lon = 40.0, -74.0
    assert initial_bearing_deg(lat, lon, lat + 0.01, lon) == pytest.approx(0.0, abs=1e-9)
    assert initial_bearing_deg(lat, lon, lat, lon + 0.01) == pytest.approx(90.0, abs=0.01)
    assert initial_bearing_deg(lat, lon, lat - 0.01, lon) == pytest.approx(180.0, abs=1e-9)
    assert initial_bearing_deg(lat, lon, lat, lon - 0.01) == pytest.approx(270.0, abs=0.01)


def test_destination_round_trip():
    lat2, lon2 = destination(52.5, 13.35, 123.0, 750.0)
    assert distance_m(52.5, 13.35, lat2, lon2) == pytest.approx(750.0, abs=1e-6)
    assert initial_bearing_deg(52.5, 13.35, lat2, lon2) == pytest.approx(123.0, abs=1e-9)


@pytest.mark.parametrize("bad", [(float("nan"), 0.0), (0.0, float("inf")), (91.0, 0.0), (0.0, 181.0)])
def test_bad_coordinates_raise(bad):
    with pytest.raises(GeoError, match="latitude"):
        distance_m(*bad, 0.0, 0.0)
    with pytest.raises(GeoError):
        LocalFrame(*bad)
    with pytest.raises(GeoError):
        LocalFrame(40.0, -74.0).to_xy(np.array([bad[0], 40.0]), np.array([bad[1], -74.0]))


def _random_points(rng, origin, n, radius):
    out = []
    for _ in range(n):
        g = Geodesic.WGS84.Direct(*origin, rng.uniform(0, 360), rng.uniform(0, radius))
        out.append((g["lat2"], g["lon2"]))
    return np.array(out)


@pytest.mark.parametrize("origin", [(40.758, -73.9855), (52.5145, 13.35), (-33.87, 151.21), (64.15, -21.94)])
def test_local_frame_distances_match_geodesics_within_1cm_over_10km(origin):
    rng = np.random.default_rng(0)
    frame = LocalFrame(*origin)
    pts = _random_points(rng, origin, 60, 10_000.0)
    xy = frame.to_xy(pts[:, 0], pts[:, 1])
    # Distances from the origin and between random pairs, all within a 10 km radius.
    for (lat, lon), p in zip(pts, xy):
        assert np.hypot(*p) == pytest.approx(distance_m(*origin, lat, lon), abs=0.01)
    for i in range(0, 60, 2):
        d_frame = np.linalg.norm(xy[i] - xy[i + 1])
        d_geo = distance_m(pts[i, 0], pts[i, 1], pts[i + 1, 0], pts[i + 1, 1])
        assert abs(d_frame - d_geo) < 0.01


def test_local_frame_axes_point_east_and_north():
    frame = LocalFrame(40.0, -74.0)
    north = frame.to_xy(*destination(40.0, -74.0, 0.0, 100.0))
    east = frame.to_xy(*destination(40.0, -74.0, 90.0, 100.0))
    np.testing.assert_allclose(north, [0.0, 100.0], atol=1e-3)
    np.testing.assert_allclose(east, [100.0, 0.0], atol=1e-3)


@settings(max_examples=60, deadline=None)
@given(lat0=st.floats(-80, 80), lon0=st.floats(-179, 179), x=st.floats(-10_000, 10_000),
       y=st.floats(-10_000, 10_000))
def test_local_frame_round_trip(lat0, lon0, x, y):
    frame = LocalFrame(lat0, lon0)
    lat, lon = frame.to_latlon(np.array([x, y]))
    np.testing.assert_allclose(frame.to_xy(lat, lon), [x, y], atol=1e-6)


def test_local_frame_vectorised_shapes():
    frame = LocalFrame(40.0, -74.0)
    xy = np.array([[0.0, 0.0], [10.0, -5.0], [-300.0, 2500.0]])
    lat, lon = frame.to_latlon(xy)
    assert lat.shape == (3,) and lon.shape == (3,)
    assert frame.to_xy(lat, lon).shape == (3, 2)
    with pytest.raises(GeoError, match="NaN"):
        frame.to_latlon(np.array([[np.nan, 0.0]]))


def test_fast_bearing_matches_geodesic_at_street_scale():
    rng = np.random.default_rng(1)
    origin = (40.75, -73.98)
    pts = _random_points(rng, origin, 200, 1000.0)
    fast = fast_initial_bearing_deg(np.full(200, origin[0]), np.full(200, origin[1]), pts[:, 0], pts[:, 1])
    exact = np.array([initial_bearing_deg(*origin, la, lo) for la, lo in pts])
    near = np.array([distance_m(*origin, la, lo) > 1.0 for la, lo in pts])
    assert np.max(angle_diff_deg(fast[near], exact[near])) < 0.01


def test_angle_diff_wraps():
    assert angle_diff_deg(359.0, 1.0) == pytest.approx(2.0)
    assert angle_diff_deg(-170.0, 170.0) == pytest.approx(20.0)
    assert math.isclose(float(angle_diff_deg(90.0, 270.0)), 180.0)


def test_centred_on_a_city_straddling_the_antimeridian_stays_on_that_city():
    # Two points 2 km apart either side of 180 degrees (Fiji): the bbox centre of the raw longitudes would be 0.
    lat, lon = np.array([-17.0, -17.0]), np.array([179.99, -179.99])
    frame = LocalFrame.centred_on(lat, lon)
    assert angle_diff_deg(frame.lon0, 180.0) < 1e-9
    xy = frame.to_xy(lat, lon)
    assert np.abs(xy).max() < 1500.0
    assert np.linalg.norm(xy[0] - xy[1]) == pytest.approx(distance_m(-17.0, 179.99, -17.0, -179.99), abs=0.01)
    back_lat, back_lon = frame.to_latlon(xy)
    np.testing.assert_allclose(back_lat, lat, atol=1e-9)
    np.testing.assert_allclose(angle_diff_deg(back_lon, lon), 0.0, atol=1e-9)
