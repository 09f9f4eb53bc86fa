"""A sequence of frames: the value type :class:`Frame` and :func:`read_sequence`, which reads a folder of images (and
optionally an odometry CSV) into frames in capture order.

Order: by EXIF DateTimeOriginal (+ SubSecTimeOriginal, + OffsetTimeOriginal) when every image has one, else by file
name in natural order (``f2`` before ``f10``); :func:`read_sequence` says which it used.

Odometry CSV (``peng-geo localise CITY --sequence DIR --odometry FILE.csv``): the rules of the query metadata CSV
(:mod:`peng_geo.query_metadata`: a header, comma/semicolon/tab, ``#`` comments, names case-insensitive), one row per
image of the folder, columns ``image`` (the file name in the folder), ``time_s``, ``distance_m`` (metres travelled
since the previous frame, >= 0), ``yaw_change_deg`` (its change of heading, degrees clockwise) -- all required --,
and optionally ``distance_sigma_m``, ``yaw_sigma_deg`` (their 1-sigma), ``distance_scale_sigma`` (the part of
``distance_sigma_m``, a fraction of ``distance_m``, that is a scale error common to the sequence:
:class:`~peng_geo.odometry.Odometry`), ``heading``, ``heading_sigma_deg``,
``lat``, ``lon``, ``gnss_sigma_m``, ``fov``. With a CSV the frames are ordered by ``time_s``. A row naming no image
of the folder, an image without a row, a missing column or a bad number is a :class:`~peng_geo.errors.QueryError`
naming the file and line.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

from peng_geo.errors import QueryError
from peng_geo.localisation import Query
from peng_geo.odometry import Odometry

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
ODOMETRY_COLUMNS = ("image", "time_s", "distance_m", "yaw_change_deg", "distance_sigma_m", "yaw_sigma_deg",
                    "distance_scale_sigma", "heading", "heading_sigma_deg", "lat", "lon", "gnss_sigma_m", "fov")
ODOMETRY_REQUIRED = ("image", "time_s", "distance_m", "yaw_change_deg")


@dataclass(frozen=True)
class Frame:
    """One frame of a sequence: its query (image, camera, compass, GNSS), the odometry from the previous frame to
    this one (None: unknown; the tracker then predicts no motion with a large sigma) and its capture time."""

    query: Query
    odometry: Odometry | None = None
    time_s: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.query, Query):
            raise QueryError(f"Frame.query must be a peng_geo.localisation.Query, got {type(self.query).__name__}")
        if self.odometry is not None and not isinstance(self.odometry, Odometry):
            raise QueryError(f"Frame.odometry must be a peng_geo.odometry.Odometry or None, got "
                             f"{type(self.odometry).__name__}")
        if self.time_s is not None:
            if isinstance(self.time_s, bool) or not isinstance(self.time_s, (int, float)) \
                    or not math.isfinite(self.time_s):
                raise QueryError(f"Frame.time_s must be a finite number or None, got {self.time_s!r}")


@dataclass(frozen=True)
class Sequence:
    """What :func:`read_sequence` read: the frames in order and how they were ordered (``"exif time"``,
    ``"file name"`` or ``"odometry time_s"``)."""

    frames: list[Frame]
    order: str


def natural_key(name: str) -> list:
    """Sort key of a file name with its digit runs compared as numbers (``f2`` < ``f10``)."""
    return [(0, int(part), part) if part.isdigit() else (1, 0, part.lower()) for part in re.split(r"(\d+)", name)
            if part != ""]


def exif_time(path: Path) -> float | None:
    """Capture time (seconds) of an image from EXIF DateTimeOriginal + SubSecTimeOriginal (+ OffsetTimeOriginal),
    or None when it has none (or cannot be read)."""
    from PIL import Image

    from peng_geo.graph.capture import parse_timestamp
    try:
        with Image.open(path) as img:
            ifd = img.getexif().get_ifd(0x8769)          # the Exif IFD
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError):
        return None
    stamp, subsec, offset = ifd.get(0x9003), ifd.get(0x9291), ifd.get(0x9011)

    def text(v):
        if v is None:
            return None
        if isinstance(v, bytes):
            v = v.decode("utf-8", "replace")
        return str(v).strip("\x00 ").strip() or None
    return parse_timestamp(text(stamp), text(subsec), text(offset))


def sequence_images(folder: str | Path) -> list[Path]:
    """The images of a sequence folder (``*.jpg``, ``*.jpeg``, ``*.png``, any case), in natural name order."""
    folder = Path(folder)
    if not folder.is_dir():
        raise QueryError(f"{folder}: sequence folder not found")
    images = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
    if not images:
        raise QueryError(f"{folder}: no images (*.jpg, *.jpeg, *.png) in the sequence folder")
    return sorted(images, key=lambda p: natural_key(p.name))


def read_sequence(folder: str | Path, odometry_csv: str | Path | None = None, *, heading: float | None = None,
                  heading_sigma_deg: float = 5.0, camera=None, fov_deg: float | None = None) -> Sequence:
    """The frames of a sequence folder (order: the module docstring), each a :class:`Frame` whose query id is the
    image's file name.

    ``heading`` / ``heading_sigma_deg``: one compass heading for every frame without one in the CSV (None: none);
    ``camera``: one :class:`solvers.Camera` for every frame; ``fov_deg``: else a horizontal FOV (per-row ``fov`` in
    the CSV wins). Without a CSV there is no odometry (each frame's ``odometry`` None) and no per-frame GNSS.

    Raises:
        QueryError: no such folder, no images, or a bad odometry CSV (file and line named).
    """
    from peng_geo.query_metadata import _gnss, _image_size, _query_camera, _read_rows

    images = sequence_images(folder)
    if odometry_csv is None:
        times = [exif_time(p) for p in images]
        order = "file name"
        if all(t is not None for t in times):
            order = "exif time"
            ranked = sorted(range(len(images)), key=lambda k: (times[k], natural_key(images[k].name)))
            images, times = [images[k] for k in ranked], [times[k] for k in ranked]
        else:
            times = [None] * len(images)
        frames = []
        for path, t in zip(images, times):
            cam = camera if camera is not None else _fov_camera(path, fov_deg)
            frames.append(Frame(Query(image=str(path), camera=cam, heading_deg=heading,
                                      heading_sigma_deg=heading_sigma_deg, id=path.name), None, t))
        return Sequence(frames, order)
    rows = _read_rows(odometry_csv, ODOMETRY_COLUMNS, ODOMETRY_REQUIRED, "odometry")
    by_name = {p.name: p for p in images}
    seen: dict[str, int] = {}
    entries = []
    for row in rows:
        name = row.text("image")
        if name is None:
            raise row.error("image", "no image named")
        if name not in by_name:
            raise row.error("image", f"{name!r} is not an image of the sequence folder {Path(folder)}")
        if name in seen:
            raise row.error("image", f"{name!r} is listed twice (first on line {seen[name]})")
        seen[name] = row.line
        values = {}
        for column in ("time_s", "distance_m", "yaw_change_deg"):
            value = row.number(column, minimum=0.0 if column == "distance_m" else None)
            if value is None:
                raise row.error(column, "empty; every row needs time_s, distance_m and yaw_change_deg")
            values[column] = value
        dsig = row.number("distance_sigma_m", minimum=0.0)
        ysig = row.number("yaw_sigma_deg", minimum=0.0)
        scale = row.number("distance_scale_sigma", minimum=0.0)
        try:
            odo = Odometry(values["distance_m"], values["yaw_change_deg"], dsig, ysig, scale)
        except QueryError as exc:
            raise row.error("distance_scale_sigma" if scale is not None else None, str(exc)) from None
        path = by_name[name]
        hd = row.number("heading")
        hs = row.number("heading_sigma_deg", minimum=0.0)
        if hs is not None and hd is None:
            raise row.error("heading_sigma_deg", "a heading sigma without a heading")
        cam = camera if camera is not None and not row.has("fov") else \
            _query_camera(row, _image_size(path), fov_deg)
        try:
            query = Query(image=str(path), camera=cam, heading_deg=hd if hd is not None else heading,
                          heading_sigma_deg=hs if hs is not None else heading_sigma_deg, gnss=_gnss(row, None),
                          id=name)
        except QueryError as exc:
            raise row.error(None, str(exc)) from None
        entries.append((values["time_s"], row.line, Frame(query, odo, values["time_s"])))
    missing = [p.name for p in images if p.name not in seen]
    if missing:
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        raise QueryError(f"{odometry_csv}: no row for {len(missing)} image(s) of the sequence folder "
                         f"({', '.join(missing[:3])}{more}); add a row per image")
    entries.sort(key=lambda e: (e[0], e[1]))
    return Sequence([e[2] for e in entries], "odometry time_s")


def _fov_camera(path: Path, fov_deg: float | None):
    if fov_deg is None:
        return None
    from peng_geo.query_metadata import _image_size
    from solvers import Camera
    size = _image_size(path)
    return None if size is None else Camera.from_fov(fov_deg, *size)


__all__ = ["Frame", "Sequence", "read_sequence", "sequence_images", "natural_key", "exif_time", "IMAGE_SUFFIXES",
           "ODOMETRY_COLUMNS"]
