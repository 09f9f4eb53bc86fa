"""Absolute evidence per node: the street image's ground plane registered to the node's satellite tile.

The street image (an equirectangular panorama, W == 2 H, or a perspective photo: the node's posed camera, its
intrinsics, pitch, roll and height from the reference's metadata (:class:`PhotoGeometry`), where it has none a pinhole
of horizontal FOV ``photo_hfov_deg`` pitched by ``photo_pitch_deg``, facing the node's yaw) is projected onto the
ground plane (z = 0, the camera ``camera_height_m`` above it) as a north-up image with the tile's pixel size, centred on the camera (a photo
covers only the part of the ground in its view; the rest is masked out, its border's gradients too); both images
become gradient magnitudes, are windowed (an annulus of ``min_radius_m``-``max_radius_m`` around the camera for the
ground, a Hann window for both) and phase-correlated.
The correlation peak is the camera's offset from the tile centre. The search runs over the peak position (the whole
tile, restricted to ``max_shift_m``) and over a small range of yaw corrections (the street image re-projected for each);
the yaw is the parabolic peak of the correlation strength over the finest yaw samples around the best.

Quality (``RegistrationResult``): ``peak`` (the correlation peak height; 1 for identical images, ~0.01 for noise),
``ratio`` (peak over the highest value outside ``exclusion_m`` of it: a peak no stronger than the next candidate is
ambiguous) and a 2 x 2 position covariance from the correlation surface's shape around the peak (its second moments
above half height, scaled up as the peak gets weaker; floored at ``min_sigma_m``). The rejection rule: a result is
``accepted`` when ``peak >= min_peak`` and ``ratio >= min_ratio``, or (reason "weak", sigmas inflated) when
``peak >= weak_peak`` and ``ratio >= weak_ratio``; and only when the shift lies within ``max_shift_m``.

Pixel conventions (the tile's, see :func:`peng_geo.synth.render.render_satellite`): pixel (col j, row i) of an N x N
image at ``m`` metres per pixel shows x = cx + (j - (N - 1) / 2) m, y = cy - (i - (N - 1) / 2) m.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Any

import cv2
import numpy as np

from peng_geo.errors import RefineError
from peng_geo.geo import wrap_deg
from peng_geo.graph.camera import NodeCamera, photo_camera
from solvers import Camera


@dataclass(frozen=True)
class SatelliteOptions:
    """How a street image is registered to its satellite tile (see the module docstring). ``photo_hfov_deg`` None:
    the precompute store's ``ViewOptions.photo_fov_deg`` (``refine_city`` fills it in), else 90 deg."""

    m_per_px: float = 0.2
    min_radius_m: float = 2.0
    max_radius_m: float = 20.0
    yaw_range_deg: float = 8.0        # search stored yaw +- this (steps of 2 x yaw_step_deg, then yaw_step_deg
    yaw_step_deg: float = 1.0         # around the best; a range of 0: no yaw search)
    max_shift_m: float = 10.0
    exclusion_m: float = 1.5
    min_peak: float = 0.05
    min_ratio: float = 1.4
    weak_peak: float = 0.025          # peaks in [weak_peak, min_peak) with ratio >= weak_ratio are kept as "weak":
    weak_ratio: float = 1.15          # their sigmas are inflated by 2 max(min_peak / peak, min_ratio / ratio)
    min_sigma_m: float = 0.05
    min_sigma_yaw_deg: float = 0.1
    yaw_sigma_scale: float = 0.2      # peak-width sigma -> precision (calibrated on the tiny city, checked on demo)
    photo_hfov_deg: float | None = None   # perspective reference photos: horizontal FOV, [10, 170] deg
    photo_pitch_deg: float = 0.0          # and tilt up, [-80, 30] deg (negative: looking down at the road)
    attitude_range_deg: float = 2.0       # photos: search the metadata's pitch, then roll, then pitch again, +- this
    attitude_step_deg: float = 0.5        # in these steps (0 range: no search; see register_to_tile)

    def __post_init__(self) -> None:
        checks = {"m_per_px": self.m_per_px > 0, "max_radius_m": self.max_radius_m > self.min_radius_m >= 0,
                  "yaw_step_deg": self.yaw_step_deg > 0, "yaw_range_deg": self.yaw_range_deg >= 0,
                  "max_shift_m": self.max_shift_m > 0, "exclusion_m": self.exclusion_m > 0,
                  "min_ratio": self.min_ratio >= 1.0, "min_sigma_m": self.min_sigma_m > 0,
                  "min_sigma_yaw_deg": self.min_sigma_yaw_deg > 0, "yaw_sigma_scale": self.yaw_sigma_scale > 0,
                  "photo_hfov_deg": self.photo_hfov_deg is None or 10.0 <= self.photo_hfov_deg <= 170.0,
                  "photo_pitch_deg": -80.0 <= self.photo_pitch_deg <= 30.0,
                  "attitude_range_deg": 0.0 <= self.attitude_range_deg <= 10.0,
                  "attitude_step_deg": self.attitude_step_deg > 0}
        ranges = {"photo_hfov_deg": " (allowed: 10 to 170 degrees, or None)",
                  "photo_pitch_deg": " (allowed: -80 to 30 degrees)"}
        for name, ok in checks.items():
            value = getattr(self, name)
            if not ok or (value is not None and not math.isfinite(float(value))):
                raise RefineError(f"satellite option {name} = {value!r} is out of range"
                                  f"{ranges.get(name, ' (see SatelliteOptions docstring)')}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class RegistrationResult:
    """Where the camera stands relative to the tile centre. ``offset_m`` (2,) x east, y north (metres);
    ``cov_m2`` (2, 2); ``dyaw_deg`` the yaw correction (true - stored) and ``sigma_yaw_deg`` (NaN without a yaw
    search); ``peak``, ``ratio`` the quality; ``accepted`` the rejection rule's verdict and ``reason`` why not."""

    offset_m: np.ndarray
    cov_m2: np.ndarray
    dyaw_deg: float
    sigma_yaw_deg: float
    peak: float
    ratio: float
    accepted: bool
    reason: str

    def to_dict(self) -> dict[str, Any]:
        return {"offset_m": [float(v) for v in self.offset_m], "cov_m2": np.asarray(self.cov_m2).tolist(),
                "dyaw_deg": float(self.dyaw_deg), "sigma_yaw_deg": float(self.sigma_yaw_deg),
                "peak": float(self.peak), "ratio": float(self.ratio), "accepted": bool(self.accepted),
                "reason": self.reason}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "RegistrationResult":
        return cls(np.array(d["offset_m"], float), np.array(d["cov_m2"], float), float(d["dyaw_deg"]),
                   float(d["sigma_yaw_deg"]), float(d["peak"]), float(d["ratio"]), bool(d["accepted"]),
                   str(d["reason"]))


@dataclass(frozen=True)
class PhotoGeometry:
    """A perspective photo's camera for its ground projection: ``camera`` the intrinsics, the tilt up ``pitch_deg``
    and ``roll_deg`` (degrees, as ``imagery.camera_rotation`` takes them) and its one-sigma error
    ``attitude_sigma_deg`` when known (None: unknown, the registration searches the full ``attitude_range_deg``)."""

    camera: Camera
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    attitude_sigma_deg: float | None = None

    @classmethod
    def resolve(cls, meta: NodeCamera | None, image_size: tuple[int, int], opts: "SatelliteOptions") -> \
            "PhotoGeometry":
        """The photo's camera from its metadata (intrinsics rescaled to ``image_size`` (width, height), pitch,
        roll); what the metadata lacks from the options: a centred pinhole of ``photo_hfov_deg`` (else 90 deg),
        ``photo_pitch_deg``, a level roll."""

        pitch = meta.pitch_deg if meta is not None and meta.pitch_deg is not None else opts.photo_pitch_deg
        roll = meta.roll_deg if meta is not None and meta.roll_deg is not None else 0.0
        sigma = meta.attitude_sigma_deg if meta is not None else None
        return cls(photo_camera(meta, image_size, _photo_fov(opts)), float(pitch), float(roll), sigma)


def grid_offsets_m(size_px: int, m_per_px: float) -> tuple[np.ndarray, np.ndarray]:
    """East and north offsets (size, size) of every pixel centre of a north-up grid from its centre, metres."""
    c = (size_px - 1) / 2.0
    j, i = np.meshgrid(np.arange(size_px, dtype=float), np.arange(size_px, dtype=float))
    return (j - c) * m_per_px, -(i - c) * m_per_px


def is_panorama(image: np.ndarray) -> bool:
    """An equirectangular panorama (W == 2 H) rather than a perspective photo."""
    return image.shape[1] == 2 * image.shape[0]


def ground_projection(street_gray: np.ndarray, yaw_deg: float, camera_height_m: float, size_px: int,
                      m_per_px: float, photo: PhotoGeometry | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The street image (H, W) float32 projected onto the ground plane: a north-up (size, size) float32 image
    centred on the camera at ``m_per_px``, and where it shows the ground (size, size) bool. A panorama (W == 2 H):
    its centre column faces ``yaw_deg``, it sees every ground point. A perspective photo: ``photo``'s pinhole
    (rescaled to the image when its size differs) looking along ``yaw_deg`` with its pitch and roll; it sees the
    ground points in its view."""
    dx, dy = grid_offsets_m(size_px, m_per_px)
    if is_panorama(street_gray):
        h, w = street_gray.shape[:2]
        r = np.maximum(np.hypot(dx, dy), 1e-3)
        bearing = np.degrees(np.arctan2(dx, dy))
        elevation = -np.degrees(np.arctan2(camera_height_m, r))
        rel = wrap_deg(bearing - yaw_deg)
        u = ((rel / 360.0 + 0.5) * w - 0.5).astype(np.float32)
        v = ((90.0 - elevation) / 180.0 * h - 0.5).astype(np.float32)
        image = cv2.remap(street_gray, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        return image, np.ones(image.shape, bool)
    from peng_geo.imagery import camera_rotation

    if photo is None:
        raise RefineError("a perspective photo's ground projection needs its camera (PhotoGeometry)")
    h, w = street_gray.shape[:2]
    camera = photo.camera if photo.camera.size == (w, h) else photo.camera.scaled(w, h)
    ground = np.stack([dx, dy, np.full_like(dx, -camera_height_m)], axis=-1)      # camera at the origin
    cam = ground @ camera_rotation(yaw_deg, photo.pitch_deg, photo.roll_deg).T
    depth = cam[..., 2]
    ahead = depth > 0.1
    z = np.where(ahead, depth, 1.0)
    u = camera.fx * cam[..., 0] / z + camera.cx
    v = camera.fy * cam[..., 1] / z + camera.cy
    seen = ahead & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    image = cv2.remap(street_gray, np.where(seen, u, -1).astype(np.float32), np.where(seen, v, -1).astype(np.float32),
                      cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return image, seen


def _gradient(img: np.ndarray) -> np.ndarray:
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)
    return np.hypot(gx, gy)


def _windows(size_px: int, opts: SatelliteOptions) -> tuple[np.ndarray, np.ndarray]:
    """The Hann window (size, size) and the ground annulus (size, size) with 1 m soft edges."""
    hann = cv2.createHanningWindow((size_px, size_px), cv2.CV_32F)
    dx, dy = grid_offsets_m(size_px, opts.m_per_px)
    r = np.hypot(dx, dy)
    annulus = np.clip(r - opts.min_radius_m, 0, 1) * np.clip(opts.max_radius_m - r, 0, 1)
    return hann, (annulus * hann).astype(np.float32)


def correlation_surface(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Phase correlation of two (N, N) images: a real (N, N) surface, fft-shifted so that zero shift is at
    (N // 2, N // 2); a peak at (N // 2 + sy, N // 2 + sx) means ``b`` is ``a`` moved by (sx, sy) pixels."""
    fa, fb = np.fft.fft2(a), np.fft.fft2(b)
    cross = fb * np.conj(fa)
    cross /= np.maximum(np.abs(cross), 1e-12)
    return np.fft.fftshift(np.real(np.fft.ifft2(cross)))


def _peak(surface: np.ndarray, max_shift_px: float, exclusion_px: float) -> tuple[np.ndarray, float, float, np.ndarray]:
    """Sub-pixel peak (sx, sy) in pixels from zero shift, its height, the ratio to the best value outside the
    exclusion disc, and the covariance (2, 2) of the peak's shape (pixels^2)."""
    n = surface.shape[0]
    c = n // 2
    yy, xx = np.mgrid[0:n, 0:n]
    d = np.hypot(xx - c, yy - c)
    s = np.where(d <= max_shift_px, surface, -np.inf)
    iy, ix = np.unravel_index(int(np.argmax(s)), s.shape)
    height = float(surface[iy, ix])
    far = np.hypot(xx - ix, yy - iy) > exclusion_px
    second = float(np.max(np.where(far & (d <= max_shift_px + exclusion_px), surface, -np.inf)))
    ratio = height / second if second > 0 else float("inf")
    # Weighted centroid and second moments of the surface above half the peak within +- 10 pixels: a ridge (a
    # tile whose only structure is lane lines along the road) gives a covariance long along the ridge.
    y0, y1, x0, x1 = max(iy - 10, 0), min(iy + 11, n), max(ix - 10, 0), min(ix + 11, n)
    patch = surface[y0:y1, x0:x1]
    wgt = np.clip(patch - 0.5 * height, 0, None)
    py, px = np.mgrid[y0:y1, x0:x1]
    total = max(float(wgt.sum()), 1e-12)
    mx, my = float((wgt * px).sum() / total), float((wgt * py).sum() / total)
    cxx = float((wgt * (px - mx) ** 2).sum() / total)
    cyy = float((wgt * (py - my) ** 2).sum() / total)
    cxy = float((wgt * (px - mx) * (py - my)).sum() / total)
    return np.array([mx - c, my - c]), height, ratio, np.array([[cxx, cxy], [cxy, cyy]])


def register_to_tile(street_rgb: np.ndarray, tile_rgb: np.ndarray, yaw_deg: float, camera_height_m: float,
                     opts: SatelliteOptions, photo: PhotoGeometry | None = None) -> RegistrationResult:
    """Register one street image (H, W, 3) uint8 (a panorama, or a perspective photo facing ``yaw_deg`` whose camera
    is ``photo``, None: the options' assumed one) to its satellite tile (N, N, 3) uint8 (see the module
    docstring)."""
    photo = photo or PhotoGeometry.resolve(None, street_rgb.shape[1::-1], opts)
    if tile_rgb.ndim != 3 or tile_rgb.shape[0] != tile_rgb.shape[1]:
        return _rejected(f"the satellite tile is not square ({tile_rgb.shape[1]}x{tile_rgb.shape[0]})")
    n = tile_rgb.shape[0]
    street = cv2.cvtColor(street_rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    tile = cv2.cvtColor(tile_rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    hann, annulus = _windows(n, opts)
    tile_g = _gradient(tile) * hann
    if float(tile_g.std()) < 1e-3:
        return _rejected("the satellite tile is blank (no gradients)")
    tile_g -= tile_g.mean()
    if not is_panorama(street):
        _, seen = ground_projection(street, yaw_deg, camera_height_m, n, opts.m_per_px, photo)
        if float((seen * annulus).sum()) < 0.02 * float(annulus.sum()):
            return _rejected(f"the photo shows (almost) no ground {opts.min_radius_m:g}-{opts.max_radius_m:g} m from "
                             f"the camera at pitch {photo.pitch_deg:g} deg and FOV {photo.camera.hfov_deg:g} deg; "
                             "check its pitch (or --photo-pitch) and its intrinsics (or --photo-fov)")
    if not is_panorama(street):
        search_range = attitude_search_range(photo, opts)
        if search_range > 0:
            photo = _attitude_search(street, tile_g, annulus, yaw_deg, camera_height_m, opts, photo, search_range)
    search = _YawSearch(street, tile_g, annulus, yaw_deg, camera_height_m, opts, photo)
    k, yaws, heights = search.run()
    shift_px, height, ratio, shape_cov = max(search.found.values(), key=lambda f: f[1])
    dyaw, sigma_yaw = _yaw_peak(yaws, heights, k, opts)
    # Shift (sx, sy) in pixels of the tile relative to the ground image: x east, y south.
    offset = np.array([shift_px[0], -shift_px[1]]) * opts.m_per_px
    strength = max(height / 0.1, 0.25)          # a peak of 0.1 counts as "typical"; weaker peaks are looser
    cov = np.diag([1.0, -1.0]) @ shape_cov @ np.diag([1.0, -1.0]) * opts.m_per_px ** 2 / strength
    cov = cov + np.eye(2) * opts.min_sigma_m ** 2
    reason, weak = "", False
    if height < opts.weak_peak:
        reason = f"weak correlation peak {height:.3f} < {opts.weak_peak}"
    elif ratio < opts.weak_ratio:
        reason = f"ambiguous peak (ratio {ratio:.2f} to the next < {opts.weak_ratio})"
    elif float(np.hypot(*offset)) > opts.max_shift_m - opts.m_per_px:
        reason = f"peak at the edge of the {opts.max_shift_m} m search radius"
    elif height < opts.min_peak or ratio < opts.min_ratio:
        weak = True
        factor = 2.0 * max(opts.min_peak / height, opts.min_ratio / ratio)
        cov = cov * factor ** 2
        sigma_yaw = float(sigma_yaw * factor)
    return RegistrationResult(offset, cov, dyaw, sigma_yaw, height, ratio, not reason,
                              reason or ("weak" if weak else ""))


class _YawSearch:
    """Coarse-to-fine search over yaw corrections: steps of ``2 * yaw_step_deg`` over the range, then a climb at
    ``yaw_step_deg`` from the best until the middle of three samples is the highest; every evaluation is remembered (yaw -> peak tuple)."""

    def __init__(self, pano: np.ndarray, tile_g: np.ndarray, annulus: np.ndarray, pano_yaw_deg: float,
                 camera_height_m: float, opts: SatelliteOptions, photo: PhotoGeometry) -> None:
        self.pano, self.tile_g, self.annulus = pano, tile_g, annulus
        self.yaw0, self.height, self.opts, self.photo = pano_yaw_deg, camera_height_m, opts, photo
        self.found: dict[float, tuple] = {}

    def evaluate(self, dyaw: float) -> float:
        dyaw = float(round(dyaw, 6))
        if dyaw not in self.found:
            o, n = self.opts, self.tile_g.shape[0]
            image, seen = ground_projection(self.pano, self.yaw0 + dyaw, self.height, n, o.m_per_px, self.photo)
            # Eroded so that the edge of a photo's view (image against the masked zeros) adds no gradient.
            seen = cv2.erode(seen.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(np.float32)
            ground = _gradient(image) * self.annulus * seen
            ground -= ground.mean()
            self.found[dyaw] = _peak(correlation_surface(ground, self.tile_g), o.max_shift_m / o.m_per_px,
                                     o.exclusion_m / o.m_per_px)
        return self.found[dyaw][1]

    def run(self) -> tuple[int, np.ndarray, np.ndarray]:
        """(index of the best, the fine yaw samples around it (3,) or (1,), their peak heights)."""
        o = self.opts
        if o.yaw_range_deg <= 0:
            self.evaluate(0.0)
            return 0, np.zeros(1), np.array([self.found[0.0][1]])
        k = int(math.floor(o.yaw_range_deg / (2 * o.yaw_step_deg) + 1e-9))
        coarse = np.arange(-k, k + 1) * 2 * o.yaw_step_deg
        best = float(coarse[int(np.argmax([self.evaluate(y) for y in coarse]))])
        for _ in range(4):  # climb at the fine step until the middle sample is the highest
            fine = np.array([best - o.yaw_step_deg, best, best + o.yaw_step_deg])
            heights = np.array([self.evaluate(y) for y in fine])
            top = int(np.argmax(heights))
            if top == 1 or abs(fine[top]) > o.yaw_range_deg + 1e-9:
                break
            best = float(fine[top])
        if int(np.argmax(heights)) != 1:        # no peak inside the range: the yaw is not measured
            return 1, fine, np.full(3, heights.max())
        return 1, fine, heights


def attitude_search_range(photo: PhotoGeometry, opts: SatelliteOptions) -> float:
    """How far (degrees) the correlation search looks around the photo's pitch and roll: ``attitude_range_deg`` when
    their error is unknown, else three of its sigmas within that; 0 (no search) below one search step. Measured on
    the synthetic photo city (stored attitude ~1 deg off; 141 photos): registrations 0.84 m off at the median with
    the search alone, 0.25 m with the attitude from the photos' lines (refine.attitude), in half the time; the search
    then only serves photos without vertical structure."""
    if photo.attitude_sigma_deg is None:
        return opts.attitude_range_deg
    reach = min(3.0 * photo.attitude_sigma_deg, opts.attitude_range_deg)
    return reach if reach >= opts.attitude_step_deg else 0.0


def _attitude_search(street: np.ndarray, tile_g: np.ndarray, annulus: np.ndarray, yaw_deg: float,
                     height_m: float, opts: SatelliteOptions, photo: PhotoGeometry, range_deg: float) -> PhotoGeometry:
    """The photo's pitch and roll that make its ground projection correlate best with the tile, searched around the
    given ones (pitch, then roll, then pitch, each over +-``range_deg`` in ``attitude_step_deg``) at the
    best yaw of a first yaw search. Why: the ground 10-20 m ahead of a camera 2.5 m up is seen 7-14 deg below the
    horizon, so 1 deg of pitch error moves it 1.5-3 m (measured on the synthetic photo city, stored attitude 1 deg
    off: registrations 1.76 m off at the median; with the true attitude 0.14 m; with this search 0.68 m)."""
    first = _YawSearch(street, tile_g, annulus, yaw_deg, height_m, opts, photo)
    first.run()
    best_yaw = yaw_deg + float(max(first.found, key=lambda y: first.found[y][1]))
    offsets = np.arange(-range_deg, range_deg + 1e-9, opts.attitude_step_deg)
    for field in ("pitch_deg", "roll_deg", "pitch_deg"):
        base = getattr(photo, field)
        candidates = [replace(photo, **{field: base + float(o)}) for o in offsets]
        heights = [_YawSearch(street, tile_g, annulus, best_yaw, height_m, opts, c).evaluate(0.0) for c in candidates]
        photo = candidates[int(np.argmax(heights))]
    return photo


def _yaw_peak(yaws: np.ndarray, heights: np.ndarray, k: int, opts: SatelliteOptions) -> tuple[float, float]:
    """Parabolic peak of the correlation height over the yaw samples, and a sigma from its curvature (degrees)."""
    if len(yaws) < 3:
        return 0.0, float("nan")
    a, b, c = heights[k - 1], heights[k], heights[k + 1]
    curv = a - 2 * b + c
    if curv >= 0:
        return float(yaws[k]), float(opts.yaw_range_deg)
    delta = 0.5 * (a - c) / curv
    # Curvature relative to the peak: the yaw change that lowers the peak by a quarter is one sigma.
    rel = -curv / max(b, 1e-9) / opts.yaw_step_deg ** 2
    sigma = opts.yaw_sigma_scale * math.sqrt(0.5 / rel) if rel > 0 else opts.yaw_range_deg
    return float(yaws[k] + delta * opts.yaw_step_deg), float(max(sigma, opts.min_sigma_yaw_deg))


def _photo_fov(opts: SatelliteOptions) -> float:
    return 90.0 if opts.photo_hfov_deg is None else float(opts.photo_hfov_deg)


def _rejected(reason: str) -> RegistrationResult:
    return RegistrationResult(np.zeros(2), np.eye(2) * 1e6, 0.0, float("nan"), 0.0, 0.0, False, reason)
