"""Builder from a folder of geotagged street images (EXIF, Mapillary, XMP or a sidecar say where, when, which way).

Every image becomes a node. Images are grouped into capture sequences in capture-time order: an image continues the
open sequence whose last image is at most ``max_gap_s`` earlier and ``max_jump_m`` away (the nearest such), otherwise
it starts a new one. For one camera this is "split where the gap or the jump is too large"; it also keeps two cameras
that captured at the same time apart, and lets a sequence go on after a single GPS glitch. Consecutive images of a
sequence are linked. Where two sequences pass within ``junction_radius_m`` of each other (or one sequence passes a
place it visited much earlier) their mutually nearest images are linked, once per contact, so crossing drives make
junctions. The shared ``decompose`` then makes primary nodes (degree != 2) and chains.

Metadata: position, capture time, compass heading, sequence id and the camera (pitch, roll, height, intrinsics) are
read by the readers of :mod:`peng_geo.graph.capture`, first source first: a sidecar ``positions`` file, a
georegistered COLMAP text model (:mod:`peng_geo.graph.colmap_model`), Mapillary's ImageDescription JSON, EXIF, XMP.
The cameras become the graph's ``cameras`` column, in node order; the heading, once checked against the images
(:mod:`peng_geo.graph.headings`, ``heading_source``), becomes the node's yaw. Images of one
sequence id (Mapillary's ``MAPSequenceUUID``, a sidecar ``sequence`` column) form one capture sequence, ordered by
time (or name) and never split; the others are grouped as above. With ``order="name"`` images are ordered by path
(digit runs compared by value) and split only by ``max_jump_m``: for folders without capture times.

Heights: the graph's local frame has z up with the references' ground at 0. An image with an altitude (EXIF
GPSAltitude, DJI AbsoluteAltitude, a sidecar column) but no height gets ``height_m = altitude - ground``, where the
ground is the median altitude of those images less the camera height (``camera_height_m``, else 1.6 m: a photo held
at eye level); ``metadata["altitude_ground_m"]`` records it. Every such assumption, and yaws taken from the travel
direction for want of a compass heading or an image pose, is spelled out in ``metadata["assumed"]`` ({field: sentence}).

Bad images (corrupt or truncated files, malformed metadata, no position, no capture time when ordering by time) are
skipped and listed in ``metadata["skipped_images"]`` by default (``on_bad_image="skip"``): one bad file among hundreds
should not stop a build, and the list says which to look at. ``on_bad_image="error"`` raises at the first one. A build
with no usable image left always fails, saying why the images were skipped.
"""
from __future__ import annotations

import math
import re
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError
from scipy.spatial import cKDTree

from peng_geo.errors import GraphFormatError, ImageError, UsageError
from peng_geo.geo import LocalFrame, fast_initial_bearing_deg
from peng_geo.graph.camera import NodeCamera
from peng_geo.graph.capture import (Capture, merge, read_exif, read_mapillary, read_positions, read_xmp,
                                    with_image_size)
from peng_geo.graph.headings import HeadingCheck, ImageEvidence, check_headings, check_source, image_evidence
from peng_geo.graph.colmap_model import colmap_captures, read_colmap_text
from peng_geo.graph.model import CityGraph
from peng_geo.graph.topology import decompose
from peng_geo.numbers import is_finite_number

IMAGE_SUFFIXES = frozenset({".jpg", ".jpeg", ".tif", ".tiff", ".png", ".webp"})

_MIN_STEP_M = 1.0  # steps shorter than this (a car waiting at a light) give no usable travel direction
#: Height of a photo's camera above the ground when nothing says otherwise: a phone or camera held at eye level.
PHOTO_CAMERA_HEIGHT_M = 1.6


@dataclass(frozen=True)
class ImageRecord:
    """What the builder needs from one image's metadata (merged from the sources of :mod:`.capture`)."""

    path: str                 # relative to the folder, POSIX separators
    lat: float | None
    lon: float | None
    time_s: float | None      # capture time, seconds (POSIX time when the offset is known)
    heading_deg: float | None  # true-north compass heading of the camera, None when absent
    heading_ref: str | None   # "T", "M" or None
    sequence: str | None = None                        # capture-sequence id, None when the sources give none
    sources: dict[str, str] = field(default_factory=dict)  # {"position": "exif", "time": "mapillary", ...}
    camera: NodeCamera | None = None                   # pitch, roll, height, intrinsics; None when nothing is known
    altitude_m: float | None = None                    # metres above sea level (or the ellipsoid)


@dataclass
class SkippedImage:
    """An image left out of a build and why: ``reason`` is one of ``SKIP_REASONS``; ``detail`` the full message."""

    path: str
    reason: str
    detail: str


#: Why an image can be left out: the file cannot be decoded; a metadata value is malformed; no position from any
#: source; no capture time (only with ``order="time"``).
SKIP_REASONS = ("unreadable", "bad_metadata", "no_gps", "no_time")


# ---------------------------------------------------------------------------------------------- reading one image
def _open_checked(path: Path) -> tuple[Image.Image, tuple[int, int]]:
    """Open an image and decode it (at reduced scale for JPEG, which is cheap) so a corrupt file fails here. Returns
    the image and its stored (width, height) in pixels (read before ``draft``, which shrinks ``img.size``)."""
    try:
        img = Image.open(path)
        w, h = img.size
        img.draft("RGB", (max(1, w // 8), max(1, h // 8)))
        img.load()
        return img, (w, h)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise ImageError(f"{path}: cannot read the image ({exc}); the file is corrupt, truncated or not an "
                         "image") from None


def read_image_record(path: Path, folder: Path, magnetic_declination_deg: float = 0.0,
                      sidecar: Capture | None = None, colmap: Capture | None = None) -> ImageRecord:
    """The merged capture metadata of one image (sidecar row, COLMAP model, Mapillary JSON, EXIF, XMP: see
    :mod:`.capture`).

    Fields no source gives are None. Raises ImageError when the file cannot be decoded and GraphFormatError when a
    metadata value is malformed.
    """
    captures = {name: cap for name, cap in (("positions", sidecar), ("colmap", colmap)) if cap is not None}
    img, size = _open_checked(path)
    with img:
        if "positions" in captures:   # a sidecar's intrinsics are pixels of this image: they need its size
            captures["positions"] = with_image_size(captures["positions"], *size)
        try:
            exif = img.getexif()
            captures["exif"] = read_exif(exif, path, size)
        except GraphFormatError:
            raise
        except Exception as exc:  # Pillow's EXIF parser raises many types on a damaged block; name the file
            raise ImageError(f"{path}: cannot parse the image's EXIF block ({exc!r})") from None
        captures["mapillary"] = read_mapillary(exif, path)
        captures["xmp"] = read_xmp(img, path)
    merged = merge(captures)
    cap = merged.capture
    heading = cap.heading_deg
    if heading is not None and cap.heading_ref == "M":
        heading = (heading + magnetic_declination_deg) % 360.0
    return ImageRecord(path=path.relative_to(folder).as_posix(), lat=cap.lat, lon=cap.lon, time_s=cap.time_s,
                       heading_deg=heading, heading_ref=cap.heading_ref, sequence=cap.sequence,
                       sources=merged.sources, camera=cap.camera, altitude_m=cap.altitude_m)


def natural_key(name: str) -> tuple:
    """Sort key comparing the digit runs of a file name by value: img_2 before img_10."""
    return tuple((0, int(t), t) if t.isdigit() else (1, 0, t) for t in re.split(r"(\d+)", name) if t)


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


# ---------------------------------------------------------------------------------------------- surveying a folder
@dataclass
class _Survey:
    records: list[ImageRecord]
    skipped: list[SkippedImage]
    counts: Counter


def _image_files(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise GraphFormatError(f"{folder}: image folder not found")
    files = sorted(p for p in folder.rglob("*")
                   if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."))
    if not files:
        raise GraphFormatError(f"{folder}: no image files ({', '.join(sorted(IMAGE_SUFFIXES))}) in the folder or "
                               "its subfolders")
    return files


def _match_positions(rows: dict[str, Capture], files: list[Path], folder: Path, source: Path
                     ) -> tuple[dict[Path, Capture], int]:
    """Sidecar rows -> images: by path relative to the folder, else by a file name unique in the folder."""
    by_rel = {p.relative_to(folder).as_posix(): p for p in files}
    by_name: dict[str, list[Path]] = defaultdict(list)
    for p in files:
        by_name[p.name].append(p)
    matched: dict[Path, Capture] = {}
    for name, cap in rows.items():
        rel = name[2:] if name.startswith("./") else name
        p = by_rel.get(rel)
        if p is None and "/" not in rel and len(by_name.get(rel, [])) == 1:
            p = by_name[rel][0]
        if p is not None:
            matched[p] = cap
    if not matched:
        raise GraphFormatError(f"{source}: none of its {len(rows)} file names (e.g. {next(iter(rows))!r}) is an "
                               f"image in {folder}; use paths relative to that folder, or file names unique in it")
    return matched, len(rows) - len(matched)


def _missing_field(rec: ImageRecord, order: str, path: Path) -> tuple[str, GraphFormatError] | None:
    """Why a readable image cannot be used (no position; no time when ordering by time), or None."""
    if rec.lat is None or rec.lon is None:
        return "no_gps", GraphFormatError(
            f"{path}: no GPS position (EXIF GPSLatitude/GPSLongitude, Mapillary MAPLatitude/MAPLongitude, XMP or a "
            "positions file)", hint="give it a row in a positions file (positions=FILE) or pass on_bad_image='skip'",
            cli_hint="give it a row in a --positions FILE, or leave out --strict to skip such images")
    if order == "time" and rec.time_s is None:
        return "no_time", GraphFormatError(
            f"{path}: no capture time (EXIF DateTimeOriginal/DateTime/GPS time stamp, Mapillary MAPCaptureTime, XMP "
            "or a positions file)", hint="pass order='name' to order images by file name instead",
            cli_hint="pass --order name to order images by file name instead")
    return None


def _survey(folder: Path, files: list[Path], given: dict[str, dict[Path, Capture]], order: str, on_bad_image: str,
            on_missing_gps: str, declination: float) -> _Survey:
    """Read every image (``given``: per outside source, "positions" or "colmap", the captures matched to images);
    keep the usable ones, skip (or raise on) the others."""
    survey = _Survey([], [], Counter(images_found=len(files)))
    sidecar, colmap = given.get("positions", {}), given.get("colmap", {})
    for p in files:
        try:
            rec = read_image_record(p, folder, declination, sidecar.get(p), colmap.get(p))
            problem = _missing_field(rec, order, p)
        except ImageError as exc:
            problem = ("unreadable", exc)
        except GraphFormatError as exc:
            problem = ("bad_metadata", exc)
        if problem is not None:
            reason, exc = problem
            if (on_missing_gps if reason == "no_gps" else on_bad_image) == "error":
                raise exc
            survey.skipped.append(SkippedImage(p.relative_to(folder).as_posix(), reason, exc.cli_message()))
            survey.counts[f"images_skipped_{reason}"] += 1
            continue
        survey.counts[{"T": "headings_true", "M": "headings_magnetic", None: "headings_missing"}[rec.heading_ref]] += 1
        for group, source in rec.sources.items():
            survey.counts[f"{group}_from_{source}"] += 1
        survey.records.append(rec)
    return survey


def _nothing_usable(folder: Path, survey: _Survey) -> GraphFormatError:
    """The error for a folder none of whose images can be used: counts by reason, the first detail, the likely fix."""
    reasons = Counter(s.reason for s in survey.skipped)
    top = reasons.most_common(1)[0][0]
    first = next(s for s in survey.skipped if s.reason == top)
    hints = {"no_gps": ("give positions=FILE (a CSV or GeoJSON of file name, lat, lon)",
                        "give --positions FILE (a CSV or GeoJSON of file name, lat, lon)"),
             "no_time": ("pass order='name' to order images by file name", "pass --order name to order images by "
                                                                            "file name")}
    hint, cli_hint = hints.get(top, (None, None))
    counts = ", ".join(f"{n} {r.replace('_', ' ')}" for r, n in sorted(reasons.items()))
    return GraphFormatError(f"{folder}: none of the {len(survey.skipped)} images is usable ({counts}); e.g. "
                            f"{first.detail}", hint=hint, cli_hint=cli_hint)


# ---------------------------------------------------------------------------------------------- the builder
def _group_sequences(records: list[ImageRecord], times: np.ndarray, xy: np.ndarray, max_gap_s: float,
                     max_jump_m: float) -> list[list[int]]:
    """One sequence per sequence id (records are already in order); the rest grouped by gap and jump."""
    by_id: dict[str, list[int]] = defaultdict(list)
    rest: list[int] = []
    for i, r in enumerate(records):
        (by_id[r.sequence] if r.sequence else rest).append(i)
    sequences = list(by_id.values())
    if rest:
        idx = np.array(rest)
        sequences += [[rest[k] for k in seq] for seq in _sequences(times[idx], xy[idx], max_gap_s, max_jump_m)]
    return sorted(sequences, key=lambda s: s[0])


def _colmap_origin(origin) -> tuple[float, float, float]:
    """``colmap_origin`` checked: three finite numbers, lat/lon in range."""
    try:
        lat, lon, alt = (float(v) for v in origin)
    except (TypeError, ValueError):
        lat = lon = alt = math.nan
    if not all(math.isfinite(v) for v in (lat, lon, alt)) or abs(lat) > 90 or abs(lon) > 180:
        raise UsageError(f"{{name}} must be (lat, lon, alt) of the model's east-north-up origin, got {origin!r}",
                         argument="colmap_origin", flag="--colmap-origin",
                         hint="a COLMAP model's frame is arbitrary until aligned, e.g. `colmap model_aligner "
                              "--ref_is_gps 1 --alignment_type enu`; give the origin of that ENU frame")
    return lat, lon, alt


def _colmap_source(colmap: str | Path, origin, files: list[Path], folder: Path
                   ) -> tuple[dict[Path, Capture], int, dict[str, str]]:
    """The georegistered COLMAP model's captures matched to images, the count of model images not in the folder,
    and what the model could not say (``metadata["assumed"]`` entries)."""
    origin = _colmap_origin(origin)
    images = read_colmap_text(colmap)
    matched, unmatched = _match_positions(colmap_captures(images, origin), files, folder, Path(colmap))
    notes = {}
    tangential = sum(1 for im in images.values() if any(im.tangential))
    if tangential:
        notes["distortion"] = (f"the tangential distortion (p1, p2) of {tangential} COLMAP OPENCV images is left out: "
                               "node cameras model radial distortion (k1, k2) only")
    return matched, unmatched, notes


def _check_options(order: str, on_bad_image: str, on_missing_gps: str | None, **positive: float) -> None:
    for name, value, allowed in (("order", order, ("time", "name")), ("on_bad_image", on_bad_image, ("skip", "error")),
                                 ("on_missing_gps", on_missing_gps, ("skip", "error", None))):
        if value not in allowed:
            raise UsageError(f"{{name}} must be one of {[a for a in allowed if a]}, got {value!r}", argument=name)
    for name, value in positive.items():
        if not (is_finite_number(value) and value > 0):
            raise UsageError(f"{{name}} must be a positive number, got {value}", argument=name)


def build_from_images(folder: str | Path, *, max_gap_s: float = 60.0, max_jump_m: float = 50.0,
                      junction_radius_m: float = 12.0, min_component_size: int = 1, order: str = "time",
                      positions: str | Path | None = None, on_bad_image: str = "skip",
                      on_missing_gps: str | None = None, magnetic_declination_deg: float = 0.0,
                      colmap: str | Path | None = None, colmap_origin: tuple[float, float, float] | None = None,
                      camera_height_m: float | None = None, heading_source: str = "auto",
                      progress: bool = False) -> CityGraph:
    """Build a CityGraph from a folder (searched recursively) of geotagged images.

    Args:
        folder: the image folder; node ids and ``street_images`` are the image paths relative to it.
        max_gap_s, max_jump_m: an image continues a capture sequence only within this time and distance of its
            last image (``max_gap_s`` is not used with ``order="name"``).
        junction_radius_m: images of different sequences (or of a sequence returning to a place) closer than this
            are linked where mutually nearest, making junctions.
        min_component_size: components with fewer images are dropped and counted.
        order: ``"time"`` (capture time; images without one are bad) or ``"name"`` (path, digit runs by value).
        positions: a sidecar CSV or GeoJSON (:func:`peng_geo.graph.capture.read_positions`) whose rows override the
            images' own metadata; its file names are paths relative to ``folder`` or names unique in it (a name
            outside ``folder`` raises ``OutsidePathError`` unless outside paths are allowed: ``resolve_inside``).
        on_bad_image: ``"skip"`` (default) leaves out unreadable images and images with malformed or missing
            metadata, counted in ``metadata["build"]`` and listed in ``metadata["skipped_images"]``; ``"error"``
            raises at the first.
        on_missing_gps: overrides ``on_bad_image`` for images without a position only (None: follow it).
        magnetic_declination_deg: added to magnetic headings (EXIF ref ``M``, Mapillary ``MagneticHeading``) to make
            them true; 0 leaves them as they are (PEnG's compass tolerance absorbs a few degrees).
        colmap: a COLMAP text model folder (cameras.txt, images.txt; :mod:`peng_geo.graph.colmap_model`) whose
            images give position, heading, pitch, roll, height and intrinsics (after the sidecar, before the
            images' own metadata); its image names are matched like the sidecar's.
        colmap_origin: (lat, lon, alt) the model's frame is east-north-up metres about (x east, y north, z up: the
            frame ``colmap model_aligner --alignment_type enu`` gives); required with ``colmap``.
        camera_height_m: the cameras' height above the ground (metres), recorded as ``metadata["camera_height_m"]``;
            used to place the ground below images with an altitude but no height (default 1.6 m, then assumed).
        heading_source: ``"auto"`` (default), ``"compass"`` or ``"travel"``: how node yaws are chosen after each
            compass heading is checked against the images and the direction of travel
            (:mod:`peng_geo.graph.headings`; the check is in ``metadata["build"]["heading_check"]``, flagged
            stretches named).
        progress: show a progress bar while the images are matched for the heading check.

    Node yaw (``auto``): the compass heading where a source gives one that agrees with the images (within 90 deg),
    else the heading the images give (their relative pose with the next image and the GNSS bearing between them),
    else the direction of travel along the sequence.
    ``graph.cameras`` holds each node's camera (None where nothing is known). Raises GraphFormatError when no
    image is usable.
    """
    check_source(heading_source)
    _check_options(order, on_bad_image, on_missing_gps, max_gap_s=max_gap_s, max_jump_m=max_jump_m,
                   junction_radius_m=junction_radius_m,
                   **({} if camera_height_m is None else {"camera_height_m": camera_height_m}))
    if colmap is None and colmap_origin is not None:
        raise UsageError("{name} needs a COLMAP model (colmap=DIR) to place", argument="colmap_origin",
                         flag="--colmap-origin")
    folder = Path(folder)
    files = _image_files(folder)
    given: dict[str, dict[Path, Capture]] = {}
    notes: dict[str, str] = {}
    counts: dict[str, int] = {}
    if positions is not None:
        given["positions"], unmatched = _match_positions(read_positions(positions, folder), files, folder,
                                                        Path(positions))
        counts.update(positions_matched=len(given["positions"]), positions_unmatched=unmatched)
    if colmap is not None:
        given["colmap"], unmatched, notes = _colmap_source(colmap, colmap_origin, files, folder)
        counts.update(colmap_matched=len(given["colmap"]), colmap_unmatched=unmatched)
    survey = _survey(folder, files, given, order, on_bad_image, on_missing_gps or on_bad_image,
                     magnetic_declination_deg)
    if not survey.records:
        raise _nothing_usable(folder, survey)
    survey.counts.update(counts)
    return _assemble(folder, survey, order, max_gap_s, max_jump_m, junction_radius_m, min_component_size,
                     camera_height_m, notes, heading_source, progress)


def _heights_from_altitudes(records: list[ImageRecord], camera_height_m: float
                            ) -> tuple[list[NodeCamera | None], float | None, int]:
    """Each record's camera, with ``height_m = altitude - ground`` where it has an altitude but no height; the
    ground is the median altitude of those records less ``camera_height_m``. Returns (cameras, ground or None,
    how many heights were made)."""
    cameras = [r.camera for r in records]
    need = [i for i, r in enumerate(records) if r.altitude_m is not None and (r.camera is None or
                                                                               r.camera.height_m is None)]
    if not need:
        return cameras, None, 0
    # The median, not the mean: a few bad GPS altitudes (tens of metres off are common) should not move the ground.
    ground = float(np.median([records[i].altitude_m for i in need])) - camera_height_m
    for i in need:
        made = NodeCamera(height_m=records[i].altitude_m - ground,
                          sources={"height_m": f"altitude:{records[i].sources.get('altitude', 'unknown')}"})
        cameras[i] = made if cameras[i] is None else cameras[i].merged(made)
    return cameras, ground, len(need)


def _assumptions(n_made: int, ground: float | None, camera_height_m: float, height_assumed: bool,
                 n_travel: int, n_unknown: int, n_nodes: int, heading_source: str = "auto") -> dict[str, str]:
    """The ``metadata["assumed"]`` sentences of a build: heights from altitudes, yaws from travel directions."""
    assumed = {}
    if n_made:
        whose = "an assumed hand-held photo's" if height_assumed else "the given"
        assumed["height_m"] = (f"{n_made} images have an altitude but no camera height: the ground is taken as their "
                               f"median altitude - {camera_height_m:g} m ({whose} camera height) = {ground:.2f} m, "
                               "and height = altitude - ground")
    if n_travel or n_unknown:
        why = ("--heading-source travel" if heading_source == "travel" else
               "no compass heading the images agree with, and no pose from the images")
        text = (f"{n_travel} of {n_nodes} images have their yaw from the direction of travel along the capture "
                f"sequence ({why}; a camera facing sideways or backwards is then wrong)")
        if n_unknown:
            text += f"; {n_unknown} have neither and face north (yaw 0)"
        assumed["yaw_deg"] = text
    return assumed


def _checked_headings(folder: Path, records: list[ImageRecord], sequences: list[list[int]], lat: np.ndarray,
                      lon: np.ndarray, xy: np.ndarray, heading_source: str, progress: bool) -> HeadingCheck:
    """Every record's compass heading checked against the images and the direction of travel."""
    compass = np.array([np.nan if r.heading_deg is None else r.heading_deg for r in records])
    travel = _travel_direction(sequences, lat, lon, xy)
    evidence = ImageEvidence.none(len(records))
    # The images are matched only where their evidence can change something: a compass to check, or (auto) a yaw
    # that would otherwise be the direction of travel.
    if heading_source != "travel" and (np.isfinite(compass).any() or heading_source == "auto"):
        from tqdm import tqdm

        def bar(pairs):
            return tqdm(pairs, desc="heading check", unit="img", disable=not progress, leave=False)
        evidence = image_evidence([folder / r.path for r in records], sequences, xy, [r.camera for r in records],
                                  bar)
    return check_headings(compass, travel, evidence, sequences, [r.path for r in records], heading_source)


def _assemble(folder: Path, survey: _Survey, order: str, max_gap_s: float, max_jump_m: float,
              junction_radius_m: float, min_component_size: int, camera_height_m: float | None = None,
              notes: dict[str, str] | None = None, heading_source: str = "auto",
              progress: bool = False) -> CityGraph:
    """Order, group into sequences, link, decompose and make the graph from the usable records (``notes``: more
    ``metadata["assumed"]`` entries; ``camera_height_m`` None: the photo default, assumed)."""
    records = sorted(survey.records, key=(lambda r: natural_key(r.path)) if order == "name"
                     else (lambda r: (r.time_s, natural_key(r.path))))
    lat, lon = np.array([r.lat for r in records]), np.array([r.lon for r in records])
    xy = LocalFrame.centred_on(lat, lon).to_xy(lat, lon).reshape(-1, 2)
    times = np.arange(len(records), dtype=float) if order == "name" else np.array([r.time_s for r in records])
    sequences = _group_sequences(records, times, xy, math.inf if order == "name" else max_gap_s, max_jump_m)
    seq_links = [(a, b) for seq in sequences for a, b in zip(seq[:-1], seq[1:])]
    cross_links = _junction_links(sequences, xy, junction_radius_m)
    links = np.array(seq_links + cross_links, dtype=np.int64).reshape(-1, 2)
    headings = _checked_headings(folder, records, sequences, lat, lon, xy, heading_source, progress)
    yaw = headings.yaw_deg
    dec = decompose(len(records), links, min_component_size=min_component_size)
    keep = dec.kept_nodes
    new_index = np.full(len(records), -1, dtype=int)
    new_index[keep] = np.arange(len(keep))
    paths = [records[i].path for i in keep]
    # from_chains keeps node order: node k is records[keep[k]], so its camera is cameras[k].
    cam_height = PHOTO_CAMERA_HEIGHT_M if camera_height_m is None else float(camera_height_m)
    cameras, ground, n_made = _heights_from_altitudes([records[i] for i in keep], cam_height)
    assumed = {**(notes or {}), **_assumptions(n_made, ground, cam_height, camera_height_m is None,
                                               int((headings.origin[keep] == "travel").sum()),
                                               int(np.isnan(yaw[keep]).sum()), len(keep), heading_source)}
    build = {**dec.report(), **dict(sorted(survey.counts.items())), "images_used": int(len(keep)),
             "images_skipped": len(survey.skipped), "sequences": len(sequences), "junction_links": len(cross_links),
             "yaw_unknown": int(np.isnan(yaw[keep]).sum()), "order": order, "max_gap_s": max_gap_s,
             "max_jump_m": max_jump_m, "junction_radius_m": junction_radius_m,
             "min_component_size": min_component_size, "cameras_known": sum(c is not None for c in cameras),
             "heights_from_altitude": n_made, "heading_check": headings.report()}
    # An image with neither heading nor a travel direction (a lone image) faces north: yaw_unknown counts them.
    metadata = {"source": "images", "path": str(folder), "build": build,
                "skipped_images": [asdict(s) for s in survey.skipped]}
    for key, value in (("assumed", assumed or None), ("altitude_ground_m", ground),
                       ("camera_height_m", camera_height_m)):
        if value is not None:
            metadata[key] = value
    return CityGraph.from_chains(node_ids=paths, lat=lat[keep], lon=lon[keep], yaw_deg=np.nan_to_num(yaw[keep]),
                                 chains=[new_index[c].tolist() for c in dec.chains], street_images=paths,
                                 metadata=metadata, cameras=cameras)
