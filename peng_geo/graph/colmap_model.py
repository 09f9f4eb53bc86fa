"""A COLMAP text model (``cameras.txt``, ``images.txt``) as a source of reference-camera metadata.

What COLMAP writes:

* ``cameras.txt``: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...``. Read models: ``SIMPLE_PINHOLE`` (f, cx, cy),
  ``PINHOLE`` (fx, fy, cx, cy), ``SIMPLE_RADIAL`` (f, cx, cy, k), ``RADIAL`` (f, cx, cy, k1, k2) and ``OPENCV``
  (fx, fy, cx, cy, k1, k2, p1, p2); their radial terms are OpenCV's k1, k2. ``OPENCV``'s tangential p1, p2 have no
  place in :class:`~peng_geo.graph.camera.NodeCamera` and are reported (``ColmapImage.tangential``), not kept.
  COLMAP puts the centre of the top-left pixel at (0.5, 0.5), the project (OpenCV) at (0, 0): cx, cy lose 0.5 here,
  on the way in (the way out, +0.5, is ``solvers.to_colmap_pixels``').
* ``images.txt``: two lines per image, ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` then its 2D points (ignored,
  possibly empty). The quaternion (Hamilton, scalar first) and translation are the world-to-camera pose
  ``x_cam = R X + t``, the project's convention; the camera centre is ``-R^T t``.

Georegistration: :func:`colmap_captures` takes the model's frame as local east-north-up metres (x east, y north,
z up) about an origin (lat, lon, alt) the caller gives: the frame ``colmap model_aligner --ref_is_gps 1
--alignment_type enu`` aligns a model to (give the origin its ENU frame is about). A model straight from
``colmap mapper`` has an arbitrary frame and scale and must be aligned first; nothing here can tell.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from peng_geo.errors import GraphError, GraphFormatError
from peng_geo.geo import LocalFrame
from peng_geo.graph.camera import NodeCamera
from peng_geo.graph.capture import Capture

#: COLMAP pixel centres are at +0.5 of OpenCV's.
_COLMAP_PIXEL_SHIFT = 0.5

#: model -> the names of its parameters, in cameras.txt order (f: one focal length for both axes).
CAMERA_MODELS = {"SIMPLE_PINHOLE": ("f", "cx", "cy"), "PINHOLE": ("fx", "fy", "cx", "cy"),
                 "SIMPLE_RADIAL": ("f", "cx", "cy", "k1"), "RADIAL": ("f", "cx", "cy", "k1", "k2"),
                 "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")}


@dataclass(frozen=True)
class ColmapImage:
    """One registered image: its intrinsics (OpenCV pixels), world-to-camera rotation (3, 3) and centre (3,) in
    the model's frame, and the tangential distortion (p1, p2) its camera model had (zeros unless OPENCV)."""

    camera: NodeCamera
    R_world_to_cam: np.ndarray
    center: np.ndarray
    tangential: tuple[float, float] = (0.0, 0.0)


def read_colmap_text(folder: str | Path) -> dict[str, ColmapImage]:
    """{image name as in images.txt (POSIX separators): ColmapImage} of a COLMAP text model folder.

    Raises GraphFormatError naming the file and line for a missing file, an unknown camera model, a wrong number of
    parameters, a non-finite value, an unknown camera id or a name listed twice.
    """
    folder = Path(folder)
    for name in ("cameras.txt", "images.txt"):
        if not (folder / name).is_file():
            raise GraphFormatError(f"{folder}: no {name}; expected a COLMAP text model (cameras.txt, images.txt)",
                                   hint="export a binary model with `colmap model_converter --output_type TXT`")
    cameras = _read_cameras(folder / "cameras.txt")
    return _read_images(folder / "images.txt", cameras)


def _lines(path: Path) -> list[tuple[int, str]]:
    """(line number, text) of every line that is not a comment; blank lines kept (an image with no 2D points has
    an empty second line)."""
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise GraphFormatError(f"{path}: not UTF-8 text ({exc})") from None
    return [(k, line.strip()) for k, line in enumerate(text.splitlines(), start=1) if not line.lstrip().startswith("#")]


def _floats(tokens: list[str], where: str, what: str) -> list[float]:
    try:
        values = [float(t) for t in tokens]
    except ValueError:
        raise GraphFormatError(f"{where}: {what} {' '.join(tokens)!r} are not all numbers") from None
    if not all(math.isfinite(v) for v in values):
        raise GraphFormatError(f"{where}: {what} {' '.join(tokens)!r} are not all finite")
    return values


def _read_cameras(path: Path) -> dict[int, tuple[NodeCamera, tuple[float, float]]]:
    cameras: dict[int, tuple[NodeCamera, tuple[float, float]]] = {}
    for k, line in _lines(path):
        if not line:
            continue
        where = f"{path}: line {k}"
        tokens = line.split()
        if len(tokens) < 4 or not tokens[0].isdigit() or not tokens[2].isdigit() or not tokens[3].isdigit():
            raise GraphFormatError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., got {line!r}")
        cam_id, model, width, height = int(tokens[0]), tokens[1].upper(), int(tokens[2]), int(tokens[3])
        if model not in CAMERA_MODELS:
            raise GraphFormatError(f"{where}: camera model {tokens[1]!r} is not read; use one of "
                                   f"{', '.join(CAMERA_MODELS)} (e.g. `colmap image_undistorter` gives PINHOLE)")
        names = CAMERA_MODELS[model]
        if len(tokens) - 4 != len(names):
            raise GraphFormatError(f"{where}: a {model} camera has {len(names)} parameters ({', '.join(names)}), "
                                   f"got {len(tokens) - 4}")
        if cam_id in cameras:
            raise GraphFormatError(f"{where}: camera id {cam_id} is listed twice")
        cameras[cam_id] = _camera(dict(zip(names, _floats(tokens[4:], where, "parameters"))), width, height, where)
    if not cameras:
        raise GraphFormatError(f"{path}: lists no cameras")
    return cameras


def _camera(p: dict[str, float], width: int, height: int, where: str) -> tuple[NodeCamera, tuple[float, float]]:
    """NodeCamera (OpenCV pixel convention) and (p1, p2) of one cameras.txt entry's named parameters."""
    fx, fy = (p["f"], p["f"]) if "f" in p else (p["fx"], p["fy"])
    try:
        camera = NodeCamera(fx=fx, fy=fy, cx=p["cx"] - _COLMAP_PIXEL_SHIFT, cy=p["cy"] - _COLMAP_PIXEL_SHIFT,
                            width=width, height=height, k1=p.get("k1", 0.0), k2=p.get("k2", 0.0),
                            sources={"intrinsics": "colmap"})
    except GraphError as exc:
        raise GraphFormatError(f"{where}: {exc}") from None
    return camera, (p.get("p1", 0.0), p.get("p2", 0.0))


def quaternion_to_rotation(qw: float, qx: float, qy: float, qz: float) -> np.ndarray:
    """The rotation matrix (3, 3) of a Hamilton quaternion, scalar first (normalised here)."""
    q = np.array([qw, qx, qy, qz], dtype=float)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _read_images(path: Path, cameras: dict[int, tuple[NodeCamera, tuple[float, float]]]) -> dict[str, ColmapImage]:
    lines = _lines(path)
    while lines and not lines[-1][1]:
        lines.pop()   # trailing blank lines after the last image's points line
    images: dict[str, ColmapImage] = {}
    for k, line in lines[::2]:   # each header line is followed by its 2D points line
        where = f"{path}: line {k}"
        tokens = line.split(maxsplit=9)
        if len(tokens) < 10 or not tokens[0].isdigit() or not tokens[8].isdigit():
            raise GraphFormatError(f"{where}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {line!r} "
                                   "(each image takes two lines: the second lists its 2D points and may be empty)")
        qw, qx, qy, qz, tx, ty, tz = _floats(tokens[1:8], where, "pose values")
        if math.hypot(qw, qx, qy, qz) < 1e-9:
            raise GraphFormatError(f"{where}: the quaternion QW QX QY QZ is zero, not a rotation")
        cam_id, name = int(tokens[8]), tokens[9].strip().replace("\\", "/")
        if cam_id not in cameras:
            raise GraphFormatError(f"{where}: camera id {cam_id} is not in cameras.txt")
        if name in images:
            raise GraphFormatError(f"{where}: image {name!r} is listed twice")
        R = quaternion_to_rotation(qw, qx, qy, qz)
        camera, tangential = cameras[cam_id]
        images[name] = ColmapImage(camera, R, -R.T @ np.array([tx, ty, tz]), tangential)
    if not images:
        raise GraphFormatError(f"{path}: lists no images")
    return images


def colmap_captures(images: dict[str, ColmapImage], origin: tuple[float, float, float]) -> dict[str, Capture]:
    """Capture metadata of each model image, the model's frame taken as east-north-up metres about ``origin``
    (lat, lon degrees; alt metres): lat/lon of the centre (:class:`peng_geo.geo.LocalFrame`, a tangent plane,
    accurate to centimetres within 10 km), heading/pitch/roll from the rotation
    (:func:`peng_geo.imagery.yaw_pitch_roll_deg`), height_m the centre's z (the origin's altitude taken as the
    ground), altitude alt + z, and the intrinsics."""
    from peng_geo.imagery import yaw_pitch_roll_deg   # here: imagery pulls in OpenCV, which graph building avoids

    lat0, lon0, alt0 = origin
    frame = LocalFrame(lat0, lon0)
    out: dict[str, Capture] = {}
    for name, im in images.items():
        lat, lon = frame.to_latlon(im.center[:2])
        yaw, pitch, roll = yaw_pitch_roll_deg(im.R_world_to_cam)
        z = float(im.center[2])
        pose = NodeCamera(pitch_deg=pitch, roll_deg=roll, height_m=z,
                          sources={"pitch_deg": "colmap", "roll_deg": "colmap", "height_m": "colmap"})
        out[name] = Capture(lat=float(lat), lon=float(lon), heading_deg=yaw % 360.0, heading_ref="T",
                            camera=pose.merged(im.camera), altitude_m=alt0 + z)
    return out


__all__ = ["CAMERA_MODELS", "ColmapImage", "colmap_captures", "quaternion_to_rotation", "read_colmap_text"]
