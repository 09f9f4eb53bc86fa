"""Images: loading with validation, and equirectangular panorama -> perspective crops.

Panorama convention (StreetLearn): an equirectangular image W x H (W = 2H) whose centre column faces the panorama's
heading ``pano_yaw_deg`` (degrees clockwise from north); columns increase clockwise (to the right), so the pixel
centre of column u faces ``pano_yaw + ((u + 0.5) / W - 0.5) * 360``; row v looks at elevation
``90 - (v + 0.5) / H * 180`` degrees (top row up, horizon at H/2).

World frame: the local east-north-up frame (x east, y north, z up). Camera frame: x right, y down, z forward.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

import matchers
from matchers.errors import MatcherError
from peng_geo.errors import ImageError
from peng_geo.fileio import atomic_write_bytes
from peng_geo.geo import wrap_deg
from solvers import Camera, Pose
from solvers.geometry import camera_rotation, yaw_pitch_roll_deg  # noqa: F401  (the kernel's; re-exported here)
from solvers.vanishing import AttitudeEstimate, vertical_attitude


def load_image(path: str | Path, *, max_pixels: int | None = None, min_side: int | None = None) -> np.ndarray:
    """Read an image file as RGB uint8 (H, W, 3). Grey, RGBA and 16-bit files are normalised. (One decoder for the
    whole project: ``matchers.load_image``.)

    The file is checked from its header before a pixel is decoded: at most ``max_pixels`` (default
    ``matchers.MAX_IMAGE_PIXELS``, 64 MP, or ``$PENG_GEO_MAX_IMAGE_PIXELS``), at least ``min_side`` px per side
    (default ``matchers.MIN_IMAGE_SIDE``, 4), at most 16 bits and 4 channels; then for integrity (PNG CRCs, JPEG
    end-of-image, libjpeg's corrupt-data warnings). Raises ``ImageError`` naming the file and the problem: missing,
    unreadable, too small / too large (with the size and the limit), unsupported depth or channels, corrupt
    (truncated) or corrupt (damaged data)."""
    try:
        return matchers.load_image(Path(path), max_pixels=max_pixels, min_side=min_side)
    except MatcherError as exc:
        raise ImageError(str(exc)) from None


def save_image(path: str | Path, rgb: np.ndarray, jpeg_quality: int = 92) -> None:
    """Write an RGB uint8 image atomically (a temp file then rename), JPEG or PNG by extension."""
    path = Path(path)
    ext = path.suffix.lower()
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if ext in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(ext, np.ascontiguousarray(rgb[:, :, ::-1]), params)
    if not ok:
        raise ImageError(f"{path}: could not encode image as {ext}")
    atomic_write_bytes(path, buf.tobytes())


def pano_column_bearings_rad(pano_yaw_deg: float, width: int) -> np.ndarray:
    """Bearing (radians, clockwise from north, not wrapped) that each column centre of a panorama faces, (width,)."""
    return np.radians(pano_yaw_deg) + ((np.arange(width) + 0.5) / width - 0.5) * 2 * np.pi


def pano_row_elevations_rad(height: int) -> np.ndarray:
    """Elevation (radians, up positive) that each row centre of a panorama looks at, (height,)."""
    return np.pi / 2 - (np.arange(height) + 0.5) / height * np.pi


def pano_pixel_from_direction(directions_world: np.ndarray, pano_yaw_deg: float, width: int,
                              height: int) -> np.ndarray:
    """World directions (N, 3) -> equirectangular pixel coordinates (N, 2) (u in [-0.5, W-0.5), OpenCV convention)."""
    d = np.asarray(directions_world, dtype=float).reshape(-1, 3)
    bearing = np.degrees(np.arctan2(d[:, 0], d[:, 1]))
    elevation = np.degrees(np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1])))
    rel = wrap_deg(bearing - pano_yaw_deg)        # [-180, 180) about the centre column
    u = (rel / 360.0 + 0.5) * width - 0.5
    v = (90.0 - elevation) / 180.0 * height - 0.5
    return np.stack([u, v], axis=1)


@lru_cache(maxsize=32)
def _crop_rays(hfov_deg: float, width: int, height: int, pitch_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Bearing (relative to the camera's yaw) and elevation, degrees (height, width) float64, of every pixel centre
    of a pinhole camera ``Camera.from_fov(hfov_deg, width, height)`` pitched up by ``pitch_deg``."""
    camera = Camera.from_fov(hfov_deg, width, height)
    u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    rays = camera.unproject(np.stack([u.ravel(), v.ravel()], axis=1)) @ camera_rotation(0.0, pitch_deg)
    bearing = np.degrees(np.arctan2(rays[:, 0], rays[:, 1])).reshape(height, width)
    elevation = np.degrees(np.arctan2(rays[:, 2], np.hypot(rays[:, 0], rays[:, 1]))).reshape(height, width)
    bearing.setflags(write=False)
    elevation.setflags(write=False)
    return bearing, elevation


@dataclass(frozen=True)
class Crop:
    """A perspective view cut from a panorama: the RGB image (h, w, 3), its intrinsics, and its rotation as a
    world-to-camera pose about the panorama centre (``pose.t`` is zero: place it with ``Pose.from_center``)."""

    image: np.ndarray
    camera: Camera
    pose: Pose


def pano_crop_maps(camera: Camera, R: np.ndarray, pano_yaw_deg: float, pano_width: int,
                   pano_height: int) -> tuple[np.ndarray, np.ndarray]:
    """Where every pixel of a pinhole view samples an equirectangular panorama: (map_x, map_y), each (camera.height,
    camera.width) float64 panorama pixel coordinates (OpenCV convention, ``cv2.remap`` maps).

    Pixel (u, v) of the view looks along ``R.T @ K^-1 [u, v, 1]`` (``R`` world-to-camera, x right, y down, z
    forward, as :func:`camera_rotation` gives it), so any intrinsics (off-centre principal point, fx != fy) and any
    rotation (pitch, roll) are exact. ``map_x`` lies in [-0.5, W - 0.5) (the bearing relative to ``pano_yaw_deg``
    wrapped to [-180, 180)), so a view that does not face away from ``pano_yaw_deg`` never crosses the seam.
    """
    R = np.asarray(R, dtype=float)
    x = ((np.arange(camera.width, dtype=float) - camera.cx) / camera.fx)[None, :]     # K^-1 [u, v, 1] = (x, y, 1)
    y = ((np.arange(camera.height, dtype=float) - camera.cy) / camera.fy)[:, None]
    # world ray R^T (x, y, 1), written out: an (N, 3) @ (3, 3) product would go through a threaded BLAS call, far
    # slower than these element-wise lines where processes already share the cores
    east, north, up = (R[0, j] * x + R[1, j] * y + R[2, j] for j in range(3))
    bearing = np.degrees(np.arctan2(east, north))
    elevation = np.degrees(np.arctan2(up, np.hypot(east, north)))
    rel = wrap_deg(bearing - pano_yaw_deg)
    map_x = (rel / 360.0 + 0.5) * pano_width - 0.5
    map_y = (90.0 - elevation) / 180.0 * pano_height - 0.5
    return map_x, map_y


def perspective_crop(pano: np.ndarray, pano_yaw_deg: float, hfov_deg: float | None, yaw_deg: float,
                     pitch_deg: float = 0.0, size: tuple[int, int] = (640, 480),
                     interpolation: int = cv2.INTER_LINEAR, *, roll_deg: float = 0.0,
                     camera: Camera | None = None) -> Crop:
    """Cut a pinhole view from an equirectangular panorama (H, W, 3) with ``W == 2 H``.

    ``yaw_deg`` is the bearing (clockwise from north) the crop looks along, ``pitch_deg`` its tilt up, ``roll_deg``
    its roll (clockwise as the camera sees it; the rotation is ``camera_rotation(yaw_deg, pitch_deg, roll_deg)``),
    ``size`` is (width, height) of a centred square-pixel camera of horizontal FOV ``hfov_deg``. Pass ``camera``
    instead for any intrinsics (fx, fy, cx, cy, width, height; ``hfov_deg`` and ``size`` are then not used): pixel
    (u, v) of the crop looks along ``R.T @ K^-1 [u, v, 1]`` exactly (:func:`pano_crop_maps`). The horizontal seam
    wraps around; the vertical direction never leaves the panorama because elevations stay in [-90, 90].
    """
    pano = np.asarray(pano)
    if pano.ndim not in (2, 3) or pano.shape[1] != 2 * pano.shape[0]:
        raise ImageError(f"panorama must be equirectangular with width == 2 * height, got shape {pano.shape}")
    pano_w, pano_h = pano.shape[1], pano.shape[0]
    if camera is not None or roll_deg != 0.0:
        if camera is None:
            if hfov_deg is None:
                raise ImageError("perspective_crop needs hfov_deg (with size) or a camera")
            camera = Camera.from_fov(hfov_deg, *size)
        R = camera_rotation(yaw_deg, pitch_deg, roll_deg)
        map_x, map_y = pano_crop_maps(camera, R, pano_yaw_deg, pano_w, pano_h)
        image = cv2.remap(pano, map_x.astype(np.float32), map_y.astype(np.float32), interpolation,
                          borderMode=cv2.BORDER_WRAP)
        return Crop(image=image, camera=camera, pose=Pose(R, np.zeros(3)))
    if hfov_deg is None:
        raise ImageError("perspective_crop needs hfov_deg (with size) or a camera")
    width, height = size
    camera = Camera.from_fov(hfov_deg, width, height)
    R = camera_rotation(yaw_deg, pitch_deg)
    # Turning the camera about the vertical adds the same angle to every ray's bearing and keeps its elevation, so
    # the rays of a yaw-0 crop (cached per camera and pitch) serve every heading: one addition per pixel.
    rel_bearing, elevation = _crop_rays(float(hfov_deg), int(width), int(height), float(pitch_deg))
    rel = wrap_deg(rel_bearing + (yaw_deg - pano_yaw_deg))
    map_x = ((rel / 360.0 + 0.5) * pano_w - 0.5).astype(np.float32)
    map_y = ((90.0 - elevation) / 180.0 * pano_h - 0.5).astype(np.float32)
    image = cv2.remap(pano, map_x, map_y, interpolation, borderMode=cv2.BORDER_WRAP)
    return Crop(image=image, camera=camera, pose=Pose(R, np.zeros(3)))


#: Images are searched for line segments at most this many pixels on their long side (a 3072 px photo's segments
#: are found at half size and scaled back: the same edges, a quarter of the time).
LINE_DETECTION_MAX_SIDE = 1600


def undistort_photo(image: np.ndarray, camera: Camera, k1: float, k2: float) -> np.ndarray:
    """The photo (H, W[, 3]) with its radial distortion (OpenCV k1, k2) removed, keeping ``camera``'s pinhole K (of
    the photo's size): every later step then sees an ideal pinhole camera. The photo itself without distortion."""
    if k1 == 0.0 and k2 == 0.0:
        return image
    return cv2.undistort(image, camera.K, np.array([k1, k2, 0.0, 0.0]), None, camera.K)


def line_segments(gray: np.ndarray) -> np.ndarray:
    """Straight line segments (N, 4) ``x1, y1, x2, y2`` in the pixels of ``gray`` (H, W) uint8 (OpenCV's LSD
    detector, on a copy shrunk to :data:`LINE_DETECTION_MAX_SIDE` when larger)."""
    if gray.ndim != 2:
        raise ImageError(f"line_segments needs a single-channel image, got shape {gray.shape}")
    scale = min(1.0, LINE_DETECTION_MAX_SIDE / max(gray.shape))
    small = gray if scale == 1.0 else cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    found = cv2.createLineSegmentDetector().detect(np.ascontiguousarray(small, dtype=np.uint8))[0]
    if found is None:
        return np.zeros((0, 4))
    # a pixel centre at (x, y) of the small image is at ((x + 0.5) / scale - 0.5) in the full one
    return (found.reshape(-1, 4).astype(float) + 0.5) / scale - 0.5


def image_attitude(image: np.ndarray, camera: Camera, pitch_deg: float, roll_deg: float,
                   prior_sigma_deg: float) -> AttitudeEstimate:
    """A photo's pitch and roll from its vertical lines (``solvers.vanishing.vertical_attitude``) around the
    metadata's (degrees, one sigma ``prior_sigma_deg``). ``image`` (H, W, 3) RGB or (H, W) grey uint8; ``camera``
    its intrinsics (rescaled when the image's size differs)."""
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    h, w = gray.shape[:2]
    cam = camera if camera.size == (w, h) else camera.scaled(w, h)
    return vertical_attitude(line_segments(gray), cam, pitch_deg, roll_deg, prior_sigma_deg=prior_sigma_deg)
