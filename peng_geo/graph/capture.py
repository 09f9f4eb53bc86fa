"""Capture metadata of geotagged images: where (lat, lon, altitude), when (capture time), which way (compass heading),
which capture sequence, and the camera itself (pitch, roll, height above the ground, intrinsics), read from several
sources, each by one small reader. For every field the first source that has it wins, in this order (``SOURCES``);
camera fields are merged one by one the same way (intrinsics as one unit, :meth:`NodeCamera.merged`), and the
merged camera's ``sources`` says where each came from (e.g. ``{"pitch_deg": "xmp", "intrinsics": "exif"}``):

1. ``positions``: a sidecar file the user supplies (:func:`read_positions`: CSV or GeoJSON; its columns below).
2. ``colmap``: a georegistered COLMAP text model (:mod:`peng_geo.graph.colmap_model`; read by the image builder).
3. ``mapillary``: the JSON that mapillary_tools writes into EXIF ImageDescription: ``MAPLatitude``/``MAPLongitude``,
   ``MAPCaptureTime`` (``YYYY_MM_DD_HH_MM_SS_fff``, UTC), ``MAPCompassHeading`` (``TrueHeading``, else
   ``MagneticHeading``), ``MAPSequenceUUID`` (images of one sequence form one capture sequence).
4. ``exif``: GPS IFD (GPSLatitude/Ref, GPSLongitude/Ref as degree/minute/second rationals or one decimal value,
   GPSImgDirection/Ref with ``T`` true or ``M`` magnetic north, GPSAltitude/Ref with ref 1 below sea level),
   DateTimeOriginal + SubSecTimeOriginal + OffsetTimeOriginal, then DateTime (IFD0), then the GPS UTC date/time
   stamp. Intrinsics from the Exif IFD: FocalLengthIn35mmFilm -> a horizontal FOV (:func:`hfov_from_35mm_deg`), else
   FocalLength with FocalPlaneX/YResolution and FocalPlaneResolutionUnit -> fx, fy in pixels (scaled when the image
   was resized after capture: ExifImageWidth/Height differ from its size), principal point at the image centre.
   Focal tags that are absent, zero or not numbers give no intrinsics (cameras write 0 for "unknown").
5. ``xmp``: the XMP packet where phones, 360 cameras and drones put what EXIF lacks: ``GPano:PoseHeadingDegrees``,
   ``GPano:PosePitchDegrees``, ``GPano:PoseRollDegrees``, ``GPano:FirstPhotoDate``; ``drone-dji:GpsLatitude``/
   ``GpsLongitude`` (and DJI's ``GpsLongtitude`` spelling), ``drone-dji:GimbalYawDegree`` then ``FlightYawDegree``,
   ``drone-dji:GimbalPitchDegree`` (0 horizontal, -90 straight down: our sign), ``GimbalRollDegree``,
   ``RelativeAltitude`` (metres above the take-off point: the height) and ``AbsoluteAltitude``; Pix4D ``Camera:Yaw``
   and ``Camera:Pitch`` (Pix4D's pitch is 0 looking straight down and 90 looking forward, so ours is Camera:Pitch -
   90; Pix4D's ``Camera:Roll`` is left out: its sign for a forward-looking camera is not documented);
   ``exif:GPSLatitude``/``GPSLongitude`` (``DD,MM.mmN``), ``exif:GPSImgDirection``, ``exif:DateTimeOriginal``,
   ``photoshop:DateCreated``, ``xmp:CreateDate`` (ISO 8601). XMP headings are taken as true north. Rolls (GPano,
   DJI) are taken in the aircraft convention, positive with the camera's right side down, which is
   :func:`peng_geo.imagery.camera_rotation`'s.

Sidecar columns (CSV header names or GeoJSON properties, case-insensitive; the first alias present is used; an empty
cell is "not given"):

=============  =====================================  ======================================================
column         aliases                                meaning
=============  =====================================  ======================================================
file           file, filename, file_name, name,       the image: a path relative to the image folder, or a
               image, path                            file name unique in it (required)
lat, lon       lat, latitude; lon, lng, long,         WGS84 degrees (required; GeoJSON: the Point geometry)
               longitude
heading        heading, heading_deg, compass_angle,   camera heading, degrees clockwise from true north
               compass, yaw, bearing
time           time, timestamp, datetime,             ISO 8601 / EXIF style, or POSIX seconds (numbers above
               captured_at, capture_time              1e11 are milliseconds, as Mapillary's ``captured_at``)
sequence       sequence, sequence_id, sequence_uuid   capture-sequence id
pitch          pitch, pitch_deg                       degrees in [-90, 90], positive looking up
roll           roll, roll_deg                         degrees in [-180, 180], positive clockwise as the camera
                                                      sees it (its right side down)
attitude_sigma attitude_sigma, attitude_sigma_deg,    1-sigma of pitch and roll, degrees (> 0): the bundle
               tilt_sigma_deg                         adjustment holds the tilt with it (else the graph's, else
                                                      the compass's sigma)
height_m       height_m, height, camera_height_m      the camera centre's height above the local ground, metres
                                                      (``height`` is refused next to a ``width`` column: an
                                                      image size is not a camera height)
altitude       alt, altitude, altitude_m              metres above sea level / the ellipsoid (GeoJSON: also a
                                                      third Point coordinate); made into a height by the builder
fx, fy, cx, cy fx; fy; cx; cy                         pixels of the image itself (its width and height are read
                                                      from the file), OpenCV convention (the top-left pixel's
                                                      centre is 0, 0); all four or none
fov            fov, hfov, hfov_deg, fov_deg           horizontal field of view, degrees in [1, 180)
focal_35mm     focal_35mm, focal_length_35mm          35 mm equivalent focal length, mm (36 mm across the
                                                      image's long side)
k1, k2         k1; k2                                 OpenCV radial distortion, with one of the intrinsics
=============  =====================================  ======================================================

Of the intrinsics, fx/fy/cx/cy win over fov, which wins over focal_35mm. A bad value (not a finite number, out of
range, partial intrinsics) raises GraphFormatError naming the file, row and column.

Pitch is positive looking up, roll positive clockwise as the camera sees it, in degrees; ``height_m`` is metres above
the local ground, ``altitude_m`` metres above sea level (or the ellipsoid: whatever the source uses; the builder only
takes differences of altitudes). Turning altitudes into heights needs the whole build and is done by the builder
(:mod:`peng_geo.graph.images`).

Times with an offset (or UTC by definition: Mapillary, GPS stamps, ``Z``) are converted to UTC seconds; times without
one are compared as they are (one camera's clock is consistent with itself). Malformed values raise
``GraphFormatError`` naming the file and the field; a source that is simply absent gives nothing.
"""
from __future__ import annotations

import csv
import io
import json
import math
import re
from dataclasses import dataclass, field, replace
from datetime import datetime, timedelta, timezone
from pathlib import Path
from xml.etree import ElementTree as ET

from PIL import Image

from peng_geo.errors import GraphFormatError
from peng_geo.fileio import relative_inside, resolve_inside
from peng_geo.graph.camera import NodeCamera

SOURCES = ("positions", "colmap", "mapillary", "exif", "xmp")

_GPS_IFD, _EXIF_IFD = 0x8825, 0x8769
_GPS_LAT_REF, _GPS_LAT, _GPS_LON_REF, _GPS_LON = 1, 2, 3, 4
_GPS_TIME, _GPS_DATE, _GPS_DIR_REF, _GPS_DIR = 7, 29, 16, 17
_GPS_ALT_REF, _GPS_ALT = 5, 6
_FOCAL_LENGTH, _FOCAL_35MM, _EXIF_WIDTH, _EXIF_HEIGHT = 0x920A, 0xA405, 0xA002, 0xA003
_FOCAL_PLANE_XRES, _FOCAL_PLANE_YRES, _FOCAL_PLANE_UNIT = 0xA20E, 0xA20F, 0xA210
#: FocalPlaneResolutionUnit -> millimetres per unit (2, 3: EXIF; 4, 5: TIFF/EP). EXIF's default when absent is 2.
_FOCAL_PLANE_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 1e-3}
_IMAGE_DESCRIPTION, _DATETIME, _XMP_TAG, _DATETIME_ORIGINAL = 0x010E, 0x0132, 700, 0x9003
_OFFSET_TIME, _OFFSET_TIME_ORIGINAL = 0x9010, 0x9011
_SUBSEC_TIME, _SUBSEC_TIME_ORIGINAL = 0x9290, 0x9291
_TIMESTAMP = re.compile(r"(\d{4})[:\-_](\d{2})[:\-_](\d{2})[ T_](\d{2})[:_](\d{2})[:_](\d{2})(?:[._](\d+))?"
                        r"\s*(Z|[+-]\d{2}:?\d{2})?\s*$")
_OFFSET = re.compile(r"([+-])(\d{2}):?(\d{2})")
_MAX_XMP_BYTES = 1 << 20


@dataclass(frozen=True)
class Lens:
    """Intrinsics as a sidecar row gives them, before the image's size is known (:func:`with_image_size` resolves
    them): pixel focal lengths and principal point (all four), else a horizontal FOV (degrees), else a 35 mm
    equivalent focal length (mm); ``k1``, ``k2`` OpenCV radial distortion."""

    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    hfov_deg: float | None = None
    focal_35mm: float | None = None
    k1: float = 0.0
    k2: float = 0.0
    where: str = field(default="", compare=False)   # "pos.csv: line 3: a.jpg": for errors found at resolution

    def __post_init__(self) -> None:
        if self.fx is None and self.hfov_deg is None and self.focal_35mm is None:
            raise GraphFormatError(f"{self.where}: a lens needs fx, fy, cx, cy, or hfov_deg, or focal_35mm")

    def camera(self, width: int, height: int, source: str) -> NodeCamera:
        """The NodeCamera intrinsics of an image of ``width`` x ``height`` pixels (``source`` names the origin)."""
        k = {"k1": self.k1, "k2": self.k2}
        if self.fx is not None:
            for name, value, size in (("cx", self.cx, width), ("cy", self.cy, height)):
                # Outside the image is almost surely a unit mistake (millimetres, or normalised by the size).
                if not -0.5 <= value <= size - 0.5:
                    raise GraphFormatError(f"{self.where}: {name}={value:g} lies outside the image (its edges are "
                                           f"at -0.5 and {size - 0.5:g} pixels); fx, fy, cx, cy are pixels of the "
                                           "image itself")
            return NodeCamera(fx=self.fx, fy=self.fy, cx=self.cx, cy=self.cy, width=width, height=height, **k,
                              sources={"intrinsics": source})
        hfov = self.hfov_deg if self.hfov_deg is not None else hfov_from_35mm_deg(self.focal_35mm, width, height)
        if not 1.0 <= hfov < 180.0:
            raise GraphFormatError(f"{self.where}: focal_35mm={self.focal_35mm:g} mm gives a horizontal FOV of "
                                   f"{hfov:.3g} degrees, outside [1, 180)")
        return NodeCamera(hfov_deg=hfov, **k, sources={"intrinsics": source})


@dataclass(frozen=True)
class Capture:
    """Capture metadata from one source (or merged); ``None`` where the source says nothing."""

    lat: float | None = None
    lon: float | None = None
    time_s: float | None = None       # seconds; POSIX time when the offset is known
    heading_deg: float | None = None  # compass heading of the camera, degrees clockwise from ``heading_ref`` north
    heading_ref: str | None = None    # "T" (true) or "M" (magnetic)
    sequence: str | None = None       # a capture-sequence id (Mapillary's MAPSequenceUUID, a sidecar column)
    camera: NodeCamera | None = None  # pitch, roll, height, intrinsics; ``camera.sources`` names this source
    altitude_m: float | None = None   # camera altitude, metres above sea level (or the ellipsoid)
    lens: Lens | None = None          # a sidecar's intrinsics until the image's size is known (with_image_size)


@dataclass(frozen=True)
class Merged:
    """The merged capture metadata of one image and, per field group, the source it came from."""

    capture: Capture
    sources: dict[str, str]           # {"position": "exif", "time": "mapillary", "pitch_deg": "xmp", ...}


_GROUPS = {"position": ("lat", "lon"), "time": ("time_s",), "heading": ("heading_deg", "heading_ref"),
           "sequence": ("sequence",), "altitude": ("altitude_m",)}


def merge(captures: dict[str, Capture]) -> Merged:
    """Per field group, take the first source in ``SOURCES`` order that has it; cameras field by field the same way
    (their sources join ``Merged.sources``: ``pitch_deg``, ``roll_deg``, ``height_m``, ``intrinsics``). Sidecar
    ``lens`` entries must have been resolved (:func:`with_image_size`) first."""
    values: dict[str, object] = {}
    sources: dict[str, str] = {}
    for group, names in _GROUPS.items():
        for source in SOURCES:
            cap = captures.get(source)
            if cap is not None and getattr(cap, names[0]) is not None:
                values.update({n: getattr(cap, n) for n in names})
                sources[group] = source
                break
    camera = None
    for source in SOURCES:
        cap = captures.get(source)
        if cap is not None and cap.camera is not None:
            camera = cap.camera if camera is None else camera.merged(cap.camera)
    if camera is not None and not camera.is_empty:
        values["camera"] = camera
        sources.update(camera.sources)
    return Merged(Capture(**values), sources)


def with_image_size(cap: Capture, width: int, height: int) -> Capture:
    """``cap`` with its sidecar ``lens`` made into camera intrinsics for an image of ``width`` x ``height`` pixels
    (a 35 mm equivalent focal length needs the image's aspect, pixel intrinsics the size they refer to)."""
    if cap.lens is None:
        return cap
    lens_camera = cap.lens.camera(width, height, "positions")
    camera = lens_camera if cap.camera is None else cap.camera.merged(lens_camera)
    return replace(cap, camera=camera, lens=None)


def hfov_from_35mm_deg(focal_35mm: float, width: int, height: int) -> float:
    """Horizontal field of view (degrees) of a ``width`` x ``height`` pixel image from its 35 mm equivalent focal
    length (mm). The 36 mm width of the 35 mm frame is matched to the image's long side (the usual reading of EXIF
    FocalLengthIn35mmFilm), so a landscape image spans 36 mm and a portrait one 36 * width / height mm across."""
    across_mm = 36.0 * width / max(width, height)
    return math.degrees(2.0 * math.atan(across_mm / 2.0 / focal_35mm))


# ---------------------------------------------------------------------------------------------- values
def _text(value) -> str | None:
    if value is None:
        return None
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    return str(value).strip("\x00 ").strip() or None


def parse_timestamp(stamp: str | None, subsec: str | None = None, offset: str | None = None) -> float | None:
    """'YYYY:MM:DD HH:MM:SS' (also '-', '_' or 'T' separated, optional fraction and offset) -> seconds, or None
    when unparseable. ``subsec`` digits and an ``offset`` ('+02:00') override those in the stamp."""
    m = _TIMESTAMP.match(stamp or "")
    if not m:
        return None
    try:
        t = datetime(*(int(g) for g in m.groups()[:6]), tzinfo=timezone.utc)
    except ValueError:  # e.g. the all-zero date some cameras write when their clock is unset
        return None
    seconds = t.timestamp()
    fraction = subsec if subsec and subsec.isdigit() else m.group(7)
    if fraction:
        seconds += int(fraction) / 10 ** len(fraction)
    zone = offset or m.group(8)
    om = _OFFSET.fullmatch(zone or "")
    if om:
        sign = 1 if om.group(1) == "+" else -1
        seconds -= sign * timedelta(hours=int(om.group(2)), minutes=int(om.group(3))).total_seconds()
    return seconds


def _number(value, what: str, path: Path) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        raise GraphFormatError(f"{path}: {what} {value!r} is not a number") from None
    if not math.isfinite(x):
        raise GraphFormatError(f"{path}: {what} {value!r} is not a finite number")
    return x


def _position(lat: float, lon: float, what: str, path: Path) -> tuple[float | None, float | None]:
    """Range-checked (lat, lon); (None, None) for the 0, 0 some phones write before the first GPS fix."""
    if lat == 0.0 and lon == 0.0:
        return None, None
    if abs(lat) > 90 or abs(lon) > 180:
        raise GraphFormatError(f"{path}: {what} position lat={lat}, lon={lon} is out of range")
    return lat, lon


def _heading(value, ref: str | None, what: str, path: Path) -> tuple[float | None, str | None]:
    if value is None or (isinstance(value, str) and not value.strip()):
        return None, None
    return _number(value, what, path) % 360.0, ref


# ---------------------------------------------------------------------------------------------- EXIF
def _degrees(value, ref, what: str, path: Path) -> float:
    """EXIF degree/minute/second rationals (or one decimal value) and N/S/E/W ref -> signed decimal degrees."""
    parts = value if isinstance(value, (tuple, list)) else (value,)
    try:
        nums = [float(p) for p in parts]
    except (TypeError, ValueError, ZeroDivisionError):
        raise GraphFormatError(f"{path}: EXIF {what} {value!r} is not a number of degrees") from None
    if not 1 <= len(nums) <= 3 or not all(math.isfinite(x) for x in nums):
        raise GraphFormatError(f"{path}: EXIF {what} {value!r} is not degrees/minutes/seconds")
    deg = sum(x / 60.0 ** k for k, x in enumerate(nums))
    return -deg if _text(ref) in ("S", "W") else deg


def _gps_time(gps) -> float | None:
    """GPSDateStamp + GPSTimeStamp (UTC) -> seconds, the fallback when no camera clock time is recorded."""
    date, hms = _text(gps.get(_GPS_DATE)), gps.get(_GPS_TIME)
    if not date or not isinstance(hms, (tuple, list)) or len(hms) != 3:
        return None
    try:
        h, mi, s = (float(x) for x in hms)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    base = parse_timestamp(f"{date} 00:00:00")
    return None if base is None or not math.isfinite(h + mi + s) else base + 3600 * h + 60 * mi + s


def read_exif(exif: Image.Exif, path: Path, size: tuple[int, int] | None = None) -> Capture:
    """Position, altitude, time and heading from the EXIF GPS and Exif IFDs; with the image's ``size`` (width,
    height in pixels, as stored) also its intrinsics (see the module docstring)."""
    gps, exif_ifd = exif.get_ifd(_GPS_IFD), exif.get_ifd(_EXIF_IFD)
    lat = lon = None
    if gps.get(_GPS_LAT) is not None and gps.get(_GPS_LON) is not None:
        lat, lon = _position(_degrees(gps[_GPS_LAT], gps.get(_GPS_LAT_REF), "GPSLatitude", path),
                             _degrees(gps[_GPS_LON], gps.get(_GPS_LON_REF), "GPSLongitude", path), "EXIF GPS", path)
    time_s = parse_timestamp(_text(exif_ifd.get(_DATETIME_ORIGINAL)), _text(exif_ifd.get(_SUBSEC_TIME_ORIGINAL)),
                             _text(exif_ifd.get(_OFFSET_TIME_ORIGINAL)))
    if time_s is None:
        time_s = parse_timestamp(_text(exif.get(_DATETIME)), _text(exif_ifd.get(_SUBSEC_TIME)),
                                 _text(exif_ifd.get(_OFFSET_TIME)))
    if time_s is None:
        time_s = _gps_time(gps)
    heading, ref = _exif_heading(gps)
    camera = _exif_intrinsics(exif_ifd, *size) if size is not None else None
    return Capture(lat=lat, lon=lon, time_s=time_s, heading_deg=heading, heading_ref=ref, camera=camera,
                   altitude_m=_exif_altitude(gps))


def _positive(value) -> float | None:
    """A positive finite EXIF number, else None (absent, 0 for "unknown", a 0/0 rational, text)."""
    try:
        x = float(value) if value is not None else math.nan
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return x if math.isfinite(x) and x > 0 else None


def _exif_intrinsics(exif_ifd, width: int, height: int) -> NodeCamera | None:
    """FocalLengthIn35mmFilm -> hfov; else FocalLength + focal-plane resolution -> fx, fy pixels; else None."""
    f35 = _positive(exif_ifd.get(_FOCAL_35MM))
    if f35 is not None:
        hfov = hfov_from_35mm_deg(f35, width, height)
        if 1.0 <= hfov < 180.0:
            return NodeCamera(hfov_deg=hfov, sources={"intrinsics": "exif"})
    focal = _exif_focal_pixels(exif_ifd, width, height)
    if focal is None:
        return None
    # No principal point in EXIF: the image centre (OpenCV pixel centres, as solvers.Camera.from_fov).
    return NodeCamera(fx=focal[0], fy=focal[1], cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=width,
                      height=height, sources={"intrinsics": "exif"})


def _exif_focal_pixels(exif_ifd, width: int, height: int) -> tuple[float, float] | None:
    """FocalLength (mm) x FocalPlaneX/YResolution (pixels per unit) / unit (mm) -> (fx, fy) pixels of this image."""
    focal_mm, xres = _positive(exif_ifd.get(_FOCAL_LENGTH)), _positive(exif_ifd.get(_FOCAL_PLANE_XRES))
    if focal_mm is None or xres is None:
        return None
    yres = _positive(exif_ifd.get(_FOCAL_PLANE_YRES)) or xres
    unit = _positive(exif_ifd.get(_FOCAL_PLANE_UNIT))
    mm_per_unit = _FOCAL_PLANE_UNIT_MM.get(2 if unit is None else int(unit))
    if mm_per_unit is None:  # 1 = "no absolute unit": the resolution says nothing about pixels per millimetre
        return None
    fx, fy = focal_mm * xres / mm_per_unit, focal_mm * yres / mm_per_unit
    # The focal-plane resolution refers to the image as the camera wrote it (ExifImageWidth x ExifImageHeight); an
    # image resized since (an export, an upload) keeps the tags, so scale to the pixels actually stored.
    exif_w, exif_h = _positive(exif_ifd.get(_EXIF_WIDTH)), _positive(exif_ifd.get(_EXIF_HEIGHT))
    sx = width / exif_w if exif_w else 1.0
    sy = height / exif_h if exif_h else sx
    return fx * sx, fy * sy


def _exif_altitude(gps) -> float | None:
    """GPSAltitude (metres) signed by GPSAltitudeRef (1: below sea level), or None when absent or not a number."""
    raw = gps.get(_GPS_ALT)
    try:
        alt = float(raw) if raw is not None else math.nan
    except (TypeError, ValueError, ZeroDivisionError):
        alt = math.nan
    if not math.isfinite(alt):
        return None
    ref = gps.get(_GPS_ALT_REF)
    if isinstance(ref, (bytes, bytearray)):  # Pillow gives BYTE tags as bytes, SHORT ones as int
        ref = ref[0] if ref else 0
    elif isinstance(ref, (tuple, list)):
        ref = ref[0] if ref else 0
    return -alt if ref == 1 else alt


def _exif_heading(gps) -> tuple[float | None, str | None]:
    raw = gps.get(_GPS_DIR)
    try:
        heading = float(raw) if raw is not None else math.nan
    except (TypeError, ValueError, ZeroDivisionError):
        heading = math.nan
    if not math.isfinite(heading):  # absent, or a 0/0 rational as some phones write without a compass fix
        return None, None
    return heading % 360.0, "M" if _text(gps.get(_GPS_DIR_REF)) == "M" else "T"


# ---------------------------------------------------------------------------------------------- Mapillary
def read_mapillary(exif: Image.Exif, path: Path) -> Capture:
    """The mapillary_tools JSON in EXIF ImageDescription; nothing when the description is not such JSON."""
    text = _text(exif.get(_IMAGE_DESCRIPTION))
    if not text or not text.startswith("{"):
        return Capture()
    try:
        doc = json.loads(text)
    except json.JSONDecodeError:
        return Capture()  # a free-text description that happens to start with "{"
    if not isinstance(doc, dict) or not any(str(k).startswith("MAP") for k in doc):
        return Capture()
    lat = lon = None
    if doc.get("MAPLatitude") is not None and doc.get("MAPLongitude") is not None:
        lat, lon = _position(_number(doc["MAPLatitude"], "MAPLatitude", path),
                             _number(doc["MAPLongitude"], "MAPLongitude", path), "Mapillary", path)
    time_s = None
    if doc.get("MAPCaptureTime") is not None:
        time_s = parse_timestamp(str(doc["MAPCaptureTime"]))
        if time_s is None:
            raise GraphFormatError(f"{path}: MAPCaptureTime {doc['MAPCaptureTime']!r} is not a time "
                                   "(expected YYYY_MM_DD_HH_MM_SS_fff)")
    heading, ref = _mapillary_heading(doc.get("MAPCompassHeading"), path)
    seq = doc.get("MAPSequenceUUID")
    return Capture(lat=lat, lon=lon, time_s=time_s, heading_deg=heading, heading_ref=ref,
                   sequence=f"mapillary:{seq}" if seq not in (None, "") else None)


def _mapillary_heading(compass, path: Path) -> tuple[float | None, str | None]:
    if compass is None:
        return None, None
    if not isinstance(compass, dict):
        raise GraphFormatError(f"{path}: MAPCompassHeading {compass!r} must be an object with TrueHeading or "
                               "MagneticHeading")
    if compass.get("TrueHeading") is not None:
        return _heading(compass["TrueHeading"], "T", "MAPCompassHeading.TrueHeading", path)
    return _heading(compass.get("MagneticHeading"), "M", "MAPCompassHeading.MagneticHeading", path)


# ---------------------------------------------------------------------------------------------- XMP
_NS = {"GPano": "http://ns.google.com/photos/1.0/panorama/", "drone-dji": "http://www.dji.com/drone-dji/1.0/",
       "Camera": "http://pix4d.com/camera/1.0/", "exif": "http://ns.adobe.com/exif/1.0/",
       "photoshop": "http://ns.adobe.com/photoshop/1.0/", "xmp": "http://ns.adobe.com/xap/1.0/"}
_XMP_TIMES = (("exif", "DateTimeOriginal"), ("photoshop", "DateCreated"), ("xmp", "CreateDate"),
              ("GPano", "FirstPhotoDate"))
_XMP_HEADINGS = (("GPano", "PoseHeadingDegrees"), ("drone-dji", "GimbalYawDegree"), ("drone-dji", "FlightYawDegree"),
                 ("Camera", "Yaw"), ("exif", "GPSImgDirection"))
# (prefix, name, offset added to make our pitch: up positive, 0 horizontal). Pix4D's pitch is 0 at nadir, 90 forward
# (support.pix4d.com, "How are yaw, pitch, roll defined"); GPano and DJI's gimbal already use ours.
_XMP_PITCHES = (("GPano", "PosePitchDegrees", 0.0), ("drone-dji", "GimbalPitchDegree", 0.0),
                ("Camera", "Pitch", -90.0))
_XMP_ROLLS = (("GPano", "PoseRollDegrees"), ("drone-dji", "GimbalRollDegree"))


def xmp_packet(img: Image.Image) -> bytes | None:
    """The raw XMP packet of an opened image (JPEG/WebP ``info['xmp']``, PNG iTXt, TIFF tag 700), or None."""
    for key in ("xmp", "XML:com.adobe.xmp"):
        if img.info.get(key):
            raw = img.info[key]
            return raw.encode("utf-8") if isinstance(raw, str) else bytes(raw)
    raw = getattr(img, "tag_v2", {}).get(_XMP_TAG) if hasattr(img, "tag_v2") else None
    return bytes(raw) if isinstance(raw, (bytes, bytearray)) else None


def xmp_properties(packet: bytes, path: Path) -> dict[tuple[str, str], str]:
    """{(prefix, name): value} for the namespaces in ``_NS``, from attributes and simple elements anywhere."""
    if len(packet) > _MAX_XMP_BYTES:
        raise GraphFormatError(f"{path}: the XMP packet is {len(packet)} bytes, more than any capture metadata needs")
    start, end = packet.find(b"<x:xmpmeta"), packet.rfind(b"</x:xmpmeta>")
    body = packet[start:end + len(b"</x:xmpmeta>")] if start >= 0 and end > start else packet.strip(b"\x00 \n")
    try:
        root = ET.fromstring(body)
    except ET.ParseError as exc:
        raise GraphFormatError(f"{path}: malformed XMP packet ({exc})") from None
    by_uri = {uri.rstrip("/"): prefix for prefix, uri in _NS.items()}
    props: dict[tuple[str, str], str] = {}
    for elem in root.iter():
        for key, value in [(elem.tag, elem.text)] + list(elem.attrib.items()):
            if not isinstance(key, str) or not key.startswith("{") or value is None or not value.strip():
                continue
            uri, name = key[1:].split("}", 1)
            prefix = by_uri.get(uri.rstrip("/"))
            if prefix is not None:
                props.setdefault((prefix, name), value.strip())
    return props


def read_xmp(img: Image.Image, path: Path) -> Capture:
    """Position, time and heading from the image's XMP packet (see the module docstring for the properties)."""
    packet = xmp_packet(img)
    if not packet:
        return Capture()
    props = xmp_properties(packet, path)
    lat, lon = _xmp_position(props, path)
    time_s = next((t for t in (parse_timestamp(props.get(k)) for k in _XMP_TIMES) if t is not None), None)
    key = next((k for k in _XMP_HEADINGS if k in props), None)
    heading, ref = _heading(props[key], "T", f"XMP {key[0]}:{key[1]}", path) if key else (None, None)
    absolute = _xmp_number(props, ("drone-dji", "AbsoluteAltitude"), path)
    return Capture(lat=lat, lon=lon, time_s=time_s, heading_deg=heading, heading_ref=ref,
                   camera=_xmp_camera(props, path), altitude_m=absolute)


def _xmp_number(props: dict[tuple[str, str], str], key: tuple[str, str], path: Path) -> float | None:
    return _number(props[key], f"XMP {key[0]}:{key[1]}", path) if key in props else None


def _xmp_camera(props: dict[tuple[str, str], str], path: Path) -> NodeCamera | None:
    """Pitch, roll (degrees) and height (DJI RelativeAltitude, metres above take-off) from XMP, or None."""
    values: dict[str, float] = {}
    pitch_key = next((k for k in _XMP_PITCHES if k[:2] in props), None)
    if pitch_key is not None:
        prefix, name, offset = pitch_key
        raw = _in_range(_xmp_number(props, (prefix, name), path), -90.0 - offset, 90.0 - offset,
                        f"XMP {prefix}:{name}", path)
        values["pitch_deg"] = raw + offset
    roll_key = next((k for k in _XMP_ROLLS if k in props), None)
    if roll_key is not None:
        values["roll_deg"] = _in_range(_xmp_number(props, roll_key, path), -180.0, 180.0,
                                       f"XMP {roll_key[0]}:{roll_key[1]}", path)
    height = _xmp_number(props, ("drone-dji", "RelativeAltitude"), path)
    if height is not None:
        values["height_m"] = height
    if not values:
        return None
    return NodeCamera(**values, sources={name: "xmp" for name in values})


def _in_range(value: float, low: float, high: float, what: str, path: Path) -> float:
    if not low <= value <= high:
        raise GraphFormatError(f"{path}: {what} {value:g} is outside [{low:g}, {high:g}] degrees")
    return value


def _xmp_position(props: dict[tuple[str, str], str], path: Path) -> tuple[float | None, float | None]:
    lon_text = props.get(("drone-dji", "GpsLongitude")) or props.get(("drone-dji", "GpsLongtitude"))
    if props.get(("drone-dji", "GpsLatitude")) and lon_text:
        return _position(_number(props[("drone-dji", "GpsLatitude")], "XMP drone-dji:GpsLatitude", path),
                         _number(lon_text, "XMP drone-dji:GpsLongitude", path), "XMP", path)
    if props.get(("exif", "GPSLatitude")) and props.get(("exif", "GPSLongitude")):
        return _position(_xmp_coordinate(props[("exif", "GPSLatitude")], "exif:GPSLatitude", path),
                         _xmp_coordinate(props[("exif", "GPSLongitude")], "exif:GPSLongitude", path), "XMP", path)
    return None, None


def _xmp_coordinate(text: str, what: str, path: Path) -> float:
    """XMP's 'DDD,MM,SSk' or 'DDD,MM.mmk' (k = N, S, E or W) -> signed decimal degrees."""
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)(?:,(\d+(?:\.\d+)?))?(?:,(\d+(?:\.\d+)?))?\s*([NSEWnsew])\s*", text)
    if not m:
        raise GraphFormatError(f"{path}: XMP {what} {text!r} is not 'DDD,MM.mmN' degrees")
    deg = sum(float(g) / 60.0 ** k for k, g in enumerate(m.groups()[:3]) if g is not None)
    return -deg if m.group(4).upper() in "SW" else deg


# ---------------------------------------------------------------------------------------------- sidecar file
_COLUMNS = {"name": ("file", "filename", "file_name", "name", "image", "path"),
            "lat": ("lat", "latitude"), "lon": ("lon", "lng", "long", "longitude"),
            "heading": ("heading", "heading_deg", "compass_angle", "compass", "yaw", "bearing"),
            "time": ("time", "timestamp", "datetime", "captured_at", "capture_time"),
            "sequence": ("sequence", "sequence_id", "sequence_uuid"),
            "pitch": ("pitch", "pitch_deg"), "roll": ("roll", "roll_deg"),
            "attitude_sigma": ("attitude_sigma", "attitude_sigma_deg", "tilt_sigma_deg"),
            "height_m": ("height_m", "height", "camera_height_m"), "altitude": ("alt", "altitude", "altitude_m"),
            "fx": ("fx",), "fy": ("fy",), "cx": ("cx",), "cy": ("cy",),
            "fov": ("fov", "hfov", "hfov_deg", "fov_deg"), "focal_35mm": ("focal_35mm", "focal_length_35mm"),
            "k1": ("k1",), "k2": ("k2",)}
#: Camera columns: a check every value must pass, and what it says when one does not (ranges as in NodeCamera; the
#: height and altitude bounds are loose on purpose: they catch unit mix-ups such as millimetres, nothing more).
_CHECKS = {"pitch": (lambda x: -90.0 <= x <= 90.0, "in [-90, 90] degrees (positive looking up)"),
           "roll": (lambda x: -180.0 <= x <= 180.0, "in [-180, 180] degrees"),
           "attitude_sigma": (lambda x: 0.0 < x <= 90.0, "in (0, 90] degrees"),
           "height_m": (lambda x: -1000.0 <= x <= 10000.0, "metres in [-1000, 10000]"),
           "altitude": (lambda x: -1000.0 <= x <= 10000.0, "metres in [-1000, 10000]"),
           "fx": (lambda x: x > 0, "a positive number of pixels"),
           "fy": (lambda x: x > 0, "a positive number of pixels"),
           "cx": (lambda x: True, "pixels"), "cy": (lambda x: True, "pixels"),
           "fov": (lambda x: 1.0 <= x < 180.0, "in [1, 180) degrees"),
           "focal_35mm": (lambda x: x > 0, "a positive number of millimetres"),
           "k1": (lambda x: True, ""), "k2": (lambda x: True, "")}


def read_positions(path: str | Path, folder: str | Path | None = None) -> dict[str, Capture]:
    """A sidecar of image positions: CSV with a header row, or GeoJSON Point features. Keys are the file names as
    written (paths relative to the image folder, or bare names). Columns / properties: see the module docstring
    (file name, lat, lon required; heading, time, sequence, pitch, roll, height_m, altitude, fx/fy/cx/cy, fov,
    focal_35mm, k1, k2 optional). Intrinsics stay in ``Capture.lens`` until the image's size is known
    (:func:`with_image_size`). Raises GraphFormatError naming the file, row and column.

    ``folder``: the image folder the names are relative to. Given, every name must lie inside it
    (:func:`peng_geo.fileio.resolve_inside`: an absolute path elsewhere or a ``..`` climbing out raises
    ``OutsidePathError`` naming the file, row and path, unless outside paths are allowed) and keys are the names
    normalised relative to it (``./a/../b.jpg`` and ``<folder>/b.jpg`` -> ``b.jpg``)."""
    path = Path(path)
    if not path.is_file():
        raise GraphFormatError(f"{path}: positions file not found", cli_hint="check --positions")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise GraphFormatError(f"{path}: positions file is not UTF-8 text ({exc})") from None
    rows = _geojson_rows(text, path) if text.lstrip().startswith("{") else _csv_rows(text, path)
    out: dict[str, Capture] = {}
    for where, row in rows:
        name, cap = _row_capture(row, f"{path}: {where}")
        if folder is not None:
            name = _confined_name(Path(folder), name, f"{path}: {where}: file")
        if name in out:
            raise GraphFormatError(f"{path}: {where}: {name!r} is listed twice")
        out[name] = cap
    if not out:
        raise GraphFormatError(f"{path}: the positions file lists no images")
    return out


def _confined_name(folder: Path, name: str, what: str) -> str:
    """``name`` checked to lie inside ``folder`` and made relative to it (kept as written where an allowed outside
    path cannot be: it then matches no image of the folder, and is counted as unmatched)."""
    rel = relative_inside(folder, resolve_inside(folder, name, what=what))
    return name if rel is None else rel


def _csv_rows(text: str, path: Path) -> list[tuple[str, dict[str, str]]]:
    header = text.splitlines()[0] if text.strip() else ""
    delimiter = max((",", ";", "\t"), key=header.count)
    reader = csv.DictReader(io.StringIO(text), delimiter=delimiter)
    fields_ = {(f or "").strip().lower(): f for f in reader.fieldnames or []}
    missing = [c for c in ("name", "lat", "lon") if not any(a in fields_ for a in _COLUMNS[c])]
    if missing:
        raise GraphFormatError(f"{path}: CSV header {header!r} lacks a column for {', '.join(missing)} "
                               f"(accepted: {'; '.join('/'.join(_COLUMNS[c]) for c in missing)})")
    rows = []
    for k, raw in enumerate(reader, start=2):
        row = {key: (raw.get(orig) or "").strip() for key, orig in fields_.items()}
        if any(row.values()):
            rows.append((f"line {k}", row))
    return rows


def _geojson_rows(text: str, path: Path) -> list[tuple[str, dict[str, object]]]:
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise GraphFormatError(f"{path}: not valid JSON ({exc})") from None
    features = doc.get("features") if isinstance(doc, dict) else None
    if not isinstance(features, list):
        raise GraphFormatError(f"{path}: expected a GeoJSON FeatureCollection with a 'features' list")
    rows = []
    for k, feat in enumerate(features):
        geom = feat.get("geometry") if isinstance(feat, dict) else None
        coords = geom.get("coordinates") if isinstance(geom, dict) and geom.get("type") == "Point" else None
        if not isinstance(coords, list) or len(coords) < 2:
            raise GraphFormatError(f"{path}: features[{k}] must have a Point geometry [lon, lat]")
        props = {str(key).lower(): v for key, v in (feat.get("properties") or {}).items()}
        row = {**props, "lon": coords[0], "lat": coords[1]}
        if len(coords) >= 3 and not any(a in props for a in _COLUMNS["altitude"]):
            row["altitude"] = coords[2]   # GeoJSON's optional third coordinate is the altitude
        rows.append((f"features[{k}]", row))
    return rows


def _pick(row: dict, column: str):
    return _pick_named(row, column)[1]


def _pick_named(row: dict, column: str) -> tuple[str, object]:
    """(the alias found, its value) for the first alias of ``column`` with a value, else (column, None)."""
    return next(((a, row[a]) for a in _COLUMNS[column] if row.get(a) not in (None, "")), (column, None))


def _row_capture(row: dict, where: str) -> tuple[str, Capture]:
    name = _pick(row, "name")
    if name is None:
        raise GraphFormatError(f"{where}: no file name (column {'/'.join(_COLUMNS['name'])})")
    lat_raw, lon_raw = _pick(row, "lat"), _pick(row, "lon")
    if lat_raw is None or lon_raw is None:
        raise GraphFormatError(f"{where}: {name}: lat and lon are required")
    here = Path(f"{where}: {name}")
    lat, lon = _position(_number(lat_raw, "lat", here), _number(lon_raw, "lon", here), "positions file", here)
    heading, ref = _heading(_pick(row, "heading"), "T", "heading", here)
    seq = _pick(row, "sequence")
    what = f"{where}: {name}"
    return str(name).replace("\\", "/"), Capture(lat=lat, lon=lon, time_s=_row_time(_pick(row, "time"), where),
                                                 heading_deg=heading, heading_ref=ref,
                                                 sequence=f"positions:{seq}" if seq is not None else None,
                                                 camera=_row_camera(row, what), lens=_row_lens(row, what),
                                                 altitude_m=_row_value(row, "altitude", what))


def _row_value(row: dict, column: str, where: str) -> float | None:
    """A camera column's value, checked against ``_CHECKS``; None when the row leaves it empty."""
    alias, raw = _pick_named(row, column)
    if raw is None:
        return None
    try:
        x = float(raw) if not isinstance(raw, bool) else math.nan
    except (TypeError, ValueError):
        raise GraphFormatError(f"{where}: column {alias!r}: {raw!r} is not a number") from None
    ok, expected = _CHECKS[column]
    if not math.isfinite(x):
        raise GraphFormatError(f"{where}: column {alias!r}: {raw!r} is not a finite number")
    if not ok(x):
        raise GraphFormatError(f"{where}: column {alias!r}: {x:g} is not {expected}")
    return x


def _row_camera(row: dict, where: str) -> NodeCamera | None:
    """Pitch, roll (and their sigma) and height of a sidecar row (intrinsics wait for the image size:
    :func:`_row_lens`)."""
    alias, _ = _pick_named(row, "height_m")
    if alias == "height" and row.get("width") not in (None, ""):
        raise GraphFormatError(f"{where}: columns 'width' and 'height' look like an image size, not a camera height; "
                               "name the camera's height above the ground 'height_m'")
    values = {f: v for f, v in (("pitch_deg", _row_value(row, "pitch", where)),
                                ("roll_deg", _row_value(row, "roll", where)),
                                ("attitude_sigma_deg", _row_value(row, "attitude_sigma", where)),
                                ("height_m", _row_value(row, "height_m", where))) if v is not None}
    return NodeCamera(**values, sources={f: "positions" for f in values}) if values else None


def _row_lens(row: dict, where: str) -> Lens | None:
    """The intrinsics of a sidecar row: fx, fy, cx, cy (all four), else fov, else focal_35mm; k1, k2 with them."""
    pixel = {c: _row_value(row, c, where) for c in ("fx", "fy", "cx", "cy")}
    missing = [c for c, v in pixel.items() if v is None]
    if 0 < len(missing) < 4:
        raise GraphFormatError(f"{where}: pixel intrinsics need all of fx, fy, cx, cy; column(s) {', '.join(missing)} "
                               "missing (or give fov or focal_35mm instead)")
    hfov, f35 = _row_value(row, "fov", where), _row_value(row, "focal_35mm", where)
    k1, k2 = _row_value(row, "k1", where) or 0.0, _row_value(row, "k2", where) or 0.0
    if missing and hfov is None and f35 is None:
        if k1 or k2:
            raise GraphFormatError(f"{where}: columns k1, k2 need intrinsics to distort: fx, fy, cx, cy, or fov, or "
                                   "focal_35mm")
        return None
    if not missing:
        return Lens(**pixel, k1=k1, k2=k2, where=where)
    return Lens(hfov_deg=hfov, focal_35mm=None if hfov is not None else f35, k1=k1, k2=k2, where=where)


def _row_time(value, where: str) -> float | None:
    if value is None:
        return None
    try:
        seconds = float(value)
    except (TypeError, ValueError):
        seconds = math.nan
        parsed = parse_timestamp(str(value))
        if parsed is not None:
            return parsed
    if not math.isfinite(seconds):
        raise GraphFormatError(f"{where}: time {value!r} is neither ISO 8601 nor POSIX seconds")
    return seconds / 1000.0 if seconds > 1e11 else seconds


__all__ = ["Capture", "Lens", "Merged", "SOURCES", "hfov_from_35mm_deg", "merge", "parse_timestamp", "read_exif",
           "read_mapillary", "read_positions", "read_xmp", "with_image_size", "xmp_packet", "xmp_properties"]
