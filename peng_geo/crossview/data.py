"""Street / satellite pairs for training and evaluating the cross-view encoders.

A :class:`PairSet` is N locations, each with a street-level source (an equirectangular panorama, cropped on demand
to a perspective view at any yaw and field of view, or one fixed perspective image) and a north-up satellite tile,
plus optional positions in metres (for hard negatives by GPS distance). Implementations:

* :class:`SynthPairs` -- a synthetic city (``peng-geo synth``): every node's panorama against its tile;
* :class:`CsvPairs` -- a CVUSA-layout CSV (rows ``aerial path, ground path[, more columns]`` relative to the CSV's
  folder, as CVUSA's ``splits/train-19zl.csv`` lists ``bingmap/...``, ``streetview/...``); optional 3rd/4th
  numeric columns are read as latitude, longitude;
* :class:`VigorPairs` -- a VIGOR-layout split file (``splits/<City>/*.txt``: panorama name, positive satellite name,
  its pixel offset, semi-positives...), images under ``<root>/<City>/{panorama,satellite}/``; positions from the
  satellite file names (``satellite_<lat>_<lon>.png``); the positive's pixel offset is not used;
* :class:`ArrayPairs` -- arrays in memory.

Every path read from a CSV, split file or manifest must lie inside its folder (CSV: the CSV's folder or ``root``;
VIGOR: ``<root>/<City>/panorama`` and ``.../satellite``): an absolute path elsewhere or a ``..`` climbing out raises
``OutsidePathError`` naming the file, line and path before it is looked at, unless outside paths are allowed
(``PENG_GEO_ALLOW_OUTSIDE_PATHS=1``, ``--allow-outside-paths``; :func:`peng_geo.fileio.resolve_inside`).

Panorama convention: the centre column faces ``pano_centre_bearing_deg`` (StreetLearn/synthetic: the node's yaw;
CVUSA and VIGOR panoramas are taken as north-centred, ``0``, unless told otherwise). Panoramas wider than 2:1 (CVUSA's
1232 x 224 band) are padded above and below to 2:1 around the horizon before cropping.
"""
from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch

from peng_geo.crossview.model import ModelSpec
from peng_geo.errors import CrossViewError
from peng_geo.fileio import resolve_inside
from peng_geo.imagery import load_image, perspective_crop

FOVS = (70.0, 90.0, 120.0)


# ---------------------------------------------------------------------------------------------- image preparation
def to_tensor(images: Sequence[np.ndarray], size: tuple[int, int]) -> torch.Tensor:
    """RGB uint8 images (any sizes) -> float tensor (B, 3, h, w) in [0, 1], resized to ``size`` = (w, h)."""
    w, h = size
    out = np.empty((len(images), h, w, 3), np.uint8)
    for k, im in enumerate(images):
        im = np.asarray(im)
        if im.ndim != 3 or im.shape[2] != 3:
            raise CrossViewError(f"images must be RGB (H, W, 3), got shape {im.shape}")
        out[k] = im if im.shape[:2] == (h, w) else cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(out).permute(0, 3, 1, 2).float().div_(255.0)


def satellite_view(tile: np.ndarray, size: tuple[int, int], rotation_deg: float | None) -> np.ndarray:
    """The satellite encoder's input from a north-up tile.

    ``rotation_deg=None``: the whole tile, resized (north up). A number: the tile turned so that bearing
    ``rotation_deg`` (clockwise from north) points up, and its central 1/sqrt(2) cut out (no empty corners at any
    angle), resized to ``size`` = (w, h)."""
    tile = np.asarray(tile)
    w, h = size
    if rotation_deg is None:
        return cv2.resize(tile, (w, h), interpolation=cv2.INTER_AREA)
    side = min(tile.shape[:2]) / math.sqrt(2.0)
    cx, cy = (tile.shape[1] - 1) / 2.0, (tile.shape[0] - 1) / 2.0
    # OpenCV's positive angle turns the image counter-clockwise: bearing r (r clockwise from up) comes up.
    M = cv2.getRotationMatrix2D((cx, cy), float(rotation_deg), w / side)
    M[:, 2] += np.array([(w - 1) / 2.0, (h - 1) / 2.0]) - np.array([cx, cy])
    return cv2.warpAffine(tile, M, (w, h), flags=cv2.INTER_AREA if w < side else cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REFLECT)


def to_equirect(pano: np.ndarray) -> np.ndarray:
    """A 360-degree panorama as W x W/2: a band wider than 2:1 (CVUSA) is padded with black above and below."""
    h, w = pano.shape[:2]
    if w == 2 * h:
        return pano
    if w > 2 * h:
        top = (w // 2 - h) // 2
        return cv2.copyMakeBorder(pano, top, w // 2 - h - top, 0, 0, cv2.BORDER_CONSTANT, value=0)
    raise CrossViewError(f"a panorama must be at least twice as wide as high, got {w} x {h}")


@dataclass(frozen=True)
class Sample:
    """How one location is shown: the street view's bearing and field of view (None for a fixed image)."""

    yaw_deg: float | None
    hfov_deg: float | None


# ---------------------------------------------------------------------------------------------- pair sets
class PairSet:
    """N street / satellite locations. Subclasses fill ``items`` and implement the two loaders."""

    name = "pairs"
    positions: np.ndarray | None = None     # (N, 2) metres, or None

    def __len__(self) -> int:
        raise NotImplementedError

    def panorama(self, i: int) -> tuple[np.ndarray, float] | None:
        """(equirectangular panorama, bearing its centre column faces), or None for a fixed perspective image."""
        raise NotImplementedError

    def fixed_street(self, i: int) -> tuple[np.ndarray, float | None]:
        """(perspective image, its heading or None) for a location without a panorama."""
        raise CrossViewError(f"{self.name}: location {i} has no street image")

    def tile(self, i: int) -> np.ndarray:
        raise NotImplementedError

    yaw_policy = "uniform"                  # or "road": along the road either way (as the synthetic queries look)
    road_jitter_deg = 20.0

    def road_bearing(self, i: int) -> float | None:
        """The bearing of the road at location ``i`` (None when unknown)."""
        return None

    def sample(self, i: int, rng: np.random.Generator, fovs: Sequence[float] = FOVS) -> Sample:
        """A random view of location ``i``: a yaw uniform over the circle, or (``yaw_policy="road"``, where the
        road's bearing is known) along the road either way within +-``road_jitter_deg``; a field of view from
        ``fovs``."""
        u, flip, jitter = rng.uniform(0.0, 360.0), rng.integers(2), rng.uniform(-1.0, 1.0)
        fov = float(fovs[int(rng.integers(len(fovs)))])
        road = self.road_bearing(i) if self.yaw_policy == "road" else None
        yaw = float(u) if road is None else (road + 180.0 * int(flip) + self.road_jitter_deg * float(jitter)) % 360
        return Sample(yaw, fov)

    def street(self, i: int, s: Sample, size: tuple[int, int]) -> tuple[np.ndarray, float | None]:
        """(street image of size (w, h), its heading) as ``s`` says."""
        p = self.panorama(i)
        if p is None:
            return self.fixed_street(i)
        pano, centre = p
        crop = perspective_crop(pano, centre, s.hfov_deg, s.yaw_deg, size=size, interpolation=cv2.INTER_AREA)
        return crop.image, s.yaw_deg

    def pair(self, i: int, s: Sample, spec: ModelSpec) -> tuple[np.ndarray, np.ndarray]:
        street, heading = self.street(i, s, spec.street_size)
        rotation = (heading or 0.0) if spec.heading_aligned else None
        return street, satellite_view(self.tile(i), spec.satellite_size, rotation)


def _downsample_pano(pano: np.ndarray, width: int | None) -> np.ndarray:
    pano = to_equirect(pano)
    if width is None or pano.shape[1] <= width:
        return pano
    return cv2.resize(pano, (width, width // 2), interpolation=cv2.INTER_AREA)


class _Cached(PairSet):
    """Shared image loading: panoramas kept downsampled to ``pano_width`` (enough for the small crops trained on)."""

    def __init__(self, pano_width: int | None, cache: bool) -> None:
        self.pano_width, self.cache = pano_width, cache
        self._panos: dict[int, np.ndarray] = {}
        self._tiles: dict[int, np.ndarray] = {}

    def _pano(self, i: int, path: Path) -> np.ndarray:
        if i in self._panos:
            return self._panos[i]
        p = _downsample_pano(load_image(path), self.pano_width)
        if self.cache:
            self._panos[i] = p
        return p

    def _tile(self, i: int, path: Path) -> np.ndarray:
        if i in self._tiles:
            return self._tiles[i]
        t = load_image(path)
        if self.cache:
            self._tiles[i] = t
        return t


class SynthPairs(_Cached):
    """The nodes of a synthetic city: panorama (exact yaw from the manifest) against the node's satellite tile."""

    def __init__(self, city: str | Path, nodes: str | Sequence[int] = "all", pano_width: int | None = 512,
                 cache: bool = True) -> None:
        from peng_geo.synth import load_synth_city
        super().__init__(pano_width, cache)
        self.city = load_synth_city(city)
        self.name = f"synthetic city {city}"
        g = self.city.graph
        if isinstance(nodes, str):
            if nodes not in ("all", "primary", "secondary"):
                raise CrossViewError(f"nodes must be 'all', 'primary', 'secondary' or a list, got {nodes!r}")
            idx = {"all": np.arange(g.num_nodes), "primary": g.primary_indices(),
                   "secondary": g.secondary_indices()}[nodes]
        else:
            idx = np.asarray(nodes, int)
        self.nodes = [int(i) for i in idx]
        true = self.city.true_graph()
        self.positions = true.xy[self.nodes]

    def __len__(self) -> int:
        return len(self.nodes)

    def road_bearing(self, i: int) -> float:
        return float(self.city.nodes[self.nodes[i]].yaw_deg)   # synthetic panoramas face along the road

    def panorama(self, i: int) -> tuple[np.ndarray, float]:
        n = self.city.nodes[self.nodes[i]]
        return self._pano(i, n.panorama), n.yaw_deg

    def tile(self, i: int) -> np.ndarray:
        return self._tile(i, self.city.nodes[self.nodes[i]].satellite)


class CsvPairs(_Cached):
    """A CVUSA-layout CSV: ``aerial, ground[, lat, lon | anything]`` per row, paths relative to the CSV's folder
    (or to ``root``). A first row whose paths do not exist and that names no image is taken as a header."""

    def __init__(self, csv_path: str | Path, root: str | Path | None = None, pano_centre_bearing_deg: float = 0.0,
                 pano_width: int | None = 512, cache: bool = False) -> None:
        super().__init__(pano_width, cache)
        csv_path = Path(csv_path)
        if not csv_path.is_file():
            raise CrossViewError(f"CSV {csv_path} not found; expected rows 'aerial path, ground path' (CVUSA layout)")
        self.root = Path(root) if root is not None else csv_path.parent
        self.name = f"CSV {csv_path}"
        self.centre = float(pano_centre_bearing_deg)
        self.rows: list[tuple[Path, Path]] = []
        latlon: list[tuple[float, float] | None] = []
        with open(csv_path, newline="", encoding="utf-8-sig") as fh:
            for line_no, row in enumerate(csv.reader(fh), 1):
                row = [c.strip() for c in row]
                if not row or all(not c for c in row):
                    continue
                if len(row) < 2 or not row[0] or not row[1]:
                    raise CrossViewError(f"{csv_path}, line {line_no}: expected 'aerial path, ground path[, ...]', "
                                         f"got {','.join(row)!r}")
                where = f"{csv_path}, line {line_no}"   # confined before anything is looked at (exists, open)
                a = resolve_inside(self.root, row[0], what=f"{where}: aerial path")
                g = resolve_inside(self.root, row[1], what=f"{where}: ground path")
                if line_no == 1 and not a.exists() and not _looks_like_image(row[0]):
                    continue  # header
                for p, what in ((a, "aerial"), (g, "ground")):
                    if not p.is_file():
                        raise CrossViewError(f"{csv_path}, line {line_no}: {what} image {p} not found (paths are "
                                             f"relative to {self.root})")
                self.rows.append((a, g))
                latlon.append(_floats(row[2:4]))
        if not self.rows:
            raise CrossViewError(f"{csv_path}: no image rows; expected 'aerial path, ground path' per line")
        if all(ll is not None for ll in latlon):
            from peng_geo.geo import LocalFrame
            lat, lon = np.array([ll[0] for ll in latlon]), np.array([ll[1] for ll in latlon])
            self.positions = LocalFrame.centred_on(lat, lon).to_xy(lat, lon)

    def __len__(self) -> int:
        return len(self.rows)

    def _ground(self, i: int) -> np.ndarray:
        if i in self._panos:
            return self._panos[i]
        im = load_image(self.rows[i][1])
        if im.shape[1] >= 2 * im.shape[0]:
            im = _downsample_pano(im, self.pano_width)
        if self.cache:
            self._panos[i] = im
        return im

    def panorama(self, i: int) -> tuple[np.ndarray, float] | None:
        im = self._ground(i)
        return (im, self.centre) if im.shape[1] == 2 * im.shape[0] else None

    def fixed_street(self, i: int) -> tuple[np.ndarray, float | None]:
        return self._ground(i), None

    def tile(self, i: int) -> np.ndarray:
        return self._tile(i, self.rows[i][0])


class VigorPairs(_Cached):
    """A VIGOR-layout split file (``<root>/splits/<City>/<split>.txt``: panorama name, then the positive satellite
    name and its offset, then semi-positives); images in ``<root>/<City>/panorama`` and ``.../satellite``."""

    def __init__(self, split_file: str | Path, root: str | Path | None = None, pano_centre_bearing_deg: float = 0.0,
                 pano_width: int | None = 512, cache: bool = False) -> None:
        super().__init__(pano_width, cache)
        split_file = Path(split_file)
        if not split_file.is_file():
            raise CrossViewError(f"VIGOR split file {split_file} not found; expected <root>/splits/<City>/<split>.txt")
        city = split_file.parent.name
        root = Path(root) if root is not None else split_file.parent.parent.parent
        self.name, self.centre = f"VIGOR {split_file}", float(pano_centre_bearing_deg)
        self.rows = []
        latlon = []
        for line_no, line in enumerate(split_file.read_text(encoding="utf-8").splitlines(), 1):
            parts = line.split()
            if not parts:
                continue
            if len(parts) < 2:
                raise CrossViewError(f"{split_file}, line {line_no}: expected 'panorama satellite ...'")
            where = f"{split_file}, line {line_no}"
            pano = resolve_inside(root / city / "panorama", parts[0], what=f"{where}: panorama")
            sat = resolve_inside(root / city / "satellite", parts[1], what=f"{where}: satellite")
            for p, what in ((pano, "panorama"), (sat, "satellite")):
                if not p.is_file():
                    raise CrossViewError(f"{split_file}, line {line_no}: {what} {p} not found")
            self.rows.append((sat, pano))
            m = re.match(r"satellite_(-?[\d.]+)_(-?[\d.]+)\.", parts[1])
            latlon.append((float(m.group(1)), float(m.group(2))) if m else None)
        if not self.rows:
            raise CrossViewError(f"{split_file}: no rows")
        if all(ll is not None for ll in latlon):
            from peng_geo.geo import LocalFrame
            lat, lon = np.array([ll[0] for ll in latlon]), np.array([ll[1] for ll in latlon])
            self.positions = LocalFrame.centred_on(lat, lon).to_xy(lat, lon)

    def __len__(self) -> int:
        return len(self.rows)

    def panorama(self, i: int) -> tuple[np.ndarray, float]:
        return self._pano(i, self.rows[i][1]), self.centre

    def tile(self, i: int) -> np.ndarray:
        return self._tile(i, self.rows[i][0])


class ArrayPairs(PairSet):
    """Pairs held in memory: equirectangular ``panoramas`` with the bearing their centre faces, north-up ``tiles``."""

    def __init__(self, panoramas: Sequence[np.ndarray], centre_bearings: Sequence[float], tiles: Sequence[np.ndarray],
                 positions: np.ndarray | None = None, name: str = "arrays") -> None:
        if not (len(panoramas) == len(centre_bearings) == len(tiles)):
            raise CrossViewError("panoramas, centre_bearings and tiles must have equal lengths")
        self.panos = [to_equirect(np.asarray(p)) for p in panoramas]
        self.centres, self.tiles, self.name = [float(b) for b in centre_bearings], list(tiles), name
        self.positions = None if positions is None else np.asarray(positions, float)

    def __len__(self) -> int:
        return len(self.panos)

    def panorama(self, i: int) -> tuple[np.ndarray, float]:
        return self.panos[i], self.centres[i]

    def tile(self, i: int) -> np.ndarray:
        return self.tiles[i]


class Subset(PairSet):
    """Some locations of another pair set."""

    def __init__(self, base: PairSet, indices: Sequence[int], name: str | None = None) -> None:
        self.base, self.indices = base, [int(i) for i in indices]
        self.name = name or f"{base.name} ({len(self.indices)} of {len(base)})"
        self.positions = None if base.positions is None else base.positions[self.indices]

    def __len__(self) -> int:
        return len(self.indices)

    def panorama(self, i: int):
        return self.base.panorama(self.indices[i])

    def fixed_street(self, i: int):
        return self.base.fixed_street(self.indices[i])

    def tile(self, i: int) -> np.ndarray:
        return self.base.tile(self.indices[i])

    def road_bearing(self, i: int):
        return self.base.road_bearing(self.indices[i])

    @property
    def yaw_policy(self) -> str:
        return self.base.yaw_policy


def spatial_split(pairs: PairSet, val_fraction: float) -> tuple[PairSet, PairSet]:
    """Hold out the east-most ``val_fraction`` of the locations (by position; by index when there are none), so that
    validation tiles do not overlap training tiles except along one boundary."""
    n = len(pairs)
    k = int(round(n * val_fraction))
    if not 0 < k < n:
        raise CrossViewError(f"val_fraction {val_fraction} leaves no training or no validation locations of {n}")
    order = np.argsort(pairs.positions[:, 0], kind="stable") if pairs.positions is not None else np.arange(n)
    return Subset(pairs, sorted(order[:n - k]), f"{pairs.name} (train)"), \
        Subset(pairs, sorted(order[n - k:]), f"{pairs.name} (held out)")


def _looks_like_image(text: str) -> bool:
    return Path(text).suffix.lower() in {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}


def _floats(cells: list[str]) -> tuple[float, float] | None:
    try:
        lat, lon = (float(c) for c in cells)
    except ValueError:
        return None
    return (lat, lon) if len(cells) == 2 and -90 <= lat <= 90 and -180 <= lon <= 180 else None


def batch_tensors(pairs: PairSet, indices: Sequence[int], samples: Sequence[Sample], spec: ModelSpec) -> \
        tuple[torch.Tensor, torch.Tensor]:
    """(street (B, 3, h, w), satellite (B, 3, h', w')) tensors for ``indices`` shown as ``samples``."""
    streets, sats = zip(*(pairs.pair(i, s, spec) for i, s in zip(indices, samples)))
    return to_tensor(streets, spec.street_size), to_tensor(sats, spec.satellite_size)
