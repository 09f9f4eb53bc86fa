"""Satellite tiles cut from one orthophoto instead of one file per node (``peng-geo refine --orthophoto``).

A city whose references come with no tiles of their own, or with tiles one would rather not trust, has an orthophoto
of the whole area: a GeoTIFF in any projection, or a folder of Web Mercator slippy tiles ``{z}/{x}/{y}.png|jpg``.
For every node this module cuts the tile the registration expects (:func:`peng_geo.refine.satellite.register_to_tile`
reads the tile's size from the image and its pixel size from ``SatelliteOptions.m_per_px``): north up, ``size_px``
square at ``m_per_px``, centred on the node's tile centre (``core.tile_centres_xy``), in the graph's own
:class:`~peng_geo.geo.LocalFrame`, so pixel (col j, row i) shows x = cx + (j - (N - 1) / 2) m,
y = cy - (i - (N - 1) / 2) m, exactly as the synthetic city's tiles do.

The frame as a projection: ``LocalFrame.to_xy`` is the ellipsoid point's east and north components in the origin's
tangent plane, which is PROJ's *ellipsoidal* orthographic projection (``+proj=ortho``, PROJ >= 7.2) centred on the
frame's origin: :func:`frame_crs` (agreement within nanometres over 10 km, tests/test_orthophoto.py). A GeoTIFF is
reprojected into that frame with GDAL's bilinear warper; slippy tiles are stitched at the coarsest zoom present whose
ground resolution is at least as fine as ``m_per_px`` (the finest present when none is) and resampled with
``cv2.remap``. A tile of which less than ``MIN_VALID_FRACTION`` has data (outside the coverage, nodata, missing slippy
tiles) is a rejected registration for its node with the reason, not an error; the few pixels without data of an
accepted tile are in-painted, because a hard nodata border would give the phase correlation a strong false edge.

Cache: ``OUT/cache/orthophoto-<digest>/<node>.png`` (or ``<node>.rejected.json``), the digest over the orthophoto's
identity (resolved path, size and modification time of the GeoTIFF, or of every slippy tile) and the tile geometry
(size, pixel size, the graph, hence the centres), so a changed orthophoto or graph never reuses a stale tile.
"""
from __future__ import annotations

import hashlib
import json
import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from peng_geo.errors import RefineError
from peng_geo.fileio import atomic_write_bytes, atomic_write_json
from peng_geo.geo import LocalFrame
from peng_geo.graph.model import CityGraph
from peng_geo.imagery import save_image
from peng_geo.refine.satellite import RegistrationResult

TILE_SPAN_M = 50.0            # a cut tile spans 50 m (250 px at 0.2 m/px, the synthetic city's tiles): the
                              # registration's 20 m annulus plus its 10 m shift search must fit inside it
MIN_VALID_FRACTION = 0.9      # of a tile's pixels with data, or the node's registration is rejected
CACHE_VERSION = 1
WEB_MERCATOR_R = 6378137.0    # EPSG:3857's sphere
_XYZ_SUFFIXES = (".png", ".jpg", ".jpeg")


# ---------------------------------------------------------------------------------------------------- frame <-> CRS
def frame_proj4(frame: LocalFrame) -> str:
    """The PROJ string of the projection that *is* ``frame``: PROJ's ellipsoidal orthographic on WGS84 centred on
    the frame's origin (x east, y north, metres); ``repr`` keeps every digit of the origin."""
    return (f"+proj=ortho +lat_0={frame.lat0!r} +lon_0={frame.lon0!r} +x_0=0 +y_0=0 +datum=WGS84 +units=m "
            "+no_defs")


def frame_crs(frame: LocalFrame):
    """``frame`` as a ``rasterio.crs.CRS`` (see :func:`frame_proj4`)."""
    from rasterio.crs import CRS
    return CRS.from_proj4(frame_proj4(frame))


def north_up(left: float, top: float, m_per_px: float):
    """The affine transform of a north-up grid of square pixels whose top-left corner is (left, top)."""
    from affine import Affine
    return Affine(m_per_px, 0.0, left, 0.0, -m_per_px, top)


def write_geotiff(path: str | Path, rgb: np.ndarray, frame: LocalFrame, top_left_xy: tuple[float, float],
                  m_per_px: float, jpeg_quality: int = 92) -> Path:
    """Write an RGB uint8 image (H, W, 3), north up, whose top-left pixel's *corner* lies at ``top_left_xy`` of
    ``frame`` and whose square pixels are ``m_per_px`` wide, as a tiled (256 x 256) JPEG-compressed (YCbCr) GeoTIFF
    in :func:`frame_crs`, atomically (encoded in memory, then :func:`peng_geo.fileio.atomic_write_bytes`)."""
    from rasterio.io import MemoryFile

    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise RefineError(f"an orthophoto must be an RGB uint8 image (H, W, 3), got {rgb.dtype} {rgb.shape}")
    h, w = rgb.shape[:2]
    profile = dict(driver="GTiff", width=w, height=h, count=3, dtype="uint8", crs=frame_crs(frame),
                   transform=north_up(float(top_left_xy[0]), float(top_left_xy[1]), m_per_px),
                   tiled=True, blockxsize=256, blockysize=256, compress="jpeg", photometric="YCBCR",
                   jpeg_quality=int(jpeg_quality), interleave="pixel")
    with MemoryFile() as mem:
        with mem.open(**profile) as ds:
            ds.write(np.moveaxis(rgb, 2, 0))
        data = mem.read()
    return atomic_write_bytes(path, data)


def geotiff_info(path: str | Path) -> dict[str, Any]:
    """The georeferencing of a GeoTIFF as JSON: size, CRS (PROJ string and WKT), affine transform (a, b, c, d, e, f:
    x = a col + b row + c, y = d col + e row + f at pixel corners), bounds in the CRS, compression."""
    import rasterio
    with rasterio.open(path) as ds:
        return {"width": ds.width, "height": ds.height, "bands": ds.count,
                "crs": ds.crs.to_proj4().replace("=True", "") if ds.crs else None,      # rasterio's "+no_defs=True"
                "crs_wkt": ds.crs.to_wkt() if ds.crs else None, "transform": list(ds.transform)[:6],
                "bounds": list(ds.bounds), "compression": ds.compression.value.lower() if ds.compression else None}


# ---------------------------------------------------------------------------------------------------- sources
@dataclass
class TileCut:
    """A cut tile: ``rgb`` (N, N, 3) uint8 and ``valid`` (N, N) bool, True where the orthophoto has data."""

    rgb: np.ndarray
    valid: np.ndarray

    @property
    def valid_fraction(self) -> float:
        return float(self.valid.mean())


def tile_grid_xy(centre_xy: np.ndarray, size_px: int, m_per_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Frame coordinates x, y (N, N) of every pixel centre of the north-up tile centred on ``centre_xy`` (2,)."""
    k = (np.arange(size_px) - (size_px - 1) / 2.0) * m_per_px
    return np.meshgrid(centre_xy[0] + k, centre_xy[1] - k)


class GeoTiffSource:
    """An orthophoto GeoTIFF in any CRS: 8-bit RGB (more bands: the first three; an alpha band and the nodata value
    mark pixels without data) or grey."""

    kind = "geotiff"

    def __init__(self, path: Path) -> None:
        import rasterio
        from rasterio.enums import ColorInterp
        from rasterio.errors import RasterioIOError

        self.path = path
        try:
            self.ds = rasterio.open(path)
        except RasterioIOError as exc:
            raise RefineError(f"orthophoto {path} cannot be read as a GeoTIFF ({exc})",
                              hint="give a GeoTIFF or a folder of XYZ tiles {z}/{x}/{y}.png") from None
        ds = self.ds
        problem = None
        if ds.crs is None:
            problem = "has no coordinate reference system (CRS)"
        elif ds.transform.is_identity or ds.transform.determinant == 0:
            problem = "has no georeferencing (its geotransform is missing or the identity)"
        elif ds.dtypes[0] != "uint8":
            problem = f"is {ds.dtypes[0]}; an orthophoto must be 8-bit (uint8) RGB or grey"
        if problem:
            ds.close()
            raise RefineError(f"orthophoto {path} {problem}",
                              hint="georeference it (e.g. gdal_translate -a_srs ... -a_ullr ...) or give another file")
        self.bands = [1] if ds.count < 3 else [1, 2, 3]        # grey, or the first three bands as RGB
        self.alpha = next((k + 1 for k, c in enumerate(ds.colorinterp) if c == ColorInterp.alpha), 0)

    def identity(self) -> dict[str, Any]:
        st = self.path.stat()
        return {"kind": self.kind, "path": str(self.path.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns}

    def describe(self) -> dict[str, Any]:
        ds = self.ds
        return {"kind": self.kind, "path": str(self.path.resolve()), "crs": _crs_name(ds.crs),
                "size_px": [ds.width, ds.height], "pixel_size": [abs(ds.transform.a), abs(ds.transform.e)]}

    def cut(self, frame: LocalFrame, centre_xy: np.ndarray, size_px: int, m_per_px: float) -> TileCut:
        """The tile (see the module doc), reprojected bilinearly; pixels the warper leaves transparent have no data."""
        from rasterio.warp import Resampling, reproject

        half = size_px * m_per_px / 2.0
        n = len(self.bands)
        out = np.zeros((n + 1, size_px, size_px), np.uint8)       # the bands, then the warper's alpha
        reproject(source=_band(self.ds, self.bands), destination=out,
                  dst_transform=north_up(centre_xy[0] - half, centre_xy[1] + half, m_per_px),
                  dst_crs=frame_crs(frame), dst_alpha=n + 1, src_alpha=self.alpha,
                  resampling=Resampling.bilinear)
        rgb = np.moveaxis(out[:-1], 0, 2)
        if rgb.shape[2] == 1:
            rgb = np.repeat(rgb, 3, axis=2)
        return TileCut(np.ascontiguousarray(rgb), out[-1] > 127)

    def close(self) -> None:
        self.ds.close()


def _crs_name(crs) -> str:
    """``EPSG:<code>`` when the CRS is one, else its PROJ string (shorter than the WKT)."""
    code = crs.to_epsg()
    return f"EPSG:{code}" if code is not None else crs.to_proj4().replace("=True", "")


def _band(ds, bands: list[int]):
    import rasterio
    return rasterio.band(ds, bands if len(bands) > 1 else bands[0])


def web_mercator_px(lat: np.ndarray, lon: np.ndarray, zoom: int, tile_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Global pixel coordinates (continuous; pixel k spans [k, k + 1)) at ``zoom`` of slippy tiles ``tile_px`` wide
    (EPSG:3857: WGS84 latitude and longitude on the sphere, as every XYZ tile server uses)."""
    world = tile_px * 2.0 ** zoom
    phi = np.radians(np.clip(lat, -85.05112878, 85.05112878))
    x = (np.asarray(lon) + 180.0) / 360.0 * world
    y = (1.0 - np.log(np.tan(phi) + 1.0 / np.cos(phi)) / np.pi) / 2.0 * world
    return x, y


def web_mercator_m_per_px(lat: float, zoom: int, tile_px: int) -> float:
    """Ground resolution of a slippy tile pixel at ``zoom`` and latitude ``lat`` (the Mercator scale 1 / cos)."""
    return 2.0 * math.pi * WEB_MERCATOR_R * math.cos(math.radians(lat)) / (tile_px * 2.0 ** zoom)


class XyzSource:
    """A folder of slippy tiles ``{z}/{x}/{y}.png|jpg|jpeg`` (Web Mercator, y counted from the north, as OSM and
    Google serve them; every tile square and of one size). A PNG's alpha channel marks pixels without data; a tile
    that is absent or cannot be decoded has none."""

    kind = "xyz"

    def __init__(self, folder: Path) -> None:
        self.path = folder
        self.tiles: dict[int, dict[tuple[int, int], Path]] = {}
        self._decoded: OrderedDict = OrderedDict()       # the last decoded tiles: neighbouring nodes share most
        for zdir in folder.iterdir():
            if not (zdir.is_dir() and zdir.name.isdigit()):
                continue
            found = {}
            for xdir in zdir.iterdir():
                if xdir.is_dir() and xdir.name.isdigit():
                    for f in xdir.iterdir():
                        if f.suffix.lower() in _XYZ_SUFFIXES and f.stem.isdigit():
                            found[(int(xdir.name), int(f.stem))] = f
            if found:
                self.tiles[int(zdir.name)] = found
        if not self.tiles:
            raise RefineError(f"orthophoto folder {folder} holds no XYZ tiles (expected files {{z}}/{{x}}/{{y}}.png "
                              "or .jpg with integer z, x, y)", hint="give a GeoTIFF or a folder of slippy tiles")
        first = self._read(next(iter(self.tiles[max(self.tiles)].values())))
        if first is None or first[0].shape[0] != first[0].shape[1]:
            raise RefineError(f"orthophoto folder {folder}: its tiles must be square images (the first one read, "
                              f"{next(iter(self.tiles[max(self.tiles)].values()))}, is not or cannot be decoded)")
        self.tile_px = int(first[0].shape[0])

    def identity(self) -> dict[str, Any]:
        h = hashlib.sha256()
        for z in sorted(self.tiles):
            for (x, y), p in sorted(self.tiles[z].items()):
                st = p.stat()
                h.update(f"{z}/{x}/{y}{p.suffix}:{st.st_size}:{st.st_mtime_ns};".encode())
        return {"kind": self.kind, "path": str(self.path.resolve()), "tiles": h.hexdigest()}

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "path": str(self.path.resolve()), "tile_px": self.tile_px,
                "zooms": {str(z): len(t) for z, t in sorted(self.tiles.items())}}

    def zoom_for(self, lat: float, m_per_px: float) -> int:
        """The coarsest zoom present whose ground resolution is at least as fine as ``m_per_px`` (the finest
        present when none is: the tile is then upsampled)."""
        fine = [z for z in sorted(self.tiles) if web_mercator_m_per_px(lat, z, self.tile_px) <= m_per_px * 1.0001]
        return fine[0] if fine else max(self.tiles)

    def _tile(self, zoom: int, tx: int, ty: int) -> tuple[np.ndarray, np.ndarray] | None:
        """A tile (RGB, valid) through a small LRU cache (64 tiles: 16 MB at 256 px); None when absent or bad."""
        key = (zoom, tx, ty)
        if key in self._decoded:
            self._decoded.move_to_end(key)
            return self._decoded[key]
        path = self.tiles[zoom].get((tx, ty))
        got = self._read(path) if path is not None else None
        if got is not None and got[0].shape[:2] != (self.tile_px, self.tile_px):
            got = None
        self._decoded[key] = got
        if len(self._decoded) > 64:
            self._decoded.popitem(last=False)
        return got

    @staticmethod
    def _read(path: Path) -> tuple[np.ndarray, np.ndarray] | None:
        """(RGB uint8, valid bool) of a tile file, None when it cannot be decoded."""
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None or img.dtype != np.uint8:
            return None
        if img.ndim == 2:
            return np.repeat(img[..., None], 3, axis=2), np.ones(img.shape, bool)
        valid = img[..., 3] > 127 if img.shape[2] == 4 else np.ones(img.shape[:2], bool)
        return np.ascontiguousarray(img[..., 2::-1]), valid

    def cut(self, frame: LocalFrame, centre_xy: np.ndarray, size_px: int, m_per_px: float) -> TileCut:
        """The tile (see the module doc): every pixel centre to lat/lon to global slippy pixels, the tiles under them
        stitched, bilinear ``cv2.remap`` (image and validity)."""
        gx, gy = tile_grid_xy(np.asarray(centre_xy, float), size_px, m_per_px)
        lat, lon = frame.to_latlon(np.column_stack([gx.ravel(), gy.ravel()]))
        zoom = self.zoom_for(float(np.mean(lat)), m_per_px)
        px, py = web_mercator_px(lat, lon, zoom, self.tile_px)
        t = self.tile_px
        tx0, tx1 = int(np.floor(px.min() / t - 1e-9)), int(np.floor(px.max() / t))
        ty0, ty1 = int(np.floor(py.min() / t - 1e-9)), int(np.floor(py.max() / t))
        mosaic = np.zeros(((ty1 - ty0 + 1) * t, (tx1 - tx0 + 1) * t, 3), np.uint8)
        valid = np.zeros(mosaic.shape[:2], np.uint8)
        for ty in range(ty0, ty1 + 1):
            for tx in range(tx0, tx1 + 1):
                got = self._tile(zoom, tx, ty)
                if got is None:
                    continue
                r, c = (ty - ty0) * t, (tx - tx0) * t
                mosaic[r:r + t, c:c + t], valid[r:r + t, c:c + t] = got[0], got[1]
        # global pixel p -> mosaic index p - 0.5 - origin (cv2.remap samples at pixel centres)
        mx = (px - 0.5 - tx0 * t).reshape(size_px, size_px).astype(np.float32)
        my = (py - 0.5 - ty0 * t).reshape(size_px, size_px).astype(np.float32)
        rgb = cv2.remap(mosaic, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        ok = cv2.remap(valid * np.float32(1), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                       borderValue=0)
        return TileCut(rgb, ok > 0.999)      # a pixel touching no-data is no-data (no blend with black)

    def close(self) -> None:
        pass


OrthophotoSource = GeoTiffSource | XyzSource


def open_orthophoto(path: str | Path) -> OrthophotoSource:
    """A GeoTIFF file or a folder of XYZ tiles; ``RefineError`` naming the problem when it is neither."""
    path = Path(path)
    if not path.exists():
        raise RefineError(f"orthophoto {path} does not exist", hint="give a GeoTIFF file or a folder of XYZ tiles")
    if path.is_dir():
        return XyzSource(path)
    return GeoTiffSource(path)


# ---------------------------------------------------------------------------------------------------- the cache
@dataclass
class OrthophotoTiles:
    """The tiles cut for a refinement: ``folder`` the cache, ``tiles`` node index -> PNG, ``rejected`` node
    index -> reason (outside the coverage: cached, as final as a tile), ``failed`` node index -> error (a task that
    raised: not cached, retried by a rerun), ``source`` the orthophoto's description, ``digest`` the folder's key."""

    folder: Path
    digest: str
    tiles: dict[int, Path] = field(default_factory=dict)
    rejected: dict[int, str] = field(default_factory=dict)
    failed: dict[int, str] = field(default_factory=dict)
    source: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0

    def report(self) -> dict[str, Any]:
        """What refine's report says about its satellite source."""
        return {**self.source, "tiles": len(self.tiles), "rejected": len(self.rejected), "failed": len(self.failed),
                "cache": str(self.folder), "cut_s": round(self.seconds, 3)}


def tile_size_px(m_per_px: float) -> int:
    """The cut tiles' side in pixels: ``TILE_SPAN_M`` at ``m_per_px`` (250 at 0.2 m/px)."""
    return int(round(TILE_SPAN_M / m_per_px))


def rejected_registration(reason: str) -> RegistrationResult:
    """A node whose tile could not be cut: a rejected registration (the adjustment keeps its priors)."""
    return RegistrationResult(np.zeros(2), np.eye(2) * 1e6, 0.0, float("nan"), 0.0, 0.0, False, reason)


@lru_cache(maxsize=2)
def _worker_source(path: str, digest: str) -> OrthophotoSource:
    """The orthophoto opened once per process; keyed by its digest too, so a file replaced under the same name is
    opened anew."""
    return open_orthophoto(path)


def orthophoto_task(path: str, digest: str, frame: dict, centre_xy: tuple[float, float], size_px: int,
                    m_per_px: float, png: str, node: int) -> tuple[str, int, float, str]:
    """Cut one node's tile into ``png``, or write ``<png stem>.rejected.json`` (its reason) when less than
    ``MIN_VALID_FRACTION`` of it has data. Returns ("orthophoto", node, seconds, error or '')."""
    start = time.perf_counter()
    try:
        cut = _worker_source(path, digest).cut(LocalFrame(**frame), np.asarray(centre_xy), size_px, m_per_px)
        if cut.valid_fraction < MIN_VALID_FRACTION:
            reason = (f"the tile lies outside the orthophoto's coverage: {100 * cut.valid_fraction:.0f} % of it has "
                      f"data (at least {100 * MIN_VALID_FRACTION:.0f} % needed)")
            atomic_write_json(_rejected_file(Path(png)), {"reason": reason, "valid_fraction": cut.valid_fraction})
        else:
            save_image(png, _fill_nodata(cut))
        return "orthophoto", node, time.perf_counter() - start, ""
    except Exception as exc:
        return "orthophoto", node, time.perf_counter() - start, f"{type(exc).__name__}: {exc}"


def _rejected_file(png: Path) -> Path:
    return png.with_name(png.stem + ".rejected.json")


def _fill_nodata(cut: TileCut) -> np.ndarray:
    """The tile with its few pixels without data in-painted from their surroundings (smooth: no false edge)."""
    if cut.valid.all():
        return cut.rgb
    return cv2.inpaint(cut.rgb, (~cut.valid).astype(np.uint8), 3, cv2.INPAINT_TELEA)


def cut_orthophoto_tiles(orthophoto: str | Path | OrthophotoSource, graph: CityGraph, centres_xy: np.ndarray,
                         nodes: list[int], cache_root: Path, m_per_px: float, graph_sha256: str, workers: int = 1,
                         scheduler: str | None = None, progress: bool = True) -> OrthophotoTiles:
    """Cut (or find in the cache) the tile of each of ``nodes``, centred on ``centres_xy`` (N, 2) of ``graph``'s
    frame, into ``cache_root/orthophoto-<digest>/``. ``orthophoto`` a path or an opened source (closed here);
    ``RefineError`` when it cannot be used at all. The tasks run like refine's others (``workers`` processes or a
    dask ``scheduler``), each process opening the orthophoto once."""
    from peng_geo.tasks import run_tasks
    from peng_geo.references.store import safe_name

    start = time.perf_counter()
    source = orthophoto if isinstance(orthophoto, (GeoTiffSource, XyzSource)) else open_orthophoto(orthophoto)
    try:
        size = tile_size_px(m_per_px)
        digest = hashlib.sha256(json.dumps([source.identity(), size, m_per_px, graph.frame.to_dict(), graph_sha256,
                                            MIN_VALID_FRACTION, CACHE_VERSION], sort_keys=True).encode()).hexdigest()
        result = OrthophotoTiles(folder=cache_root / f"orthophoto-{digest[:12]}", digest=digest[:12],
                                 source=source.describe())
    finally:
        source.close()
    result.folder.mkdir(parents=True, exist_ok=True)
    pngs = {i: result.folder / f"{safe_name(graph.node_ids[i])}.png" for i in nodes}
    args = [(str(source.path.resolve()), result.digest, graph.frame.to_dict(), tuple(float(v) for v in centres_xy[i]),
             size, float(m_per_px), str(p), i) for i, p in pngs.items()
            if not p.is_file() and not _rejected_file(p).is_file()]
    failed = {}
    for _, node, _, err in run_tasks(orthophoto_task, args, workers, scheduler, progress, "orthophoto"):
        if err:
            failed[node] = err
    for i, p in pngs.items():
        if p.is_file():
            result.tiles[i] = p
        elif _rejected_file(p).is_file():
            result.rejected[i] = json.loads(_rejected_file(p).read_text(encoding="utf-8"))["reason"]
        else:
            result.failed[i] = f"the tile could not be cut from the orthophoto ({failed.get(i, 'unknown error')})"
    result.seconds = time.perf_counter() - start
    return result


__all__ = ["GeoTiffSource", "OrthophotoTiles", "TileCut", "XyzSource", "cut_orthophoto_tiles", "frame_crs",
           "frame_proj4", "geotiff_info", "open_orthophoto", "orthophoto_task", "rejected_registration",
           "tile_grid_xy", "tile_size_px", "web_mercator_m_per_px", "web_mercator_px", "write_geotiff"]
