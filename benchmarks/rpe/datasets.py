"""Data sets for the relative pose benchmark: each loader turns a folder into :class:`Item` s, a query view with its
ground truth plus posed reference views, nearest pair first.

* :func:`load_synthetic` -- a generated synthetic city (``peng-geo synth``): each query against the crops of the
  reference panoramas around it on its edge, cut at the query's compass heading (its yaw; synthetic queries carry no
  compass noise) and at the query's FOV, at the panorama's native resolution. ``metadata="exact"`` poses the
  references with the manifest's truth, ``"stored"`` with graph.json's noisy GNSS / yaw metadata (the same crops:
  only the poses the solvers are given differ).
* :func:`load_kitti` -- the KITTI odometry layout (``calib.txt``, ``poses.txt``, ``image_l/``): references every
  ``step`` frames (default: the step nearest to ``spacing_m`` = 10 m, like StreetLearn), queries the frames between.
* :func:`load_strecha` -- Strecha's layout (``images/NNNN.jpg``, ``cameras/NNNN.jpg.camera``): triplets
  (i-1, i, i+1) for triangulate + PnP (query i; outer references i-2, i+2), or pairs (i, i+1) for relative pose.

Every item is in the validation split when its index (in loader order) is a multiple of ``VALIDATION_EVERY``;
thresholds are chosen on those items only and never on the items reported (the ``test`` split).
"""
from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Union

import numpy as np

from benchmarks.rpe.metrics import reference_offset_m
from solvers import Camera, Pose, camera_rotation

VALIDATION_EVERY = 4
REPO_ROOT = Path(__file__).resolve().parents[2]

ImageSource = Union[Path, Callable[[], np.ndarray]]
"""A view's pixels: an image file, or a function returning an (H, W, 3) uint8 RGB array (a panorama crop)."""


class DatasetUnavailable(RuntimeError):
    """A data set's folder is missing or incomplete; the message says what to put where."""


@dataclass(frozen=True)
class View:
    """One posed image. ``name`` is unique and stable (the cache key); ``pose`` is world-to-camera as the method is
    given it (reference metadata), ``true_pose`` the ground truth (equal to ``pose`` where metadata is exact)."""

    name: str
    image: ImageSource
    camera: Camera
    pose: Pose
    true_pose: Pose

    def load(self) -> np.ndarray | Path:
        """What a matcher accepts: the path, or the (H, W, 3) array a crop function returns."""
        return self.image if isinstance(self.image, Path) else self.image()


@dataclass(frozen=True)
class Item:
    """A query and its references: ``refs[0], refs[1]`` the neighbouring pair (bracketing the query where the data
    has it), then outer references (``refs[2]`` beyond ``refs[0]``, ``refs[3]`` beyond ``refs[1]``) when present."""

    id: str
    query: View
    refs: tuple[View, ...]
    split: str  # "val" or "test"


@dataclass
class Dataset:
    """A named list of items, with a one-line description of what it is."""

    name: str
    items: list[Item]
    description: str
    notes: dict = field(default_factory=dict)

    def split(self, which: str) -> list[Item]:
        """The items of one split ("val" or "test")."""
        return [it for it in self.items if it.split == which]


def metadata_offset(ds: Dataset, split: str = "test") -> dict[str, float] | None:
    """The reference metadata's own error over one split: median and p90 (m) of each item's
    :func:`~benchmarks.rpe.metrics.reference_offset_m`; None where the metadata is the truth (every offset 0).
    Read beside the position errors of the rows: it is roughly where a method that trusts the metadata lands."""
    offsets = np.array([reference_offset_m(np.array([r.pose.center - r.true_pose.center for r in it.refs]))
                        for it in ds.split(split)])
    if len(offsets) == 0 or not np.any(offsets > 0):
        return None
    return {"median_m": float(np.median(offsets)), "p90_m": float(np.percentile(offsets, 90))}


def split_of(index: int) -> str:
    """'val' for every ``VALIDATION_EVERY``-th item (index 0, 4, 8, ...), else 'test'."""
    return "val" if index % VALIDATION_EVERY == 0 else "test"


def default_data_root() -> Path:
    """$PENG_GEO_DATA, else ../shared/data beside the repository (as tests/conftest.py)."""
    return Path(os.environ.get("PENG_GEO_DATA", REPO_ROOT.parent / "shared" / "data"))


def resolve_folder(path: Path, default_name: str, marker: str) -> Path:
    """``path`` itself when it holds ``marker``, else ``path / default_name`` (a data root)."""
    path = Path(path)
    return path if (path / marker).exists() else path / default_name


def _finish(name: str, items: list[Item], description: str, limit: int | None, notes: dict | None = None) -> Dataset:
    if limit is not None:
        items = items[:limit]
    return Dataset(name, items, description, notes or {})


# ---------------------------------------------------------------------------------------------------- KITTI
def read_kitti(root: Path) -> tuple[Camera, dict[int, Pose], dict[int, Path]]:
    """KITTI odometry folder -> (left camera, {frame: world-to-camera pose}, {frame: image path})."""
    for rel in ("calib.txt", "poses.txt", "image_l"):
        if not (root / rel).exists():
            raise DatasetUnavailable(f"KITTI folder {root} lacks {rel} (expected calib.txt, poses.txt, image_l/)")
    P0 = np.array((root / "calib.txt").read_text().split()[:12], float).reshape(3, 4)
    images = {int(p.stem): p for p in sorted((root / "image_l").glob("*.png"))}
    if not images:
        raise DatasetUnavailable(f"KITTI folder {root}/image_l holds no PNG frames")
    import cv2
    h, w = cv2.imread(str(next(iter(images.values()))), cv2.IMREAD_UNCHANGED).shape[:2]
    poses = {}
    for k, line in enumerate(l for l in (root / "poses.txt").read_text().splitlines() if l.strip()):
        T = np.array(line.split(), float).reshape(3, 4)  # camera-to-world
        poses[k] = Pose.from_center(T[:, :3].T, T[:, 3])
    return Camera.from_matrix(P0[:, :3], w, h), poses, {k: p for k, p in images.items() if k in poses}


def kitti_step(poses: dict[int, Pose], spacing_m: float) -> int:
    """The reference step in frames whose mean spacing is nearest ``spacing_m`` (>= 1)."""
    frames = sorted(poses)
    centres = np.array([poses[k].center for k in frames])
    per_frame = float(np.median(np.linalg.norm(np.diff(centres, axis=0), axis=1)))
    return max(1, int(round(spacing_m / per_frame)))


def load_kitti(root: Path, spacing_m: float = 10.0, step: int | None = None, limit: int | None = None,
               name: str = "kitti") -> Dataset:
    """References every ``step`` frames (default from ``spacing_m``), queries every frame strictly between two."""
    root = resolve_folder(root, "kitti-seq1", "poses.txt")
    camera, poses, images = read_kitti(root)
    step = step or kitti_step(poses, spacing_m)
    frames = sorted(images)
    refs = frames[::step]
    tag = root.name

    def view(k: int) -> View:
        return View(f"{tag}/{images[k].name}", images[k], camera, poses[k], poses[k])

    items = []
    for j in range(len(refs) - 1):
        a, b = refs[j], refs[j + 1]
        outer = [view(refs[j - 1])] if j >= 1 else []
        outer_b = [view(refs[j + 2])] if j + 2 < len(refs) else []
        for k in range(a + 1, b):
            n = len(items)
            items.append(Item(f"{tag}/{k:06d}", view(k), (view(a), view(b), *outer, *outer_b), split_of(n)))
    spacing = float(np.median([np.linalg.norm(poses[refs[j + 1]].center - poses[refs[j]].center)
                               for j in range(len(refs) - 1)]))
    return _finish(name, items, f"KITTI {tag}: references every {step} frames ({spacing:.1f} m), queries between",
                   limit, {"step": step, "spacing_m": spacing, "cache": tag})


# ---------------------------------------------------------------------------------------------------- Strecha
def read_strecha_camera(path: Path) -> tuple[Camera, Pose]:
    """K (rows 1-3), distortion (4), camera-to-world R (5-7), centre C (8), size (9) -> (Camera, world-to-camera)."""
    rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    K, R_c2w = np.array(rows[0:3], float), np.array(rows[4:7], float)
    C, (w, h) = np.array(rows[7], float), map(int, rows[8])
    return Camera.from_matrix(K, w, h), Pose.from_center(R_c2w.T, C)


def read_strecha(root: Path) -> dict[int, View]:
    """Strecha folder -> {image number: View} for every image with a camera file."""
    cams = sorted((root / "cameras").glob("*.camera")) if (root / "cameras").is_dir() else []
    if not cams or not (root / "images").is_dir():
        raise DatasetUnavailable(f"Strecha folder {root} lacks cameras/*.camera or images/")
    views = {}
    for path in cams:
        image = root / "images" / path.name[: -len(".camera")]
        if image.is_file():
            camera, pose = read_strecha_camera(path)
            views[int(image.stem)] = View(f"{root.name}/{image.name}", image, camera, pose, pose)
    return views


def load_strecha(root: Path, mode: str = "triplets", limit: int | None = None, name: str | None = None) -> Dataset:
    """``mode="triplets"``: query i, references (i-1, i+1, i-2, i+2 where present); ``"pairs"``: query i+1, ref i."""
    root = resolve_folder(root, "strecha-fountain-p11", "cameras")
    views = read_strecha(root)
    ids = sorted(views)
    items = []
    if mode == "triplets":
        for i in ids:
            if i - 1 in views and i + 1 in views:
                outer = tuple(views[k] for k in (i - 2, i + 2) if k in views)
                items.append(Item(f"{root.name}/{i:04d}", views[i], (views[i - 1], views[i + 1], *outer),
                                  split_of(len(items))))
    elif mode == "pairs":
        for i in ids:
            if i + 1 in views:
                items.append(Item(f"{root.name}/{i:04d}-{i + 1:04d}", views[i + 1], (views[i],),
                                  split_of(len(items))))
    else:
        raise ValueError(f"mode must be 'triplets' or 'pairs', got {mode!r}")
    desc = {"triplets": "query i against (i-1, i+1) [and i-2, i+2]", "pairs": "relative pose of pairs (i, i+1)"}[mode]
    return _finish(name or ("strecha" if mode == "triplets" else "strecha-pairs"), items,
                   f"Strecha {root.name}: {desc}", limit, {"cache": root.name})


# ---------------------------------------------------------------------------------------------------- synthetic
def bracketing_nodes(chain: list[int], offsets: list[float], along_m: float) -> tuple[list[int], list[int]]:
    """Nodes of an edge around ``along_m``: ([before, after], [outer before, outer after] where they exist).

    ``chain`` (K,) node indices u, secondaries..., v; ``offsets`` (K,) metres along the edge, increasing."""
    k = int(np.searchsorted(offsets, along_m))
    k = min(max(k, 1), len(chain) - 1)
    outer = ([chain[k - 2]] if k >= 2 else []) + ([chain[k + 1]] if k + 1 < len(chain) else [])
    return [chain[k - 1], chain[k]], outer


@functools.lru_cache(maxsize=8)
def _panorama(path: str) -> np.ndarray:
    from peng_geo.imagery import load_image
    return load_image(path)


def _crop_fn(pano_path: Path, pano_yaw_deg: float, hfov_deg: float, yaw_deg: float,
             size: tuple[int, int]) -> Callable[[], np.ndarray]:
    def crop() -> np.ndarray:
        from peng_geo.imagery import perspective_crop
        return perspective_crop(_panorama(str(pano_path)), pano_yaw_deg, hfov_deg, yaw_deg, size=size).image
    return crop


def load_synthetic(root: Path, metadata: str = "exact", limit: int | None = None, name: str | None = None,
                   crop: str = "query") -> Dataset:
    """A generated synthetic city; ``metadata`` "exact" (manifest truth) or "stored" (graph.json's noisy values).

    The crop of reference node n for query q is cut at the angle ``yaw_q - stored_yaw_n`` from the panorama's centre
    column (what a user can compute), so both variants match identical pixels; its world rotation is
    ``camera_rotation(yaw_n + yaw_q - stored_yaw_n)`` with ``yaw_n`` the true or the stored yaw. ``crop`` "query"
    cuts crops at the query's image size, "native" at the panorama's own angular resolution."""
    from peng_geo.errors import SynthError
    from peng_geo.synth import load_synth_city
    if metadata not in ("exact", "stored"):
        raise ValueError(f"metadata must be 'exact' or 'stored', got {metadata!r}")
    try:
        city = load_synth_city(root)
    except SynthError as exc:
        raise DatasetUnavailable(str(exc)) from None
    from peng_geo.geo import LocalFrame
    frame = LocalFrame(city.config["frame"]["lat0"], city.config["frame"]["lon0"])  # the truth's frame
    stored_xy = frame.to_xy(np.array([n.stored_lat for n in city.nodes]), np.array([n.stored_lon for n in city.nodes]))
    pano_w = int(city.config["pano_size"][0])
    tag = f"synth-{city.config['preset']}-{city.config['seed']}-{city.config['difficulty']}"
    true_graph = city.true_graph()  # q.along_m is along the TRUE edge (graph.json's offsets carry the noise)
    items = []
    for q in city.queries[: limit if limit is not None else None]:
        edge = true_graph.edges[q.edge]
        near, outer = bracketing_nodes([edge.u, *edge.secondary, edge.v],
                                       [0.0, *edge.offsets_m, edge.length_m], q.along_m)
        hfov = q.camera.hfov_deg
        w = int(round(pano_w * hfov / 360.0)) if crop == "native" else q.camera.width
        size = (w, int(round(w * q.camera.height / q.camera.width)))
        cam = Camera.from_fov(hfov, *size)
        refs = []
        for n in (*near, *outer):
            node = city.nodes[n]
            rel = q.yaw_deg - node.stored_yaw_deg
            true_pose = Pose.from_center(camera_rotation(node.yaw_deg + rel), node.pose.center)
            if metadata == "exact":
                pose = true_pose
            else:
                pose = Pose.from_center(camera_rotation(q.yaw_deg),
                                        np.array([*stored_xy[n], node.pose.center[2]]))
            refs.append(View(f"{tag}/crop{w}/{q.id}/{node.id}", _crop_fn(node.panorama, node.stored_yaw_deg, hfov,
                                                                      q.yaw_deg, size), cam, pose, true_pose))
        query = View(f"{tag}/query/{q.id}", q.image, q.camera, q.pose, q.pose)
        items.append(Item(f"{tag}/{q.id}", query, tuple(refs), split_of(len(items))))
    return Dataset(name or ("synthetic" if metadata == "exact" else "synthetic-stored"), items,
                   f"synthetic {city.config['preset']} city ({city.config['difficulty']}), {metadata} reference "
                   f"metadata, {len(items)} queries", {"root": str(root), "cache": tag})


LOADERS = {"synthetic": load_synthetic, "kitti": load_kitti, "strecha": load_strecha}
