"""Query metadata and ground-truth CSVs (peng_geo.query_metadata): hand-written files with known values, the error
message of every kind of bad row (file, line, column), and the photo-city paths of `peng-geo localise --queries`
and `peng-geo evaluate --queries --truth` (their flag checks; and on the tiny synthetic city, written out as a photo
city's CSVs, the same records as the synthetic evaluation)."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from peng_geo.cli import main
from peng_geo.geo import LocalFrame
from peng_geo.imagery import camera_rotation, yaw_pitch_roll_deg
from peng_geo.localisation import GnssFix, Query, QueryError, Truth
from peng_geo.query_metadata import attach_truth, read_queries, read_truth
from solvers import Camera


def _image(path: Path, w: int = 64, h: int = 48) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", (w, h), (90, 120, 150)).save(path)
    return path


def _csv(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    _image(tmp_path / "imgs" / "a.png", 64, 48)
    _image(tmp_path / "imgs" / "b.jpg", 101, 37)
    _image(tmp_path / "c.png", 30, 20)
    return tmp_path


# ---------------------------------------------------------------------------------------------------- queries
def test_query_rows_with_known_values(folder):
    path = _csv(folder / "queries.csv",
                "image,lat,lon,gnss_sigma_m,heading,heading_sigma_deg,fx,fy,cx,cy,fov\n"
                "imgs/a.png,48.1,11.2,7.5,370,2,500,510,31.5,23.5,\n"
                "# a comment line\n"
                "imgs/b.jpg,,,,45,,,,,,60\n"
                "\n"
                "c.png,,,,,,,,,,\n")
    a, b, c = read_queries(path)
    assert a.id == "imgs/a.png" and Path(a.image) == folder / "imgs" / "a.png"
    assert a.gnss == GnssFix(48.1, 11.2, 7.5)
    assert a.heading_deg == pytest.approx(10.0) and a.heading_sigma_deg == 2.0       # 370 wraps to 10
    assert a.camera == Camera(500.0, 510.0, 31.5, 23.5, 64, 48)                      # size from the header
    assert b.gnss is None and b.heading_deg == 45.0 and b.heading_sigma_deg == 5.0   # default sigma
    assert b.camera == Camera.from_fov(60.0, 101, 37)
    assert c.camera is None and c.heading_deg is None and c.gnss is None
    # the caller's defaults fill what a row leaves empty, never what it gives
    a2, b2, c2 = read_queries(path, default_fov_deg=90.0, default_heading_sigma_deg=9.0)
    assert c2.camera == Camera.from_fov(90.0, 30, 20) and b2.camera == Camera.from_fov(60.0, 101, 37)
    assert a2.heading_sigma_deg == 2.0 and b2.heading_sigma_deg == 9.0


def test_query_csv_semicolons_and_case(folder):
    path = _csv(folder / "q.csv", "Image;FOV;Heading\nc.png;75;359.5\n")
    (q,) = read_queries(path)
    assert q.camera == Camera.from_fov(75.0, 30, 20) and q.heading_deg == 359.5


def test_gnss_default_sigma(folder):
    path = _csv(folder / "q.csv", "image,lat,lon\nc.png,48,11\n")
    with pytest.raises(QueryError, match=r"q\.csv: line 2, column 'gnss_sigma_m'.*add a gnss_sigma_m column"):
        read_queries(path)
    (q,) = read_queries(path, default_gnss_sigma_m=12.0)
    assert q.gnss == GnssFix(48.0, 11.0, 12.0)


@pytest.mark.parametrize("header,row,pattern", [
    ("image,heading", "c.png,north", r"line 3, column 'heading': 'north' is not a number"),
    ("image,heading", "c.png,nan", r"line 3, column 'heading': 'nan' is not a finite number"),
    ("image,fx,fy,cx", "c.png,1,1,1", r"line 3, column 'cy': .*all of fx, fy, cx, cy"),
    ("image,fx,fy,cx,cy,fov", "c.png,1,1,1,1,60", r"line 3, column 'fov': give fx, fy, cx, cy or fov, not both"),
    ("image,fx,fy,cx,cy", "c.png,-5,1,1,1", r"line 3, column 'fx': -5 must be > 0"),
    ("image,fov", "c.png,190", r"line 3, column 'fov': 190 must be below 180"),
    ("image,fov", "c.png,0", r"line 3, column 'fov': 0 must be > 0"),
    ("image,lat", "c.png,48", r"line 3, column 'lon': lat and lon go together"),
    ("image,lat,lon,gnss_sigma_m", "c.png,95,11,5", r"line 3, column 'lat': 95 must be <= 90"),
    ("image,lat,lon,gnss_sigma_m", "c.png,48,11,0", r"line 3, column 'gnss_sigma_m': 0 must be > 0"),
    ("image,gnss_sigma_m", "c.png,5", r"line 3, column 'gnss_sigma_m': a GNSS sigma without lat/lon"),
    ("image,heading_sigma_deg", "c.png,3", r"line 3, column 'heading_sigma_deg': a heading sigma without"),
    ("image,heading,heading_sigma_deg", "c.png,3,-1", r"line 3, column 'heading_sigma_deg': -1 must be >= 0"),
    ("image,headng", "c.png,3", r"line 1: unknown column\(s\) 'headng'; known columns: image, lat"),
    ("lat,lon", "48,11", r"line 1: the header lacks column\(s\) 'image'"),
    ("image", "missing.png", r"line 3, column 'image': .*missing\.png: not found"),
    ("image", "imgs/a.png", r"line 3, column 'image': 'imgs/a.png' is listed twice \(first on line 2\)"),
    ("image,fov", "c.png,60,7", r"line 3: 3 cells but the header names 2 columns"),
])
def test_bad_query_rows_name_file_line_and_column(folder, header, row, pattern):
    first = "imgs/a.png" + "," * header.count(",")
    path = _csv(folder / "bad.csv", f"{header}\n{first}\n{row}\n")
    with pytest.raises(QueryError, match=pattern) as info:
        read_queries(path)
    assert str(path) in str(info.value)


def test_unreadable_image_kept_when_asked(folder):
    _csv(folder / "broken.png", "not an image")
    path = _csv(folder / "q.csv", "image,fov\nbroken.png,60\nnone.png,60\nc.png,60\n")
    with pytest.raises(QueryError, match=r"line 2, column 'image': .*broken\.png: not a readable image"):
        read_queries(path)
    broken, none, good = read_queries(path, on_bad_image="keep")
    assert broken.camera is None and none.camera is None and good.camera == Camera.from_fov(60.0, 30, 20)


def test_empty_files(folder):
    with pytest.raises(QueryError, match="empty"):
        read_queries(_csv(folder / "e.csv", "# only a comment\n"))
    with pytest.raises(QueryError, match="no rows"):
        read_queries(_csv(folder / "h.csv", "image,fov\n"))
    with pytest.raises(QueryError, match="not found"):
        read_queries(folder / "absent.csv")


# ---------------------------------------------------------------------------------------------------- truth
def test_truth_rows_with_known_values(folder):
    frame = LocalFrame(48.0, 11.0)
    lat, lon = frame.to_latlon(np.array([12.5, -3.25]))
    path = _csv(folder / "gt" / "truth.csv",
                "image,lat,lon,height_m,x,y,z,yaw,pitch,roll\n"
                f"../imgs/a.png,{lat:.12f},{lon:.12f},1.7,,,,30,10,-2\n"
                "../imgs/b.jpg,,,,4,5,6,,,\n"
                f"../c.png,{lat:.12f},{lon:.12f},,,,,,,\n")
    truth = read_truth(path, frame)
    a, b, c = (truth[str((folder / p).resolve())] for p in ("imgs/a.png", "imgs/b.jpg", "c.png"))
    np.testing.assert_allclose(a.position, [12.5, -3.25, 1.7], atol=1e-6)
    np.testing.assert_allclose(a.pose.R, camera_rotation(30.0, 10.0, -2.0), atol=1e-12)
    np.testing.assert_allclose(a.pose.center, [12.5, -3.25, 1.7], atol=1e-6)
    assert yaw_pitch_roll_deg(a.pose.R) == pytest.approx((30.0, 10.0, -2.0))
    np.testing.assert_allclose(b.position, [4.0, 5.0, 6.0])
    assert b.pose is None
    assert math.isnan(c.position[2]) and c.pose is None
    # x, y rows need no frame
    (only,) = read_truth(_csv(folder / "xy.csv", "image,x,y\nc.png,1,2\n")).values()
    assert only.position[:2].tolist() == [1.0, 2.0]


@pytest.mark.parametrize("header,row,pattern", [
    ("image,lat,lon,x,y", "c.png,48,11,1,2", r"line 2, column 'x': give the position as lat, lon"),
    ("image,lat", "c.png,48", r"line 2, column 'lon': lat without lon"),
    ("image,x,y,height_m", "c.png,1,2,3", r"line 2, column 'height_m': height_m goes with lat/lon"),
    ("image,yaw", "c.png,1", r"line 2, column 'lat': no position"),
    ("image,x,y,yaw,pitch", "c.png,1,2,3,4", r"line 2, column 'roll': the orientation needs yaw, pitch and roll"),
    ("image,x,y,yaw,pitch,roll", "c.png,1,2,3,95,0", r"line 2, column 'pitch': 95 must be <= 90"),
    ("image,x,y,z", "c.png,1,two,3", r"line 2, column 'y': 'two' is not a number"),
    ("image,lat,lon", "c.png,48,11", r"line 2, column 'lat': lat/lon truth needs the city's local frame"),
    ("image,x,y,roll_deg", "c.png,1,2,3", r"line 1: unknown column\(s\) 'roll_deg'"),
])
def test_bad_truth_rows_name_file_line_and_column(folder, header, row, pattern):
    path = _csv(folder / "bad_truth.csv", f"{header}\n{row}\n")
    with pytest.raises(QueryError, match=pattern) as info:
        read_truth(path)
    assert str(path) in str(info.value)


def test_truth_listed_twice(folder):
    path = _csv(folder / "t.csv", "image,x,y\nc.png,1,2\n./c.png,1,2\n")
    with pytest.raises(QueryError, match=r"line 3, column 'image': '\./c\.png' is listed twice \(first on line 2\)"):
        read_truth(path)


def test_attach_truth_by_path_then_by_name(folder):
    queries = read_queries(_csv(folder / "q.csv", "image,fov\nimgs/a.png,60\nc.png,60\n"))
    truth = read_truth(_csv(folder / "other" / "t.csv", "image,x,y\n../imgs/a.png,1,2\nc.png,3,4\n"))
    a, c = attach_truth(queries, truth)
    assert a.truth.position[:2].tolist() == [1.0, 2.0]     # by resolved path
    assert c.truth.position[:2].tolist() == [3.0, 4.0]     # other/c.png does not exist: matched by its file name
    with pytest.raises(QueryError, match=r"t\.csv: no ground truth for 1 of 2 queries \(c\.png\)"):
        attach_truth(queries, read_truth(_csv(folder / "t2.csv", "image,x,y\nimgs/a.png,1,2\n")), source="t.csv")


# ---------------------------------------------------------------------------------------------------- the CLI
def _cli(argv: list[str]) -> int:
    try:
        return main([str(a) for a in argv])
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 1


@pytest.mark.parametrize("extra,pattern", [
    (["IMG"], "not both"),
    (["--heading", "10"], "--heading cannot be combined with --queries"),
    (["--gnss", "48", "11", "5"], "--gnss cannot be combined with --queries"),
])
def test_localise_queries_flag_checks(folder, capsys, extra, pattern):
    q = _csv(folder / "q.csv", "image\nc.png\n")
    (folder / "city").mkdir()
    images = [folder / "c.png"] if extra == ["IMG"] else []
    argv = ["localise", folder / "city", *images, "--queries", q, "--out", folder / "fixes.geojson"]
    argv += [e for e in extra if e != "IMG"]
    assert _cli(argv) == 2
    assert pattern in capsys.readouterr().err


def test_localise_needs_images_or_queries(folder, capsys):
    (folder / "city").mkdir()
    assert _cli(["localise", folder / "city", "--out", folder / "fixes.geojson"]) == 2
    assert "give query IMAGEs or --queries FILE.csv" in capsys.readouterr().err


@pytest.mark.parametrize("extra,pattern", [
    (["--queries", "Q"], "--truth FILE is needed with --queries FILE"),
    (["--truth", "Q"], "--truth goes with --queries FILE"),
    (["--queries", "Q", "--truth", "Q", "--seed", "3"], "--seed applies to synthetic cities only"),
    (["--queries", "Q", "--truth", "Q", "--exact-metadata"], "--exact-metadata applies to synthetic cities only"),
    (["--queries", "absent.csv", "--truth", "Q"], "--queries absent.csv: query metadata CSV not found"),
    (["--queries", "0"], "--queries: must be an integer >= 1"),
])
def test_evaluate_queries_flag_checks(folder, capsys, monkeypatch, extra, pattern):
    q = _csv(folder / "q.csv", "image\nc.png\n")
    (folder / "city").mkdir()
    monkeypatch.chdir(folder)
    argv = ["evaluate", folder / "city", "--out", folder / "out"] + [q if e == "Q" else e for e in extra]
    assert _cli(argv) == 2
    assert pattern in capsys.readouterr().err


def test_evaluate_queries_number_is_still_the_synthetic_limit():
    from peng_geo.cli import build_parser
    args = build_parser().parse_args(["evaluate", "city", "--out", "o", "--queries", "7"])
    assert args.queries == 7


def _write_photo_csvs(queries: list[Query], out: Path) -> tuple[Path, Path]:
    """A synthetic city's simulated queries as the query metadata and ground-truth CSVs a photo user would write."""
    qrows, trows = [], []
    for q in queries:
        c = q.camera
        qrows.append(f"{Path(q.image).resolve()},{q.gnss.lat!r},{q.gnss.lon!r},{q.gnss.sigma_m},{q.heading_deg!r},"
                     f"{q.heading_sigma_deg},{c.fx!r},{c.fy!r},{c.cx!r},{c.cy!r}")
        values = [*map(float, q.truth.pose.center), *yaw_pitch_roll_deg(q.truth.pose.R)]
        trows.append(f"{Path(q.image).resolve()}," + ",".join(repr(v) for v in values))
    qf = _csv(out / "queries.csv", "image,lat,lon,gnss_sigma_m,heading,heading_sigma_deg,fx,fy,cx,cy\n"
              + "\n".join(qrows) + "\n")
    tf = _csv(out / "truth.csv", "image,x,y,z,yaw,pitch,roll\n" + "\n".join(trows) + "\n")
    return qf, tf


@pytest.mark.slow
def test_photo_path_gives_the_synthetic_records(tiny_store, tmp_path, capsys):
    """The tiny city's first queries written out as a photo city's CSVs: `peng-geo evaluate --queries --truth` gives
    the records (errors, rotation errors) the synthetic evaluation gives for the same sensor values."""
    from peng_geo.evaluate import evaluate_queries, photo_queries, synth_queries
    from peng_geo.localise.config import PipelineConfig
    from peng_geo.pipeline import PEnG
    from peng_geo.synth import load_synth_city

    city_dir, store, _ = tiny_store
    city = load_synth_city(city_dir)
    synth = synth_queries(city, limit=3)
    qf, tf = _write_photo_csvs(synth, tmp_path)
    photo = photo_queries(city_dir, qf, tf)
    assert [q.truth.edge for q in photo] == [q.truth.edge for q in synth]     # the nearest edge is the true one
    for p, s in zip(photo, synth):
        assert p.camera == s.camera and p.gnss == s.gnss and p.heading_deg == pytest.approx(s.heading_deg)
        np.testing.assert_allclose(p.truth.pose.R, s.truth.pose.R, atol=1e-9)
    peng = PEnG(city_dir, PipelineConfig(retrieval="sameview"), store_dir=store)
    expected = evaluate_queries(peng, synth, tmp_path / "synth.jsonl")
    assert _cli(["evaluate", city_dir, "--store", store, "--queries", qf, "--truth", tf, "--backends", "sameview",
                 "--out", tmp_path / "out", "--quiet"]) == 0
    assert "photo city" in capsys.readouterr().out
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    (row,) = metrics["runs"]
    assert row["backend"] == "sameview" and row["n_queries"] == 3 and "max_m" in row
    assert metrics["cities"][0]["n_with_orientation"] == 3
    got = [json.loads(line) for line in next((tmp_path / "out").rglob("sameview.jsonl")).read_text().splitlines()]
    for g, e in zip(got, expected):
        assert g["success"] == e["success"]
        if e["error_m"] is not None:
            assert g["error_m"] == pytest.approx(e["error_m"], abs=1e-6)
            assert g["rotation_error_deg"] == pytest.approx(e["rotation_error_deg"], abs=1e-6)


def test_truth_type_is_the_localisation_one(folder):
    (t,) = read_truth(_csv(folder / "t.csv", "image,x,y\nc.png,1,2\n")).values()
    assert isinstance(t, Truth)


@pytest.mark.slow
def test_localise_queries_csv_on_the_tiny_city(tiny_store, tmp_path, capsys):
    """`peng-geo localise CITY --queries FILE`: one feature per CSV row, in order; a missing image is a failed fix
    with its reason and the others go on."""
    from peng_geo.evaluate import synth_queries
    from peng_geo.synth import load_synth_city

    city_dir, store, _ = tiny_store
    synth = synth_queries(load_synth_city(city_dir), limit=2)
    qf, _ = _write_photo_csvs(synth, tmp_path)
    qf.write_text(qf.read_text() + "missing.jpg,,,,,,,,,\n")
    out = tmp_path / "fixes.geojson"
    assert _cli(["localise", city_dir, "--queries", qf, "--store", store, "--out", out]) == 0
    features = json.loads(out.read_text())["features"]
    assert [Path(f["properties"]["image"]).name for f in features] == [Path(q.image).name for q in synth] + \
        ["missing.jpg"]
    assert sum(f["properties"]["success"] for f in features[:2]) >= 1
    assert not features[2]["properties"]["success"] and "missing.jpg" in features[2]["properties"]["reason"]
    assert "failed" in capsys.readouterr().out
