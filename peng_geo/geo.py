"""Geodesy on the WGS84 ellipsoid and a local east-north-up frame in metres.

Bearings are degrees clockwise from north in [0, 360). The local frame has x east, y north (z up), metres.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from geographiclib.geodesic import Geodesic

from peng_geo.errors import GeoError
from solvers.geometry import angle_diff_deg, wrap_deg  # noqa: F401  (the kernel's; re-exported here)

_WGS84 = Geodesic.WGS84
_A = _WGS84.a                  # semi-major axis, m
_F = _WGS84.f                  # flattening
_B = _A * (1.0 - _F)           # semi-minor axis, m
_E2 = _F * (2.0 - _F)          # first eccentricity squared


def validate_latlon(lat: np.ndarray | float, lon: np.ndarray | float, what: str = "coordinates") -> None:
    """Raise ``GeoError`` naming the first bad entry if any latitude/longitude is NaN, infinite or out of range."""
    lat_a, lon_a = np.atleast_1d(np.asarray(lat, dtype=float)), np.atleast_1d(np.asarray(lon, dtype=float))
    bad = ~np.isfinite(lat_a) | ~np.isfinite(lon_a) | (np.abs(lat_a) > 90.0) | (np.abs(lon_a) > 180.0)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise GeoError(f"{what}: entry {i} has lat={lat_a[i]}, lon={lon_a[i]}; latitude must be a finite number in "
                       f"[-90, 90] and longitude in [-180, 180] ({int(bad.sum())} bad entries in all)")


def distance_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """WGS84 geodesic distance in metres (geographiclib, accurate to nanometres)."""
    validate_latlon([lat1, lat2], [lon1, lon2])
    return float(_WGS84.Inverse(lat1, lon1, lat2, lon2, Geodesic.DISTANCE)["s12"])


def initial_bearing_deg(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Initial WGS84 geodesic azimuth from point 1 towards point 2, degrees clockwise from north in [0, 360)."""
    validate_latlon([lat1, lat2], [lon1, lon2])
    return float(_WGS84.Inverse(lat1, lon1, lat2, lon2, Geodesic.AZIMUTH)["azi1"]) % 360.0


def destination(lat: float, lon: float, bearing_deg: float, distance: float) -> tuple[float, float]:
    """The point reached from (lat, lon) along the geodesic with initial bearing ``bearing_deg`` after ``distance`` m."""
    validate_latlon(lat, lon)
    g = _WGS84.Direct(lat, lon, bearing_deg, distance)
    return float(g["lat2"]), float(g["lon2"])


def xy_bearing_deg(delta: np.ndarray) -> float:
    """Bearing (degrees clockwise from north, [0, 360)) of a local-frame step ``delta`` (2,) = (east, north) metres."""
    d = np.asarray(delta, float)
    return float(np.degrees(np.arctan2(d[0], d[1])) % 360.0)


def horizontal_similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(scale, R (2, 2), shift (2,)) minimising |scale R src + shift - dst|^2 over (N, 2) points (Umeyama's
    method in the plane: a turn, no reflection)."""
    src, dst = np.asarray(src, float).reshape(-1, 2), np.asarray(dst, float).reshape(-1, 2)
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    dot, cross = float(np.sum(a * b)), float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    angle = math.atan2(cross, dot)
    R = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    scale = math.hypot(cross, dot) / max(float(np.sum(a * a)), 1e-12)
    return scale, R, md - scale * ms @ R.T


def _ecef(lat: np.ndarray, lon: np.ndarray, h: np.ndarray | float = 0.0) -> np.ndarray:
    """Geodetic -> earth-centred earth-fixed coordinates (..., 3), metres."""
    phi, lam = np.radians(lat), np.radians(lon)
    n = _A / np.sqrt(1.0 - _E2 * np.sin(phi) ** 2)
    return np.stack([(n + h) * np.cos(phi) * np.cos(lam), (n + h) * np.cos(phi) * np.sin(lam),
                     (n * (1.0 - _E2) + h) * np.sin(phi)], axis=-1)


def _enu_basis(lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    """East, north, up unit vectors in ECEF at each point, (..., 3, 3) with rows e, n, u."""
    phi, lam = np.radians(lat), np.radians(lon)
    sp, cp, sl, cl = np.sin(phi), np.cos(phi), np.sin(lam), np.cos(lam)
    e = np.stack([-sl, cl, np.zeros_like(sl)], axis=-1)
    n = np.stack([-sp * cl, -sp * sl, cp], axis=-1)
    u = np.stack([cp * cl, cp * sl, sp], axis=-1)
    return np.stack([e, n, u], axis=-2)


def fast_initial_bearing_deg(lat1: np.ndarray, lon1: np.ndarray, lat2: np.ndarray, lon2: np.ndarray) -> np.ndarray:
    """Vectorised bearing from points 1 to points 2 for *short* steps (street scale, < a few km).

    The chord between the two ellipsoid points, expressed in point 1's east-north-up frame: its horizontal direction
    equals the geodesic azimuth to ~1e-4 degree at 100 m and ~1e-3 degree at 1 km (tests compare to geographiclib).
    Use ``initial_bearing_deg`` for long lines.
    """
    lat1, lon1, lat2, lon2 = (np.asarray(a, dtype=float) for a in (lat1, lon1, lat2, lon2))
    d = _ecef(lat2, lon2) - _ecef(lat1, lon1)
    basis = _enu_basis(lat1, lon1)
    east, north = np.einsum("...j,...j->...", d, basis[..., 0, :]), np.einsum("...j,...j->...", d, basis[..., 1, :])
    return np.degrees(np.arctan2(east, north)) % 360.0


@dataclass(frozen=True)
class LocalFrame:
    """A tangent-plane east-north frame about an origin: lat/lon <-> x (east), y (north), metres.

    Forward: the ellipsoid point (height 0) in the origin's east-north-up frame, keeping east and north. Inverse: the
    ellipsoid point whose projection that is, found in closed form (a quadratic along the origin's up axis). Distances
    between points within 10 km of the origin agree with geographiclib's geodesic distances to < 1 cm (the tangent
    plane shrinks a 10 km radius by ~4 mm); see tests/test_geo.py.
    """

    lat0: float
    lon0: float

    def __post_init__(self) -> None:
        validate_latlon(self.lat0, self.lon0, "LocalFrame origin")
        object.__setattr__(self, "lat0", float(self.lat0))
        object.__setattr__(self, "lon0", float(self.lon0))

    @classmethod
    def centred_on(cls, lat: np.ndarray, lon: np.ndarray) -> "LocalFrame":
        """A frame whose origin is the centre of the bounding box of the given points.

        Longitudes are taken relative to the first point (wrapped to [-180, 180)), so a city that straddles the
        antimeridian (Fiji, Chukotka) is centred on itself rather than on the far side of the globe.
        """
        lat, lon = np.asarray(lat, dtype=float), np.asarray(lon, dtype=float)
        if lat.size == 0:
            raise GeoError("cannot centre a LocalFrame on zero points")
        validate_latlon(lat, lon)
        ref = float(lon.reshape(-1)[0])
        rel = wrap_deg(lon - ref)
        lon0 = float(wrap_deg(ref + 0.5 * (rel.min() + rel.max())))
        return cls(0.5 * (lat.min() + lat.max()), lon0)

    @property
    def _origin(self) -> np.ndarray:
        return _ecef(np.array(self.lat0), np.array(self.lon0))

    @property
    def _basis(self) -> np.ndarray:
        return _enu_basis(np.array(self.lat0), np.array(self.lon0))

    def to_xy(self, lat: np.ndarray | float, lon: np.ndarray | float) -> np.ndarray:
        """lat, lon (N,) in degrees -> xy (N, 2) in metres (a scalar pair gives (2,))."""
        scalar = np.ndim(lat) == 0 and np.ndim(lon) == 0
        lat_a, lon_a = np.atleast_1d(np.asarray(lat, dtype=float)), np.atleast_1d(np.asarray(lon, dtype=float))
        if lat_a.shape != lon_a.shape:
            raise GeoError(f"lat and lon must have the same shape, got {lat_a.shape} and {lon_a.shape}")
        validate_latlon(lat_a, lon_a)
        d = _ecef(lat_a, lon_a) - self._origin
        xy = d @ self._basis[:2].T
        return xy[0] if scalar else xy

    def to_latlon(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """xy (N, 2) or (2,) metres -> (lat, lon) degrees, arrays (N,) or floats."""
        xy_a = np.asarray(xy, dtype=float)
        scalar = xy_a.ndim == 1
        xy_a = np.atleast_2d(xy_a)
        if xy_a.shape[-1] != 2:
            raise GeoError(f"xy must have shape (N, 2), got {np.shape(xy)}")
        if not np.all(np.isfinite(xy_a)):
            raise GeoError("xy contains NaN or infinite values")
        e, n, u = self._basis
        p = self._origin + xy_a[:, :1] * e + xy_a[:, 1:2] * n
        # Solve |(p + s u)| on the ellipsoid: (X^2 + Y^2)/a^2 + Z^2/b^2 = 1, a quadratic in s; take the root near 0.
        w = np.array([1.0 / _A**2, 1.0 / _A**2, 1.0 / _B**2])
        qa = np.sum(w * u * u)
        qb = 2.0 * np.sum(w * p * u, axis=1)
        qc = np.sum(w * p * p, axis=1) - 1.0
        disc = qb * qb - 4.0 * qa * qc
        if np.any(disc < 0):
            raise GeoError("xy lies too far from the LocalFrame origin to map back onto the ellipsoid")
        s = 2.0 * qc / (-qb - np.sqrt(disc))   # the numerically stable form of the small root
        X = p + s[:, None] * u
        lon = np.degrees(np.arctan2(X[:, 1], X[:, 0]))
        # Geodetic latitude from ECEF for a point on the ellipsoid surface (h = 0): exact closed form.
        r = np.hypot(X[:, 0], X[:, 1])
        lat = np.degrees(np.arctan2(X[:, 2], r * (1.0 - _E2)))
        return (float(lat[0]), float(lon[0])) if scalar else (lat, lon)

    def to_dict(self) -> dict:
        return {"lat0": self.lat0, "lon0": self.lon0}
