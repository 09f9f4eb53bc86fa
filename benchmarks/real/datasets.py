"""Real photo data sets as photo cities.

The loaders read the data with :mod:`benchmarks.rpe.datasets` (``read_kitti``, ``read_strecha``; one reader per
format for both benchmarks) and re-express every camera in a right-handed east-north-up (ENU) frame, metres, so that
:func:`peng_geo.imagery.camera_rotation` conventions hold (yaw clockwise from north, pitch positive up):

* KITTI (world = camera 0: x right, y down, z forward): east = x, north = z, up = -y + 1.65 (the KITTI camera is
  1.65 m above the road). References every 8th frame (0, 8, ..., 48: 9.6 m apart), queries the 42 frames between.
* Strecha (world z points down, see the data's SOURCE.md): east = x, north = -y, up = -z, shifted so that the median
  camera is 1.6 m above the ground (the data has no ground: an assumption of a hand-held camera). Every other photo is
  a reference (0, 2, 4, ...), the photos between two references are the queries; castle-P19's cameras then pitch up
  ~9-10 deg with small roll.

The ENU frame's origin is the WGS84 point :data:`ORIGIN` (an arbitrary place; nothing depends on it), converted with
:class:`peng_geo.geo.LocalFrame`. Reference metadata is ``exact`` (the truth) or ``noisy``: GNSS-like positions with a
correlated error along the capture order (AR(1) per horizontal axis, sigma 1.5 m, correlation 0.9 between
neighbouring references) and compass yaws with sigma 2 deg; pitch, roll, height and intrinsics stay true. Seeded.

:func:`write_city` writes what a CLI user would: a city folder of reference images (symlinks into the data, never
copies into the repository) with the positions sidecar for ``peng-geo graph build --from images``, and apart from it
the query images with the query metadata CSV and the ground-truth CSV of :mod:`peng_geo.query_metadata`.
"""
from __future__ import annotations

import csv
import math
import os
import shutil
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from benchmarks.rpe.datasets import DatasetUnavailable, View, read_kitti, read_strecha, resolve_folder
from peng_geo.fileio import atomic_path
from peng_geo.geo import LocalFrame, angle_diff_deg
from peng_geo.imagery import camera_rotation, yaw_pitch_roll_deg
from solvers import Pose

ORIGIN = (48.0, 11.0)
KITTI_STEP = 8
KITTI_CAMERA_HEIGHT_M = 1.65
STRECHA_CAMERA_HEIGHT_M = 1.6
#: world -> ENU rotations (proper: det +1)
KITTI_TO_ENU = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
STRECHA_TO_ENU = np.diag([1.0, -1.0, -1.0])

VARIANTS = ("exact", "noisy")
NOISE = {"sigma_m": 1.5, "rho": 0.9, "yaw_sigma_deg": 2.0}
#: The query sensors: a GNSS fix this far off the truth (a seeded direction per query) with this sigma, and a compass
#: this much clockwise of the true yaw with this sigma.
QUERY_GNSS_OFFSET_M, QUERY_GNSS_SIGMA_M = 20.0, 20.0
QUERY_HEADING_OFFSET_DEG, QUERY_HEADING_SIGMA_DEG = 5.0, 5.0


@dataclass
class PhotoSet:
    """A real capture in an ENU frame: ``views`` in capture order (``pose`` = ``true_pose`` = the truth, ENU),
    ``refs`` the indices of the reference views, ``queries`` (query, reference before, reference after) indices."""

    name: str
    source: Path
    views: list[View]
    refs: list[int]
    queries: list[tuple[int, int, int]]
    description: str
    notes: dict = field(default_factory=dict)

    @property
    def frame(self) -> LocalFrame:
        return LocalFrame(*ORIGIN)

    def reference_views(self, variant: str, seed: int = 0) -> dict[int, View]:
        """{view index: the reference with its metadata pose} for ``variant`` "exact" or "noisy"."""
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
        refs = [self.views[i] for i in self.refs]
        if variant == "noisy":
            refs = noisy_metadata(refs, np.random.default_rng(np.random.SeedSequence([seed, _tag(self.name), 1])))
        return dict(zip(self.refs, refs))


def _tag(name: str) -> int:
    return zlib.crc32(name.encode())


def to_enu(view: View, rotation: np.ndarray, offset: np.ndarray) -> View:
    """``view`` with its poses in the ENU frame ``X_enu = rotation @ X_world + offset``."""
    def conv(p: Pose) -> Pose:
        return Pose.from_center(p.R @ rotation.T, rotation @ p.center + offset)
    return replace(view, pose=conv(view.pose), true_pose=conv(view.true_pose))


def noisy_metadata(refs: list[View], rng: np.random.Generator, sigma_m: float = NOISE["sigma_m"],
                   rho: float = NOISE["rho"], yaw_sigma_deg: float = NOISE["yaw_sigma_deg"]) -> list[View]:
    """References (capture order) with GNSS-like metadata: horizontal positions off by an AR(1) error along the
    order (stationary sigma ``sigma_m`` per axis, correlation ``rho`` between neighbours), yaws off by N(0,
    ``yaw_sigma_deg``); pitch, roll and height true. ``true_pose`` keeps the truth."""
    n = len(refs)
    err = np.zeros((n, 2))
    for k in range(n):
        fresh = rng.normal(0.0, sigma_m, 2)
        err[k] = fresh if k == 0 else rho * err[k - 1] + math.sqrt(1.0 - rho * rho) * fresh
    dyaw = rng.normal(0.0, yaw_sigma_deg, n)
    out = []
    for v, e, dy in zip(refs, err, dyaw):
        yaw, pitch, roll = yaw_pitch_roll_deg(v.true_pose.R)
        c = v.true_pose.center + np.array([e[0], e[1], 0.0])
        out.append(replace(v, pose=Pose.from_center(camera_rotation(yaw + dy, pitch, roll), c)))
    return out


# ---------------------------------------------------------------------------------------------------- loaders
def load_kitti_photos(root: Path, step: int = KITTI_STEP) -> PhotoSet:
    """KITTI odometry folder (or a data root holding ``kitti-seq1``): references every ``step`` frames, queries every
    frame strictly between two references."""
    folder = resolve_folder(Path(root), "kitti-seq1", "poses.txt")
    camera, poses, images = read_kitti(folder)
    frames = sorted(images)
    offset = np.array([0.0, 0.0, KITTI_CAMERA_HEIGHT_M])
    views = [to_enu(View(f"{folder.name}/{images[k].name}", images[k], camera, poses[k], poses[k]), KITTI_TO_ENU,
                    offset) for k in frames]
    refs = list(range(0, len(frames), step))
    queries = [(q, a, b) for a, b in zip(refs, refs[1:]) for q in range(a + 1, b)]
    spacing = float(np.median([np.linalg.norm(views[b].pose.center - views[a].pose.center)
                               for a, b in zip(refs, refs[1:])]))
    return PhotoSet("kitti", folder, views, refs, queries,
                    f"KITTI {folder.name}: references every {step} frames ({spacing:.1f} m), {len(queries)} queries "
                    "between", {"step": step, "spacing_m": spacing, "to_enu": "east = x, north = z, up = -y + 1.65"})


def load_strecha_photos(root: Path) -> PhotoSet:
    """A Strecha folder (or a data root holding ``strecha-castle-p19``): every other photo a reference, the photos
    between two references the queries."""
    folder = resolve_folder(Path(root), "strecha-castle-p19", "cameras")
    by_id = read_strecha(folder)
    ids = sorted(by_id)
    up = np.array([(STRECHA_TO_ENU @ by_id[i].pose.center)[2] for i in ids])
    offset = np.array([0.0, 0.0, STRECHA_CAMERA_HEIGHT_M - float(np.median(up))])
    views = [to_enu(by_id[i], STRECHA_TO_ENU, offset) for i in ids]
    position = {i: k for k, i in enumerate(ids)}
    refs = [position[i] for i in ids[::2]]
    queries = [(position[i], position[i - 1], position[i + 1]) for i in ids[1::2]
               if i - 1 in position and i + 1 in position and position[i - 1] in refs and position[i + 1] in refs]
    if not queries:
        raise DatasetUnavailable(f"Strecha folder {folder} has no photo between two references")
    spacing = float(np.median([np.linalg.norm(views[b].pose.center - views[a].pose.center)
                               for a, b in zip(refs, refs[1:])]))
    return PhotoSet("strecha", folder, views, refs, queries,
                    f"Strecha {folder.name}: every other photo a reference ({spacing:.1f} m apart), {len(queries)} "
                    "queries between", {"spacing_m": spacing,
                                        "to_enu": f"east = x, north = -y, up = -z + {offset[2]:.3f} (median camera "
                                                  f"{STRECHA_CAMERA_HEIGHT_M} m above an assumed ground)"})


LOADERS = {"kitti": load_kitti_photos, "strecha": load_strecha_photos}


# ---------------------------------------------------------------------------------------------------- files
@dataclass(frozen=True)
class CityFiles:
    """Where :func:`write_city` put a photo city's inputs: the city folder is its reference image folder (``graph
    build --from images CITY ... --out CITY/graph.json``: node images are paths relative to it); the query images and
    their CSVs live in a folder of their own, outside the city (``graph build`` reads its folder recursively)."""

    city: Path
    positions: Path       # the references' sidecar (in the city folder)
    queries: Path         # query metadata CSV (images beside it, under images/)
    truth: Path           # ground-truth CSV

    @property
    def references(self) -> Path:
        return self.city


def _place(src: Path, dst: Path) -> None:
    """A symlink to ``src`` at ``dst`` (a copy where links are not possible)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.is_symlink() or dst.exists():
        dst.unlink()
    try:
        os.symlink(Path(src).resolve(), dst)
    except OSError:
        shutil.copyfile(src, dst)


def _write_csv(path: Path, header: list[str], rows: list[list]) -> None:
    with atomic_path(path) as tmp, open(tmp, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows([[_fmt(v) for v in r] for r in rows])


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.10f}".rstrip("0").rstrip(".") if math.isfinite(v) else ""
    return str(v)


def _image_name(view: View) -> str:
    return Path(view.image).name


def pose_row(pose: Pose, frame: LocalFrame) -> tuple[float, float, float, float, float, float]:
    """(lat, lon, height_m, yaw, pitch, roll) of a world-to-camera ENU pose."""
    c = pose.center
    lat, lon = frame.to_latlon(c[:2])
    yaw, pitch, roll = yaw_pitch_roll_deg(pose.R)
    return float(lat), float(lon), float(c[2]), yaw, pitch, roll


def write_city(ds: PhotoSet, variant: str, city: Path, queries_dir: Path, seed: int = 0) -> CityFiles:
    """A photo city's inputs: in ``city`` the reference images (symlinks) and ``positions.csv`` (name, lat, lon,
    heading, pitch, roll, height_m, fx, fy, cx, cy from the reference metadata of ``variant``); in ``queries_dir``
    the query images (``images/``, symlinks), ``queries.csv`` (GNSS fix truth + 20 m in a seeded direction, sigma
    20 m; heading truth + 5 deg, sigma 5 deg; the true intrinsics) and ``truth.csv`` (lat, lon, height_m, yaw, pitch,
    roll)."""
    frame = ds.frame
    city, queries_dir = Path(city), Path(queries_dir)
    city.mkdir(parents=True, exist_ok=True)
    queries_dir.mkdir(parents=True, exist_ok=True)
    files = CityFiles(city, city / "positions.csv", queries_dir / "queries.csv", queries_dir / "truth.csv")
    refs = ds.reference_views(variant, seed)
    rows = []
    for i, v in refs.items():
        _place(Path(v.image), city / _image_name(v))
        lat, lon, h, yaw, pitch, roll = pose_row(v.pose, frame)
        c = v.camera
        rows.append([_image_name(v), lat, lon, yaw, pitch, roll, h, c.fx, c.fy, c.cx, c.cy])
    _write_csv(files.positions, ["name", "lat", "lon", "heading", "pitch", "roll", "height_m", "fx", "fy", "cx", "cy"],
               rows)
    qrows, trows = [], []
    for q, _, _ in ds.queries:
        v = ds.views[q]
        rel = f"images/{_image_name(v)}"
        _place(Path(v.image), queries_dir / rel)
        lat, lon, h, yaw, pitch, roll = pose_row(v.true_pose, frame)
        rng = np.random.default_rng(np.random.SeedSequence([seed, _tag(ds.name), 2, q]))
        a = rng.uniform(0.0, 2.0 * math.pi)
        fix = v.true_pose.center[:2] + QUERY_GNSS_OFFSET_M * np.array([math.sin(a), math.cos(a)])
        glat, glon = frame.to_latlon(fix)
        c = v.camera
        qrows.append([rel, float(glat), float(glon), QUERY_GNSS_SIGMA_M, (yaw + QUERY_HEADING_OFFSET_DEG) % 360.0,
                      QUERY_HEADING_SIGMA_DEG, c.fx, c.fy, c.cx, c.cy])
        trows.append([rel, lat, lon, h, yaw, pitch, roll])
    _write_csv(files.queries, ["image", "lat", "lon", "gnss_sigma_m", "heading", "heading_sigma_deg", "fx", "fy",
                               "cx", "cy"], qrows)
    _write_csv(files.truth, ["image", "lat", "lon", "height_m", "yaw", "pitch", "roll"], trows)
    return files


def reference_metadata_error(ds: PhotoSet, variant: str, seed: int = 0) -> dict[str, float]:
    """Median / max horizontal position error (m) and median yaw error (deg) of the references' metadata."""
    refs = ds.reference_views(variant, seed)
    pos = [float(np.linalg.norm((v.pose.center - v.true_pose.center)[:2])) for v in refs.values()]
    yaw = [float(angle_diff_deg(yaw_pitch_roll_deg(v.pose.R)[0], yaw_pitch_roll_deg(v.true_pose.R)[0]))
           for v in refs.values()]
    return {"position_median_m": float(np.median(pos)), "position_max_m": float(np.max(pos)),
            "yaw_median_deg": float(np.median(yaw))}


__all__ = ["PhotoSet", "CityFiles", "LOADERS", "VARIANTS", "load_kitti_photos", "load_strecha_photos", "write_city",
           "noisy_metadata", "to_enu", "pose_row", "reference_metadata_error", "ORIGIN"]
