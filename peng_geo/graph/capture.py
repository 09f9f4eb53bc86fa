"""Capture metadata of geotagged images: where (lat, lon), when (capture time), which way (compass heading) and which
capture sequence, read from several sources, each by one small reader. For every field the first source that has
it wins, in this order (``SOURCES``):

1. ``positions``: a sidecar file the user supplies (:func:`read_positions`: CSV or GeoJSON).
2. ``mapillary``: the JSON that mapillary_tools writes into EXIF ImageDescription: ``MAPLatitude``/``MAPLongitude``,
   ``MAPCaptureTime`` (``YYYY_MM_DD_HH_MM_SS_fff``, UTC), ``MAPCompassHeading`` (``TrueHeading``, else
   ``MagneticHeading``), ``MAPSequenceUUID`` (images of one sequence form one capture sequence).
3. ``exif``: GPS IFD (GPSLatitude/Ref, GPSLongitude/Ref as degree/minute/second rationals or one decimal value,
   GPSImgDirection/Ref with ``T`` true or ``M`` magnetic north), DateTimeOriginal + SubSecTimeOriginal +
   OffsetTimeOriginal, then DateTime (IFD0), then the GPS UTC date/time stamp.
4. ``xmp``: the XMP packet where phones, 360 cameras and drones put what EXIF lacks: ``GPano:PoseHeadingDegrees``,
   ``GPano:FirstPhotoDate``; ``drone-dji:GpsLatitude``/``GpsLongitude`` (and DJI's ``GpsLongtitude`` spelling),
   ``drone-dji:GimbalYawDegree`` then ``FlightYawDegree``; Pix4D ``Camera:Yaw``; ``exif:GPSLatitude``/
   ``GPSLongitude`` (``DD,MM.mmN``), ``exif:GPSImgDirection``, ``exif:DateTimeOriginal``,
   ``photoshop:DateCreated``, ``xmp:CreateDate`` (ISO 8601). XMP headings are taken as true north.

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
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path
from xml.etree import ElementTree as ET

from PIL import Image

from peng_geo.errors import GraphFormatError

SOURCES = ("positions", "mapillary", "exif", "xmp")

_GPS_IFD, _EXIF_IFD = 0x8825, 0x8769
_GPS_LAT_REF, _GPS_LAT, _GPS_LON_REF, _GPS_LON = 1, 2, 3, 4
_GPS_TIME, _GPS_DATE, _GPS_DIR_REF, _GPS_DIR = 7, 29, 16, 17
_IMAGE_DESCRIPTION, _DATETIME, _XMP_TAG, _DATETIME_ORIGINAL = 0x010E, 0x0132, 700, 0x9003
_OFFSET_TIME, _OFFSET_TIME_ORIGINAL = 0x9010, 0x9011
_SUBSEC_TIME, _SUBSEC_TIME_ORIGINAL = 0x9290, 0x9291
_TIMESTAMP = re.compile(r"(\d{4})[:\-_](\d{2})[:\-_](\d{2})[ T_](\d{2})[:_](\d{2})[:_](\d{2})(?:[._](\d+))?"
                        r"\s*(Z|[+-]\d{2}:?\d{2})?\s*$")
_OFFSET = re.compile(r"([+-])(\d{2}):?(\d{2})")
_MAX_XMP_BYTES = 1 << 20


@dataclass(frozen=True)
class Capture:
    """Capture metadata from one source (or merged); ``None`` where the source says nothing."""

    lat: float | None = None
    lon: float | None = None
    time_s: float | None = None       # seconds; POSIX time when the offset is known
    heading_deg: float | None = None  # compass heading of the camera, degrees clockwise from ``heading_ref`` north
    heading_ref: str | None = None    # "T" (true) or "M" (magnetic)
    sequence: str | None = None       # a capture-sequence id (Mapillary's MAPSequenceUUID, a sidecar column)


@dataclass(frozen=True)
class Merged:
    """The merged capture metadata of one image and, per field group, the source it came from."""

    capture: Capture
    sources: dict[str, str]           # {"position": "exif", "time": "mapillary", ...} for the groups found


_GROUPS = {"position": ("lat", "lon"), "time": ("time_s",), "heading": ("heading_deg", "heading_ref"),
           "sequence": ("sequence",)}


def merge(captures: dict[str, Capture]) -> Merged:
    """Per field group, take the first source in ``SOURCES`` order that has it."""
    values: dict[str, object] = {}
    sources: dict[str, str] = {}
    for group, names in _GROUPS.items():
        for source in SOURCES:
            cap = captures.get(source)
            if cap is not None and getattr(cap, names[0]) is not None:
                values.update({n: getattr(cap, n) for n in names})
                sources[group] = source
                break
    return Merged(Capture(**values), sources)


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


def read_exif(exif: Image.Exif, path: Path) -> Capture:
    """Position, time and heading from the EXIF GPS and Exif IFDs."""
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
    return Capture(lat=lat, lon=lon, time_s=time_s, heading_deg=heading, heading_ref=ref)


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
    return Capture(lat=lat, lon=lon, time_s=time_s, heading_deg=heading, heading_ref=ref)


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
            "sequence": ("sequence", "sequence_id", "sequence_uuid")}


def read_positions(path: str | Path) -> dict[str, Capture]:
    """A sidecar of image positions: CSV with a header row, or GeoJSON Point features. Keys are the file names as
    written (paths relative to the image folder, or bare names). Columns / properties (case-insensitive, aliases in
    ``_COLUMNS``): file name, lat, lon (required; GeoJSON takes them from the geometry), heading (degrees, true north),
    time (ISO 8601 / EXIF style, or POSIX seconds; numbers above 1e11 are milliseconds, as Mapillary's
    ``captured_at``), sequence. Raises GraphFormatError naming the file and row."""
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
        if name in out:
            raise GraphFormatError(f"{path}: {where}: {name!r} is listed twice")
        out[name] = cap
    if not out:
        raise GraphFormatError(f"{path}: the positions file lists no images")
    return out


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
        rows.append((f"features[{k}]", {**props, "lon": coords[0], "lat": coords[1]}))
    return rows


def _pick(row: dict, column: str):
    return next((row[a] for a in _COLUMNS[column] if row.get(a) not in (None, "")), None)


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
    return str(name).replace("\\", "/"), Capture(lat=lat, lon=lon, time_s=_row_time(_pick(row, "time"), where),
                                                 heading_deg=heading, heading_ref=ref,
                                                 sequence=f"positions:{seq}" if seq is not None else None)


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


__all__ = ["Capture", "Merged", "SOURCES", "merge", "parse_timestamp", "read_exif", "read_mapillary", "read_positions",
           "read_xmp", "xmp_packet", "xmp_properties"]
