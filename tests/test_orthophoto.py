"""The synthetic city's orthophoto GeoTIFF and ``refine --orthophoto``: tiles cut from a GeoTIFF (its own CRS, UTM)
or from slippy tiles against the city's own tiles (exact truth: the same orthographic image), coverage, errors."""
from __future__ import annotations

import json
import math
import shutil
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from peng_geo.graph.io import load_graph
from peng_geo.refine import AdjustOptions, RefineError, RefineOptions, SatelliteOptions, node_errors, refine_city
from peng_geo.refine.orthophoto import (WEB_MERCATOR_R, cut_orthophoto_tiles, frame_crs, north_up,
                                        open_orthophoto, tile_size_px, web_mercator_m_per_px)
from peng_geo.synth import load_synth_city

rasterio = pytest.importorskip("rasterio")
# rasterio's own helpers (window_transform, calculate_default_transform) still use affine's `*`
pytestmark = pytest.mark.filterwarnings("ignore:Use `@` matmul:PendingDeprecationWarning")
NODES = (0, 5, 23, 40, 68)          # junctions and mid-block nodes, the city's corners among them


def _match(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(correlation coefficient, sub-pixel shift in px) between two RGB tiles of one size (phase correlation)."""
    ga, gb = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).astype(np.float64) for x in (a, b))
    corr = float(np.corrcoef(ga.ravel(), gb.ravel())[0, 1])
    (dx, dy), _ = cv2.phaseCorrelate(ga, gb, cv2.createHanningWindow(ga.shape[::-1], cv2.CV_64F))
    return corr, float(math.hypot(dx, dy))


def _assert_cuts_match_the_city_tiles(orthophoto: Path, city) -> None:
    source = open_orthophoto(orthophoto)
    try:
        for i in NODES:
            cut = source.cut(city.graph.frame, city.nodes[i].satellite_centre_xy, 250, 0.2)
            corr, shift = _match(city.satellite(i), cut.rgb)
            assert cut.valid_fraction == 1.0 and corr > 0.9 and shift < 0.5, (orthophoto, i, corr, shift)
    finally:
        source.close()


# ---------------------------------------------------------------------------------------------------- the GeoTIFF
def test_the_orthophoto_is_a_geotiff_in_the_citys_local_frame(tiny_dir):  # noqa: F811
    from rasterio.warp import transform
    city = load_synth_city(tiny_dir)
    entry = city.config["orthophoto"]
    assert city.orthophoto == tiny_dir / "orthophoto.tif" and entry["compression"] == "jpeg"
    assert entry["crs"].startswith("+proj=ortho") and np.isclose(entry["transform"][0], 0.2, atol=1e-3)
    with rasterio.open(city.orthophoto) as ds:
        assert ds.count == 3 and ds.dtypes[0] == "uint8" and ds.block_shapes[0] == (256, 256)
        assert ds.width * ds.height < 3e6            # tiny stays tiny (1679 x 1593)
        crs, bounds = ds.crs, ds.bounds
    # The CRS is the LocalFrame: true lat/lon -> CRS coordinates == the frame's metres (to well under a mm).
    lat, lon = np.array([n.lat for n in city.nodes]), np.array([n.lon for n in city.nodes])
    x, y = transform("EPSG:4326", crs, lon.tolist(), lat.tolist())
    true_xy = np.array([n.pose.center[:2] for n in city.nodes])
    assert np.max(np.hypot(np.array(x) - true_xy[:, 0], np.array(y) - true_xy[:, 1])) < 1e-3
    assert bounds.left < true_xy[:, 0].min() - 25 and bounds.top > true_xy[:, 1].max() + 25
    # 10 km out the projection still is the frame (the frame's own claim: < 1 cm from geodesics there).
    far = np.array([[8000.0, -6000.0], [-7000.0, 7000.0]])
    flat, flon = city.graph.frame.to_latlon(far)
    fx, fy = transform("EPSG:4326", frame_crs(city.graph.frame), flon.tolist(), flat.tolist())
    assert np.allclose(np.column_stack([fx, fy]), far, atol=1e-6)


def test_a_tile_cut_from_the_geotiff_is_the_citys_own_tile(tiny_dir):  # noqa: F811
    city = load_synth_city(tiny_dir)
    _assert_cuts_match_the_city_tiles(city.orthophoto, city)


def test_the_same_after_reprojecting_the_geotiff_to_utm(tiny_dir, tmp_path):  # noqa: F811
    from rasterio.warp import Resampling, calculate_default_transform, reproject
    city = load_synth_city(tiny_dir)
    utm = tmp_path / "utm18n.tif"
    with rasterio.open(city.orthophoto) as src:
        dst_crs = rasterio.crs.CRS.from_epsg(32618)        # UTM 18N (Manhattan), rasterio's bundled database
        transform, w, h = calculate_default_transform(src.crs, dst_crs, src.width, src.height, *src.bounds,
                                                      resolution=0.2)
        with rasterio.open(utm, "w", driver="GTiff", width=w, height=h, count=3, dtype="uint8", crs=dst_crs,
                           transform=transform, nodata=0, compress="deflate") as dst:
            for b in (1, 2, 3):
                reproject(rasterio.band(src, b), rasterio.band(dst, b), resampling=Resampling.bilinear)
    assert open_orthophoto(utm).describe()["crs"] == "EPSG:32618"
    _assert_cuts_match_the_city_tiles(utm, city)


def _write_xyz(tif: Path, folder: Path, zoom: int, tile_px: int = 256) -> int:
    """Slippy tiles (RGBA PNG, transparent where the GeoTIFF has no data) of ``tif`` at ``zoom``; their count."""
    from rasterio.warp import Resampling, reproject, transform_bounds
    world = 2 * math.pi * WEB_MERCATOR_R
    tile_m = world / 2 ** zoom
    with rasterio.open(tif) as src:
        left, bottom, right, top = transform_bounds(src.crs, "EPSG:3857", *src.bounds)
        tx0, tx1 = int((left + world / 2) // tile_m), int((right + world / 2) // tile_m)
        ty0, ty1 = int((world / 2 - top) // tile_m), int((world / 2 - bottom) // tile_m)
        mosaic = np.zeros((4, (ty1 - ty0 + 1) * tile_px, (tx1 - tx0 + 1) * tile_px), np.uint8)
        reproject(rasterio.band(src, [1, 2, 3]), mosaic, dst_crs="EPSG:3857", dst_alpha=4,
                  dst_transform=north_up(tx0 * tile_m - world / 2, world / 2 - ty0 * tile_m, tile_m / tile_px),
                  resampling=Resampling.bilinear)
    count = 0
    for ty in range(ty0, ty1 + 1):
        for tx in range(tx0, tx1 + 1):
            r, c = (ty - ty0) * tile_px, (tx - tx0) * tile_px
            tile = mosaic[:, r:r + tile_px, c:c + tile_px]
            if tile[3].any():
                (folder / str(zoom) / str(tx)).mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(folder / str(zoom) / str(tx) / f"{ty}.png"), np.moveaxis(tile[[2, 1, 0, 3]], 0, 2))
                count += 1
    return count


def test_the_same_from_xyz_tiles_at_the_zoom_fine_enough(tiny_dir, tmp_path):  # noqa: F811
    city = load_synth_city(tiny_dir)
    lat = city.graph.frame.lat0
    # at 40.76 N: zoom 19 is 0.226 m/px (too coarse for 0.2), zoom 20 0.113 m/px
    assert web_mercator_m_per_px(lat, 19, 256) > 0.2 > web_mercator_m_per_px(lat, 20, 256)
    xyz = tmp_path / "xyz"
    assert _write_xyz(city.orthophoto, xyz, 19) > 0 and _write_xyz(city.orthophoto, xyz, 20) > 50
    source = open_orthophoto(xyz)
    assert source.kind == "xyz" and source.tile_px == 256 and source.zoom_for(lat, 0.2) == 20
    assert source.zoom_for(lat, 0.1) == 20            # none fine enough: the finest present
    _assert_cuts_match_the_city_tiles(xyz, city)


# ---------------------------------------------------------------------------------------------------- coverage
def test_nodes_outside_the_coverage_are_rejected_with_their_reason(tiny_dir, tmp_path, capsys):  # noqa: F811
    from rasterio.windows import Window

    from peng_geo.cli import main
    city = load_synth_city(tiny_dir)
    graph, centres = city.graph, np.array([n.satellite_centre_xy for n in city.nodes])
    west = tmp_path / "west.tif"                      # the western half of the city only
    with rasterio.open(city.orthophoto) as src:
        window = Window(0, 0, src.width // 2, src.height)
        profile = {**src.profile, "width": window.width, "transform": src.window_transform(window)}
        with rasterio.open(west, "w", **profile) as dst:
            dst.write(src.read(window=window))
        edge_x = src.window_bounds(window)[2]
    far = open_orthophoto(west).cut(graph.frame, np.array([5000.0, 5000.0]), 250, 0.2)
    assert far.valid_fraction == 0.0
    tiles = cut_orthophoto_tiles(west, graph, centres, list(range(graph.num_nodes)), tmp_path / "cache", 0.2,
                                 "sha", progress=False)
    inside = centres[:, 0] + 25.0 * 0.8 < edge_x     # >= 90 % of the 50 m tile west of the edge
    outside = centres[:, 0] - 25.0 * 0.8 > edge_x
    assert inside.sum() > 15 and outside.sum() > 15
    assert all(i in tiles.tiles for i in np.flatnonzero(inside))
    assert all("outside the orthophoto's coverage" in tiles.rejected[i] for i in np.flatnonzero(outside))
    assert set(tiles.tiles) | set(tiles.rejected) == set(range(graph.num_nodes))
    # `peng-geo refine --orthophoto`: those nodes are rejected registrations (priors kept), the report names the source
    assert main(["refine", str(tiny_dir), "--out", str(tmp_path / "out"), "--orthophoto", str(west),
                 "--no-relative", "--no-colmap", "--workers", "2", "--quiet"]) == 0
    assert "tiles cut from geotiff" in capsys.readouterr().out
    report = json.loads((tmp_path / "out" / "refine_report.json").read_text())
    assert report["satellite_source"]["kind"] == "geotiff" and report["satellite_source"]["rejected"] > 15
    assert report["satellite"]["used"] >= 0.8 * inside.sum()
    for i in np.flatnonzero(outside):
        node = report["nodes"][i]
        assert node["satellite"]["status"] == "rejected" and node["prior_fallback"]
        assert "outside the orthophoto's coverage" in node["satellite"]["reason"]


# ---------------------------------------------------------------------------------------------------- end to end
def test_refine_with_the_orthophoto_is_as_good_as_with_the_per_node_tiles(tiny_dir, tmp_path):  # noqa: F811
    """Refining from tiles cut from the orthophoto against the same refinement from graph.json's own tiles
    (satellite evidence only, so no store is needed; a +-4 deg yaw search, ample for the city's 2 deg compass
    error, halves the time and measured the same errors as the default 8): the refined positions are equally good
    (measured: median 0.068 / 0.068 m, p90 0.19 / 0.22 m)."""
    city = load_synth_city(tiny_dir)
    opts = RefineOptions(satellite=SatelliteOptions(yaw_range_deg=4.0), adjust=AdjustOptions(use_relative=False),
                         colmap=False)
    base = refine_city(tiny_dir, tmp_path / "tiles", opts, workers=2, progress=False)
    report = refine_city(tiny_dir, tmp_path / "ortho", opts, workers=2, progress=False, orthophoto=city.orthophoto)
    assert base["satellite_source"]["kind"] == "tiles" and report["satellite_source"]["kind"] == "geotiff"
    assert report["satellite_source"]["tiles"] == city.graph.num_nodes and report["satellite"]["used"] >= 60
    stored, _ = node_errors(tiny_dir, city.graph)
    tiles, _ = node_errors(tiny_dir, load_graph(tmp_path / "tiles" / "graph.json"))
    ortho, _ = node_errors(tiny_dir, load_graph(tmp_path / "ortho" / "graph.json"))
    assert np.median(ortho) < 0.15 < np.median(stored)
    assert np.median(ortho) <= 1.2 * np.median(tiles) + 0.02, (np.median(ortho), np.median(tiles))
    assert np.percentile(ortho, 90) <= 1.2 * np.percentile(tiles, 90) + 0.05
    assert len(list((tmp_path / "ortho" / "cache").glob("orthophoto-*/*.png"))) == city.graph.num_nodes
    # a rerun finds every tile and registration in the cache
    again = refine_city(tiny_dir, tmp_path / "ortho", opts, workers=1, progress=False, orthophoto=city.orthophoto)
    assert again["timings"]["satellite_s"] < 0.3 * report["timings"]["satellite_s"]
    assert [n["dx_m"] for n in again["nodes"]] == pytest.approx([n["dx_m"] for n in report["nodes"]], abs=1e-9)


# ---------------------------------------------------------------------------------------------------- errors
def test_unusable_orthophotos_are_clear_errors(tiny_dir, tmp_path, capsys):  # noqa: F811
    from peng_geo.cli import main
    with pytest.raises(RefineError, match="does not exist"):
        open_orthophoto(tmp_path / "nowhere.tif")
    plain = tmp_path / "plain.tif"               # pixels, no georeferencing at all
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rasterio.errors.NotGeoreferencedWarning)
        with rasterio.open(plain, "w", driver="GTiff", width=8, height=8, count=3, dtype="uint8") as ds:
            ds.write(np.zeros((3, 8, 8), np.uint8))
        with pytest.raises(RefineError, match="no coordinate reference system"):
            open_orthophoto(plain)
        no_transform = tmp_path / "crs-only.tif"
        with rasterio.open(no_transform, "w", driver="GTiff", width=8, height=8, count=3, dtype="uint8",
                           crs="EPSG:32618") as ds:
            ds.write(np.zeros((3, 8, 8), np.uint8))
        with pytest.raises(RefineError, match="no georeferencing"):
            open_orthophoto(no_transform)
    text = tmp_path / "notes.tif"
    text.write_text("not a raster")
    with pytest.raises(RefineError, match="cannot be read as a GeoTIFF"):
        open_orthophoto(text)
    (tmp_path / "empty" / "19").mkdir(parents=True)
    with pytest.raises(RefineError, match="holds no XYZ tiles"):
        open_orthophoto(tmp_path / "empty")
    # the CLI: a usage error for a missing path, the same one-line errors for the others; nothing written
    assert main(["refine", str(tiny_dir), "--out", str(tmp_path / "o1"), "--orthophoto",
                 str(tmp_path / "nowhere.tif"), "--no-relative", "--no-colmap"]) == 2
    assert "--orthophoto" in capsys.readouterr().err and not (tmp_path / "o1").exists()
    assert main(["refine", str(tiny_dir), "--out", str(tmp_path / "o2"), "--orthophoto", str(tmp_path / "empty"),
                 "--no-relative", "--no-colmap"]) == 2
    assert "holds no XYZ tiles" in capsys.readouterr().err and not (tmp_path / "o2").exists()


# ---------------------------------------------------------------------------------------------------- resuming
def test_a_missing_or_truncated_orthophoto_is_rewritten_on_rerun(tiny_dir, tmp_path):  # noqa: F811
    from peng_geo.synth import generate_city
    work = tmp_path / "tiny"
    shutil.copytree(tiny_dir, work)
    original = (tiny_dir / "orthophoto.tif").read_bytes()
    (work / "orthophoto.tif").write_bytes(original[: len(original) // 2])      # cut short: not trusted
    summary = generate_city(work, preset="tiny", seed=0, difficulty_name="realistic", workers=1, progress=False)
    assert summary["orthophoto"] == "written" and summary["skipped"] == summary["images"]
    assert (work / "orthophoto.tif").read_bytes() == original                   # deterministic bytes
    assert (work / "manifest.json").read_bytes() == (tiny_dir / "manifest.json").read_bytes()
    again = generate_city(work, preset="tiny", seed=0, difficulty_name="realistic", workers=1, progress=False)
    assert again["orthophoto"] == "already there" and "build_s" not in again
    assert tile_size_px(0.2) == 250
