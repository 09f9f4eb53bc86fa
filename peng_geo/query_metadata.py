"""Query metadata and ground-truth files for photo cities: CSV in, :class:`~peng_geo.localisation.Query` /
:class:`~peng_geo.localisation.Truth` out.

Query metadata CSV (``peng-geo localise CITY --queries FILE``, ``peng-geo evaluate CITY --queries FILE``)
-------------------------------------------------------------------------------------------------------
A header row, then one row per query image; comma, semicolon or tab separated; column names case-insensitive;
an empty cell means "not given". Lines starting with ``#`` are comments.

- ``image`` (required): the image file, relative to the CSV's folder (or absolute); also the query's id.
- ``lat``, ``lon``: a GNSS fix (WGS84 degrees), both or neither; ``gnss_sigma_m``: its 1-sigma horizontal error per
  axis in metres (> 0), required with a fix (unless the caller gives a default).
- ``heading``: compass heading of the optical axis, degrees clockwise from true north; ``heading_sigma_deg``: its
  1-sigma error in degrees (default 5).
- ``fx``, ``fy``, ``cx``, ``cy``: pinhole intrinsics in OpenCV pixels of the image as stored (all four or none), or
  ``fov``: the horizontal field of view in degrees (square pixels, principal point at the centre); not both.

The image size comes from the file's header (PIL reads no pixels). A row without intrinsics gets the caller's
``default_fov_deg``, else no camera (the pipeline then assumes its ``default_hfov_deg``).

Ground-truth CSV (``peng-geo evaluate CITY --truth FILE``)
---------------------------------------------------------
One row per image; the same CSV rules.

- ``image`` (required): the image, as in the query file (matched by resolved path, else by file name).
- the true camera position, either ``lat``, ``lon`` (WGS84, converted into the city's local frame) with an optional
  ``height_m`` (the camera centre's z in the local frame: metres above the frame's ground), or ``x``, ``y`` with an
  optional ``z`` (the city's local frame directly: metres east, north, up).
- optionally the true orientation, ``yaw``, ``pitch``, ``roll`` (all three or none), degrees in our conventions
  (:func:`peng_geo.imagery.camera_rotation`: yaw clockwise from north, pitch positive looking up, roll positive
  clockwise as the camera sees it): it gives ``Truth.pose`` and the rotation error.

An unknown height is NaN in ``Truth.position`` (errors are horizontal; a truth pose then has its centre at z = 0,
only its rotation is meaningful). Every error raised here is a :class:`~peng_geo.localisation.QueryError` whose
message names the file, the line and the column.
"""
from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import replace
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from peng_geo.errors import QueryError, UsageError
from peng_geo.localisation import GnssFix, Query, Truth

QUERY_COLUMNS = ("image", "lat", "lon", "gnss_sigma_m", "heading", "heading_sigma_deg", "fx", "fy", "cx", "cy",
                 "fov")
TRUTH_COLUMNS = ("image", "lat", "lon", "height_m", "x", "y", "z", "yaw", "pitch", "roll")
INTRINSICS = ("fx", "fy", "cx", "cy")
DEFAULT_HEADING_SIGMA_DEG = 5.0


# ---------------------------------------------------------------------------------------------------- CSV rows
class _Row:
    """One data row: its line number and cells by lower-case column name; number parsing names file/line/column."""

    def __init__(self, path: Path, line: int, cells: dict[str, str]) -> None:
        self.path, self.line, self.cells = path, line, cells

    def where(self, column: str | None = None) -> str:
        return f"{self.path}: line {self.line}" + (f", column {column!r}" if column else "")

    def has(self, column: str) -> bool:
        return self.cells.get(column, "") != ""

    def text(self, column: str) -> str | None:
        return self.cells.get(column) or None

    def number(self, column: str, *, minimum: float | None = None, exclusive: bool = False,
               maximum: float | None = None) -> float | None:
        raw = self.cells.get(column, "")
        if raw == "":
            return None
        try:
            value = float(raw)
        except ValueError:
            raise QueryError(f"{self.where(column)}: {raw!r} is not a number") from None
        if not math.isfinite(value):
            raise QueryError(f"{self.where(column)}: {raw!r} is not a finite number")
        if minimum is not None and (value <= minimum if exclusive else value < minimum):
            raise QueryError(f"{self.where(column)}: {value:g} must be {'>' if exclusive else '>='} {minimum:g}")
        if maximum is not None and value > maximum:
            raise QueryError(f"{self.where(column)}: {value:g} must be <= {maximum:g}")
        return value

    def error(self, column: str | None, message: str) -> QueryError:
        return QueryError(f"{self.where(column)}: {message}")


def _read_rows(path: str | Path, known: tuple[str, ...], required: tuple[str, ...], what: str) -> list[_Row]:
    path = Path(path)
    if not path.is_file():
        raise QueryError(f"{path}: {what} file not found")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise QueryError(f"{path}: {what} file is not UTF-8 text ({exc})") from None
    except OSError as exc:
        raise QueryError(f"{path}: cannot read the {what} file ({exc.strerror or exc})") from None
    lines = text.splitlines()
    first = next((k for k, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")), None)
    if first is None:
        raise QueryError(f"{path}: the {what} file is empty (expected a header row with {', '.join(required)}, ...)")
    header = lines[first]
    delimiter = max((",", ";", "\t"), key=header.count)
    reader = csv.reader(io.StringIO("\n".join(lines[first:])), delimiter=delimiter)
    names = [c.strip().lower() for c in next(reader)]
    unknown = [c for c in names if c not in known]
    if unknown:
        raise QueryError(f"{path}: line {first + 1}: unknown column(s) {', '.join(repr(c) for c in unknown)}; "
                         f"known columns: {', '.join(known)}")
    dupes = sorted({c for c in names if names.count(c) > 1})
    if dupes:
        raise QueryError(f"{path}: line {first + 1}: column(s) {', '.join(map(repr, dupes))} appear twice")
    missing = [c for c in required if c not in names]
    if missing:
        raise QueryError(f"{path}: line {first + 1}: the header lacks column(s) {', '.join(map(repr, missing))} "
                         f"(header: {header.strip()!r})")
    rows = []
    for offset, cells in enumerate(reader, start=1):
        line = first + 1 + offset
        if not any(c.strip() for c in cells) or cells[0].lstrip().startswith("#"):
            continue
        if len(cells) > len(names):
            raise QueryError(f"{path}: line {line}: {len(cells)} cells but the header names {len(names)} columns")
        rows.append(_Row(path, line, {n: (cells[k].strip() if k < len(cells) else "") for k, n in enumerate(names)}))
    if not rows:
        raise QueryError(f"{path}: the {what} file has a header but no rows")
    return rows


def _image_path(row: _Row) -> tuple[str, Path]:
    name = row.text("image")
    if name is None:
        raise row.error("image", "no image file named")
    p = Path(name)
    return name, (p if p.is_absolute() else row.path.parent / p)


def _image_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from the file header, or None when it cannot be read as an image."""
    from PIL import Image
    try:
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except (OSError, ValueError, Image.DecompressionBombError):
        return None


# ---------------------------------------------------------------------------------------------------- queries
def read_queries(path: str | Path, *, default_fov_deg: float | None = None,
                 default_gnss_sigma_m: float | None = None,
                 default_heading_sigma_deg: float = DEFAULT_HEADING_SIGMA_DEG,
                 on_bad_image: str = "error") -> list[Query]:
    """The queries of a query metadata CSV (format: this module's docstring), in file order.

    Args:
        path: the CSV; image paths are relative to its folder.
        default_fov_deg: horizontal FOV for rows without intrinsics (None: no camera, the pipeline's default).
        default_gnss_sigma_m: sigma for rows with lat/lon but no ``gnss_sigma_m`` (None: such a row is an error).
        default_heading_sigma_deg: the compass sigma of rows without ``heading_sigma_deg``.
        on_bad_image: "error" raises on an image that is missing or unreadable; "keep" keeps the query without a
            camera, so that localising it fails with the image's own error (a batch goes on).

    Raises:
        QueryError: naming the file, line and column of the first bad cell.
    """
    if on_bad_image not in ("error", "keep"):
        raise UsageError(f"{{name}} must be 'error' or 'keep', got {on_bad_image!r}", argument="on_bad_image")
    rows = _read_rows(path, QUERY_COLUMNS, ("image",), "query metadata")
    out: list[Query] = []
    seen: dict[str, int] = {}
    for row in rows:
        name, image = _image_path(row)
        if name in seen:
            raise row.error("image", f"{name!r} is listed twice (first on line {seen[name]})")
        seen[name] = row.line
        size = _image_size(image)
        if size is None and on_bad_image == "error":
            why = "not found" if not image.exists() else "not a readable image"
            raise row.error("image", f"{image}: {why}")
        camera = _query_camera(row, size, default_fov_deg)
        gnss = _gnss(row, default_gnss_sigma_m)
        heading = row.number("heading")
        sigma = row.number("heading_sigma_deg", minimum=0.0)
        if sigma is not None and heading is None:
            raise row.error("heading_sigma_deg", "a heading sigma without a heading")
        out.append(Query(image=str(image), camera=camera, heading_deg=heading,
                         heading_sigma_deg=default_heading_sigma_deg if sigma is None else sigma, gnss=gnss,
                         id=name))
    return out


def _query_camera(row: _Row, size: tuple[int, int] | None, default_fov_deg: float | None):
    from solvers import Camera

    given = [c for c in INTRINSICS if row.has(c)]
    if given and len(given) < 4:
        lacking = [c for c in INTRINSICS if c not in given]
        raise row.error(lacking[0], f"intrinsics need all of fx, fy, cx, cy; this row lacks {', '.join(lacking)}")
    if given and row.has("fov"):
        raise row.error("fov", "give fx, fy, cx, cy or fov, not both")
    fov = row.number("fov", minimum=0.0, exclusive=True)
    if fov is not None and fov >= 180.0:
        raise row.error("fov", f"{fov:g} must be below 180 degrees")
    if given:
        fx, fy = (row.number(c, minimum=0.0, exclusive=True) for c in ("fx", "fy"))
        cx, cy = row.number("cx"), row.number("cy")
        return None if size is None else Camera(fx, fy, cx, cy, *size)
    fov = fov if fov is not None else default_fov_deg
    if fov is None or size is None:
        return None
    return Camera.from_fov(fov, *size)


def _gnss(row: _Row, default_sigma: float | None) -> GnssFix | None:
    lat, lon = row.number("lat", minimum=-90.0, maximum=90.0), row.number("lon", minimum=-180.0, maximum=180.0)
    sigma = row.number("gnss_sigma_m", minimum=0.0, exclusive=True)
    if (lat is None) != (lon is None):
        raise row.error("lon" if lon is None else "lat", "lat and lon go together: give both or neither")
    if lat is None:
        if sigma is not None:
            raise row.error("gnss_sigma_m", "a GNSS sigma without lat/lon")
        return None
    if sigma is None:
        sigma = default_sigma
    if sigma is None:
        raise row.error("gnss_sigma_m", "a GNSS fix (lat, lon) needs its accuracy: add a gnss_sigma_m column "
                                        "(1 sigma per axis, metres)")
    return GnssFix(lat, lon, float(sigma))


# ---------------------------------------------------------------------------------------------------- truth
def read_truth(path: str | Path, frame: Any = None) -> dict[str, Truth]:
    """The ground truth of a truth CSV (format: this module's docstring) as {image key: Truth}.

    Keys are the resolved image paths (``str``), so they match :func:`read_queries`' images wherever the two files
    live; see :func:`attach_truth`. ``frame`` (a :class:`peng_geo.geo.LocalFrame`, e.g. ``graph.frame``) converts
    lat/lon rows; it may be None when every row gives x, y (z).

    Raises:
        QueryError: naming the file, line and column of the first bad cell.
    """
    from peng_geo.errors import GeoError
    from peng_geo.imagery import camera_rotation
    from solvers import Pose

    rows = _read_rows(path, TRUTH_COLUMNS, ("image",), "ground-truth")
    out: dict[str, Truth] = {}
    lines: dict[str, int] = {}
    for row in rows:
        name, image = _image_path(row)
        key = _key(image)
        if key in out:
            raise row.error("image", f"{name!r} is listed twice (first on line {lines[key]})")
        lines[key] = row.line
        geo = [c for c in ("lat", "lon") if row.has(c)]
        local = [c for c in ("x", "y") if row.has(c)]
        if geo and (local or row.has("z")):
            raise row.error("x" if local else "z", "give the position as lat, lon (height_m) or as x, y (z), "
                                                   "not both")
        if len(geo) == 1 or len(local) == 1:
            have = (geo or local)[0]
            other = {"lat": "lon", "lon": "lat", "x": "y", "y": "x"}[have]
            raise row.error(other, f"{have} without {other}")
        if geo:
            lat = row.number("lat", minimum=-90.0, maximum=90.0)
            lon = row.number("lon", minimum=-180.0, maximum=180.0)
            if frame is None:
                raise row.error("lat", "lat/lon truth needs the city's local frame (pass frame=graph.frame), or "
                                       "give x, y in that frame")
            try:
                x, y = (float(v) for v in frame.to_xy(lat, lon))
            except GeoError as exc:
                raise row.error("lat", str(exc)) from None
            z = row.number("height_m")
        elif local:
            if row.has("height_m"):
                raise row.error("height_m", "height_m goes with lat/lon; with x, y give z")
            x, y, z = row.number("x"), row.number("y"), row.number("z")
        else:
            raise row.error("lat", "no position: give lat, lon (height_m) or x, y (z)")
        position = np.array([x, y, math.nan if z is None else z])
        angles = [c for c in ("yaw", "pitch", "roll") if row.has(c)]
        pose = None
        if angles:
            if len(angles) < 3:
                lacking = [c for c in ("yaw", "pitch", "roll") if c not in angles]
                raise row.error(lacking[0], f"the orientation needs yaw, pitch and roll; this row lacks "
                                            f"{', '.join(lacking)}")
            yaw = row.number("yaw")
            pitch = row.number("pitch", minimum=-90.0, maximum=90.0)
            roll = row.number("roll")
            pose = Pose.from_center(camera_rotation(yaw, pitch, roll), np.nan_to_num(position, nan=0.0))
        out[key] = Truth(position=position, pose=pose)
    return out


def _key(image: Path) -> str:
    return str(Path(os.path.abspath(image)).resolve())


def attach_truth(queries: Iterable[Query], truth: dict[str, Truth], graph: Any = None,
                 source: str | Path = "the ground-truth file") -> list[Query]:
    """Each query with its :class:`Truth` (matched by resolved image path, else by file name when unique in the
    truth); with ``graph`` the truth also names its edge (the nearest one: the ``oracle`` back end reads it).

    Raises:
        QueryError: some query has no truth row (the message names the first few).
    """
    by_name: dict[str, list[str]] = {}
    for key in truth:
        by_name.setdefault(Path(key).name, []).append(key)
    out, missing = [], []
    for q in queries:
        key = _key(Path(q.image)) if isinstance(q.image, (str, os.PathLike)) else None
        t = truth.get(key) if key is not None else None
        if t is None and key is not None and len(by_name.get(Path(key).name, [])) == 1:
            t = truth[by_name[Path(key).name][0]]
        if t is None:
            missing.append(q.id)
            continue
        if graph is not None and t.edge is None:
            t = replace(t, edge=_nearest_edge(graph, t.position))
        out.append(replace(q, truth=t))
    if missing:
        names = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise QueryError(f"{source}: no ground truth for {len(missing)} of {len(missing) + len(out)} queries "
                         f"({names}); add a row per query image")
    return out


def _nearest_edge(graph: Any, position: np.ndarray) -> int | None:
    if not graph.edges:
        return None
    return int(np.argmin(graph.distances_to_edges(np.asarray(position[:2], dtype=float))))


__all__ = ["read_queries", "read_truth", "attach_truth", "QUERY_COLUMNS", "TRUTH_COLUMNS"]
