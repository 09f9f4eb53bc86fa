"""Builder from a folder of geotagged street images (EXIF GPS and compass heading, as phones and Mapillary write).

Every image becomes a node. Images are grouped into capture sequences in capture-time order: an image continues the
open sequence whose last image is at most ``max_gap_s`` earlier and ``max_jump_m`` away (the nearest such), otherwise
it starts a new one. For one camera this is "split where the gap or the jump is too large"; it also keeps two cameras
that captured at the same time apart, and lets a sequence go on after a single GPS glitch. Consecutive images of a
sequence are linked. Where two sequences pass within ``junction_radius_m`` of each other (or one sequence passes a
place it visited much earlier) their mutually nearest images are linked, once per contact, so crossing drives make
junctions. The shared ``decompose`` then makes primary nodes (degree != 2) and chains.

EXIF read (Pillow): GPS IFD 0x8825: GPSLatitude/Ref, GPSLongitude/Ref (degree/minute/second rationals, or one decimal
value), GPSImgDirection/Ref (``T`` true north, ``M`` magnetic: ``magnetic_declination_deg`` is added); Exif IFD
0x8769: DateTimeOriginal + SubSecTimeOriginal + OffsetTimeOriginal, falling back to DateTime (IFD0) and then to the
GPS UTC date/time stamp. Times with an offset are converted to UTC; times without one are compared as they are
(one camera's clock is consistent with itself).
"""
from __future__ import annotations

import math
import re
from collections import Counter, defaultdict
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError
from scipy.spatial import cKDTree

from peng_geo.errors import GraphFormatError, ImageError
from peng_geo.geo import LocalFrame, fast_initial_bearing_deg
from peng_geo.graph.model import CityGraph
from peng_geo.graph.topology import decompose

IMAGE_SUFFIXES = frozenset({".jpg", ".jpeg", ".tif", ".tiff", ".png", ".webp"})

_GPS_IFD, _EXIF_IFD = 0x8825, 0x8769
_GPS_LAT_REF, _GPS_LAT, _GPS_LON_REF, _GPS_LON = 1, 2, 3, 4
_GPS_TIME, _GPS_DATE, _GPS_DIR_REF, _GPS_DIR = 7, 29, 16, 17
_DATETIME, _DATETIME_ORIGINAL = 0x0132, 0x9003
_OFFSET_TIME, _OFFSET_TIME_ORIGINAL = 0x9010, 0x9011
_SUBSEC_TIME, _SUBSEC_TIME_ORIGINAL = 0x9290, 0x9291
_EXIF_DATETIME = re.compile(r"(\d{4})[:\-](\d{2})[:\-](\d{2})[ T](\d{2}):(\d{2}):(\d{2})")
_EXIF_OFFSET = re.compile(r"([+-])(\d{2}):?(\d{2})")
_MIN_STEP_M = 1.0  # steps shorter than this (a car waiting at a light) give no usable travel direction


@dataclass(frozen=True)
class ImageRecord:
    """What the builder needs from one image's EXIF."""

    path: str                 # relative to the folder, POSIX separators
    lat: float
    lon: float
    time_s: float             # capture time, seconds (POSIX time when the offset or GPS time is known)
    heading_deg: float | None  # true-north compass heading of the camera, None when absent
    heading_ref: str | None   # "T", "M" or None


# ---------------------------------------------------------------------------------------------- EXIF reading
def _text(value) -> str | None:
    if value is None:
        return None
    if isinstance(value, bytes):
        value = value.decode("ascii", "replace")
    return str(value).strip("\x00 ").strip() or None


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


def _parse_time(stamp: str | None, subsec: str | None, offset: str | None) -> float | None:
    """EXIF 'YYYY:MM:DD HH:MM:SS' + sub-second digits + '+HH:MM' offset -> seconds, or None when unparseable."""
    m = _EXIF_DATETIME.match(stamp or "")
    if not m:
        return None
    try:
        t = datetime(*(int(g) for g in m.groups()), tzinfo=timezone.utc)
    except ValueError:  # e.g. the all-zero date some cameras write when their clock is unset
        return None
    seconds = t.timestamp()
    if subsec and subsec.isdigit():
        seconds += int(subsec) / 10 ** len(subsec)
    om = _EXIF_OFFSET.fullmatch(offset or "")
    if om:
        sign = 1 if om.group(1) == "+" else -1
        seconds -= sign * timedelta(hours=int(om.group(2)), minutes=int(om.group(3))).total_seconds()
    return seconds


def _gps_time(gps) -> float | None:
    """GPSDateStamp + GPSTimeStamp (UTC) -> seconds, the fallback when no camera clock time is recorded."""
    date, hms = _text(gps.get(_GPS_DATE)), gps.get(_GPS_TIME)
    if not date or not isinstance(hms, (tuple, list)) or len(hms) != 3:
        return None
    try:
        h, mi, s = (float(x) for x in hms)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    base = _parse_time(f"{date} 00:00:00", None, None)
    return None if base is None or not math.isfinite(h + mi + s) else base + 3600 * h + 60 * mi + s


def _capture_time(exif, exif_ifd, gps) -> float | None:
    t = _parse_time(_text(exif_ifd.get(_DATETIME_ORIGINAL)), _text(exif_ifd.get(_SUBSEC_TIME_ORIGINAL)),
                    _text(exif_ifd.get(_OFFSET_TIME_ORIGINAL)))
    if t is None:
        t = _parse_time(_text(exif.get(_DATETIME)), _text(exif_ifd.get(_SUBSEC_TIME)),
                        _text(exif_ifd.get(_OFFSET_TIME)))
    return t if t is not None else _gps_time(gps)


def _open_checked(path: Path) -> Image.Image:
    """Open an image and decode it (at reduced scale for JPEG, which is cheap) so a corrupt file fails here."""
    try:
        img = Image.open(path)
        w, h = img.size
        img.draft("RGB", (max(1, w // 8), max(1, h // 8)))
        img.load()
        return img
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise ImageError(f"{path}: cannot read the image ({exc}); the file is corrupt, truncated or not an "
                         "image") from None


def read_image_record(path: Path, folder: Path, magnetic_declination_deg: float = 0.0) -> ImageRecord | None:
    """The EXIF position, capture time and heading of one image; None when it has no GPS position.

    Raises ImageError when the file cannot be read and GraphFormatError when its GPS or time is malformed.
    """
    with _open_checked(path) as img:
        try:
            exif = img.getexif()
            gps, exif_ifd = exif.get_ifd(_GPS_IFD), exif.get_ifd(_EXIF_IFD)
        except Exception as exc:  # Pillow's EXIF parser raises many types on a damaged block; name the file
            raise ImageError(f"{path}: cannot parse the image's EXIF block ({exc!r})") from None
    if gps.get(_GPS_LAT) is None or gps.get(_GPS_LON) is None:
        return None
    lat = _degrees(gps[_GPS_LAT], gps.get(_GPS_LAT_REF), "GPSLatitude", path)
    lon = _degrees(gps[_GPS_LON], gps.get(_GPS_LON_REF), "GPSLongitude", path)
    if lat == 0.0 and lon == 0.0:  # what some phones write before the first GPS fix: no position, not Null Island
        return None
    if abs(lat) > 90 or abs(lon) > 180:
        raise GraphFormatError(f"{path}: EXIF GPS position lat={lat}, lon={lon} is out of range")
    time_s = _capture_time(exif, exif_ifd, gps)
    if time_s is None:
        raise GraphFormatError(f"{path}: no capture time in EXIF (DateTimeOriginal, DateTime or GPS time stamp); "
                               "images are ordered into sequences by capture time")
    heading, ref = _heading(gps, magnetic_declination_deg)
    return ImageRecord(path=path.relative_to(folder).as_posix(), lat=lat, lon=lon, time_s=time_s,
                       heading_deg=heading, heading_ref=ref)


def _heading(gps, magnetic_declination_deg: float) -> tuple[float | None, str | None]:
    raw = gps.get(_GPS_DIR)
    try:
        heading = float(raw) if raw is not None else math.nan
    except (TypeError, ValueError, ZeroDivisionError):
        heading = math.nan
    if not math.isfinite(heading):  # absent, or a 0/0 rational as some phones write without a compass fix
        return None, None
    ref = _text(gps.get(_GPS_DIR_REF)) or "T"
    if ref == "M":
        heading += magnetic_declination_deg
    return heading % 360.0, ref


# ---------------------------------------------------------------------------------------------- sequences and links
def _sequences(times: np.ndarray, xy: np.ndarray, max_gap_s: float, max_jump_m: float) -> list[list[int]]:
    """Greedy grouping of images (already sorted by time) into capture sequences; see the module docstring."""
    sequences: list[list[int]] = []
    open_seqs: list[int] = []  # sequences whose last image is recent enough to be continued
    for i in range(len(times)):
        open_seqs = [s for s in open_seqs if times[i] - times[sequences[s][-1]] <= max_gap_s]
        best, best_d = -1, math.inf
        for s in open_seqs:
            d = float(np.linalg.norm(xy[i] - xy[sequences[s][-1]]))
            if d <= max_jump_m and d < best_d:
                best, best_d = s, d
        if best < 0:
            open_seqs.append(len(sequences))
            sequences.append([i])
        else:
            sequences[best].append(i)
    return sequences


def _junction_links(sequences: list[list[int]], xy: np.ndarray, radius_m: float) -> list[tuple[int, int]]:
    """Links between mutually nearest images of two sequences that come within ``radius_m``, one per contact.

    A contact is a run of such pairs along both sequences: a crossing gives one, two drives along the same street
    give one long run, which is linked once at its closest pair rather than as a ladder of links.
    """
    seq_of, pos_of = np.empty(len(xy), dtype=int), np.empty(len(xy), dtype=int)
    along = np.empty(len(xy))
    for s, seq in enumerate(sequences):
        seq_of[seq], pos_of[seq] = s, np.arange(len(seq))
        steps = np.linalg.norm(np.diff(xy[seq], axis=0), axis=1)
        along[seq] = np.concatenate([[0.0], np.cumsum(steps)])
    groups: dict[tuple[int, int], list[tuple[float, int, int]]] = defaultdict(list)
    for i, j in sorted(cKDTree(xy).query_pairs(radius_m)):
        # The same sequence counts only when it comes back to a place (a loop), not for its own neighbours.
        if seq_of[i] == seq_of[j] and abs(along[i] - along[j]) <= 4 * radius_m:
            continue
        a, b = (i, j) if (seq_of[i], pos_of[i]) < (seq_of[j], pos_of[j]) else (j, i)
        groups[seq_of[a], seq_of[b]].append((float(np.linalg.norm(xy[a] - xy[b])), int(a), int(b)))
    links = []
    for pairs in groups.values():
        links += _one_link_per_contact(_mutual_nearest(pairs), pos_of)
    return links


def _mutual_nearest(pairs: list[tuple[float, int, int]]) -> list[tuple[float, int, int]]:
    best_a: dict[int, tuple[float, int]] = {}
    best_b: dict[int, tuple[float, int]] = {}
    for d, a, b in pairs:
        best_a[a] = min(best_a.get(a, (math.inf, -1)), (d, b))
        best_b[b] = min(best_b.get(b, (math.inf, -1)), (d, a))
    return [(d, a, b) for d, a, b in pairs if best_a[a][1] == b and best_b[b][1] == a]


def _one_link_per_contact(pairs: list[tuple[float, int, int]], pos_of: np.ndarray) -> list[tuple[int, int]]:
    links: list[tuple[int, int]] = []
    run: list[tuple[float, int, int]] = []
    for p in sorted(pairs, key=lambda p: pos_of[p[1]]):
        if run and (pos_of[p[1]] - pos_of[run[-1][1]] > 2 or abs(pos_of[p[2]] - pos_of[run[-1][2]]) > 2):
            links.append(min(run)[1:])
            run = []
        run.append(p)
    if run:
        links.append(min(run)[1:])
    return links


def _travel_direction(sequences: list[list[int]], lat: np.ndarray, lon: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bearing of travel at each image: towards the next image at least 1 m away (or from the previous one)."""
    out = np.full(len(xy), np.nan)
    for seq in sequences:
        for k, i in enumerate(seq):
            ahead = _first_away(xy, i, seq[k + 1:])
            if ahead is not None:
                out[i] = fast_initial_bearing_deg(lat[i], lon[i], lat[ahead], lon[ahead])
                continue
            behind = _first_away(xy, i, seq[k - 1::-1] if k else [])
            if behind is not None:
                out[i] = fast_initial_bearing_deg(lat[behind], lon[behind], lat[i], lon[i])
    return out


def _first_away(xy: np.ndarray, i: int, candidates: list[int]) -> int | None:
    """The first candidate at least _MIN_STEP_M from image i (a stationary burst gives no direction)."""
    return next((j for j in candidates if np.linalg.norm(xy[j] - xy[i]) >= _MIN_STEP_M), None)


# ---------------------------------------------------------------------------------------------- the builder
def _collect(folder: Path, on_missing_gps: str, magnetic_declination_deg: float
             ) -> tuple[list[ImageRecord], Counter]:
    if not folder.is_dir():
        raise GraphFormatError(f"{folder}: image folder not found")
    files = sorted(p for p in folder.rglob("*")
                   if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."))
    if not files:
        raise GraphFormatError(f"{folder}: no image files ({', '.join(sorted(IMAGE_SUFFIXES))}) in the folder or "
                               "its subfolders")
    records, counts = [], Counter(images_found=len(files))
    for p in files:
        rec = read_image_record(p, folder, magnetic_declination_deg)
        if rec is None:
            if on_missing_gps == "error":
                raise GraphFormatError(f"{p}: no GPS position in the image's EXIF (GPSLatitude/GPSLongitude); "
                                       "pass on_missing_gps='skip' to leave such images out")
            counts["images_skipped_no_gps"] += 1
            continue
        counts[{"T": "headings_true", "M": "headings_magnetic", None: "headings_missing"}[rec.heading_ref]] += 1
        records.append(rec)
    if not records:
        raise GraphFormatError(f"{folder}: none of the {len(files)} images has a GPS position in its EXIF")
    return records, counts


def build_from_images(folder: str | Path, *, max_gap_s: float = 60.0, max_jump_m: float = 50.0,
                      junction_radius_m: float = 12.0, min_component_size: int = 1, on_missing_gps: str = "error",
                      magnetic_declination_deg: float = 0.0) -> CityGraph:
    """Build a CityGraph from a folder (searched recursively) of geotagged images.

    Args:
        folder: the image folder; node ids and ``street_images`` are the image paths relative to it.
        max_gap_s, max_jump_m: an image continues a capture sequence only within this time and distance of its
            last image.
        junction_radius_m: images of different sequences (or of a sequence returning to a place) closer than this
            are linked where mutually nearest, making junctions.
        min_component_size: components with fewer images are dropped and counted.
        on_missing_gps: ``"error"`` (default) raises naming the first image without GPS; ``"skip"`` leaves such
            images out and counts them in ``metadata["build"]["images_skipped_no_gps"]``.
        magnetic_declination_deg: added to headings whose GPSImgDirectionRef is ``M`` (magnetic north) to make them
            true; 0 leaves them as they are (PEnG's compass tolerance absorbs a few degrees).

    Node yaw is the EXIF compass heading where present, else the direction of travel along the sequence.
    """
    if on_missing_gps not in ("error", "skip"):
        raise ValueError(f"on_missing_gps must be 'error' or 'skip', got {on_missing_gps!r}")
    for name, value in (("max_gap_s", max_gap_s), ("max_jump_m", max_jump_m),
                        ("junction_radius_m", junction_radius_m)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {value}")
    folder = Path(folder)
    records, counts = _collect(folder, on_missing_gps, magnetic_declination_deg)
    records.sort(key=lambda r: (r.time_s, r.path))
    lat, lon = np.array([r.lat for r in records]), np.array([r.lon for r in records])
    xy = LocalFrame.centred_on(lat, lon).to_xy(lat, lon).reshape(-1, 2)
    sequences = _sequences(np.array([r.time_s for r in records]), xy, max_gap_s, max_jump_m)
    seq_links = [(a, b) for seq in sequences for a, b in zip(seq[:-1], seq[1:])]
    cross_links = _junction_links(sequences, xy, junction_radius_m)
    links = np.array(seq_links + cross_links, dtype=np.int64).reshape(-1, 2)
    yaw = np.array([np.nan if r.heading_deg is None else r.heading_deg for r in records])
    yaw = np.where(np.isnan(yaw), _travel_direction(sequences, lat, lon, xy), yaw)
    dec = decompose(len(records), links, min_component_size=min_component_size)
    keep = dec.kept_nodes
    new_index = np.full(len(records), -1, dtype=int)
    new_index[keep] = np.arange(len(keep))
    paths = [records[i].path for i in keep]
    build = {**dec.report(), **dict(sorted(counts.items())), "images_used": int(len(keep)),
             "sequences": len(sequences), "junction_links": len(cross_links),
             "yaw_unknown": int(np.isnan(yaw[keep]).sum()), "max_gap_s": max_gap_s, "max_jump_m": max_jump_m,
             "junction_radius_m": junction_radius_m, "min_component_size": min_component_size}
    # An image with neither heading nor a travel direction (a lone image) faces north: yaw_unknown counts them.
    return CityGraph.from_chains(node_ids=paths, lat=lat[keep], lon=lon[keep], yaw_deg=np.nan_to_num(yaw[keep]),
                                 chains=[new_index[c].tolist() for c in dec.chains], street_images=paths,
                                 metadata={"source": "images", "path": str(folder), "build": build})
