"""Capture-metadata readers of the geotagged-image builder: Mapillary ImageDescription JSON, XMP (GPano, drone-dji,
Pix4D Camera), sidecar CSV / GeoJSON, name order, and the precedence between sources. Every image is written here
with Pillow, so each answer is known; positions are placed with geographiclib."""
from __future__ import annotations

import json
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from peng_geo.errors import GraphFormatError
from peng_geo.graph import build_from_images
from peng_geo.graph.capture import parse_timestamp, read_positions
from test_graph_builders import ORIGIN, _dms, _rational, direct

T0 = datetime(2024, 5, 1, 10, 0, 0, tzinfo=timezone.utc)


def write_image(path: Path, *, latlon: tuple[float, float] | None = None, when: datetime | None = None,
                heading: float | None = None, description: str | None = None, xmp: str | None = None) -> Path:
    """A small JPEG with only the metadata asked for: EXIF GPS / DateTimeOriginal / GPSImgDirection, an EXIF
    ImageDescription, an XMP packet."""
    path.parent.mkdir(parents=True, exist_ok=True)
    exif = Image.Exif()
    if latlon is not None:
        gps = exif.get_ifd(0x8825)
        gps[1], gps[2] = ("N" if latlon[0] >= 0 else "S"), _dms(latlon[0])
        gps[3], gps[4] = ("E" if latlon[1] >= 0 else "W"), _dms(latlon[1])
        if heading is not None:
            gps[16], gps[17] = "T", _rational(heading, 100)
    if when is not None:
        exif.get_ifd(0x8769)[0x9003] = when.strftime("%Y:%m:%d %H:%M:%S")
    if description is not None:
        exif[0x010E] = description
    extra = {"xmp": xmp.encode("utf-8")} if xmp is not None else {}
    Image.new("RGB", (32, 24), (100, 110, 120)).save(path, exif=exif, quality=90, **extra)
    return path


def mapillary_json(latlon, when: datetime, *, true_heading=None, magnetic_heading=None, sequence="seq-1") -> str:
    compass = {k: v for k, v in (("TrueHeading", true_heading), ("MagneticHeading", magnetic_heading))
               if v is not None}
    return json.dumps({"MAPLatitude": latlon[0], "MAPLongitude": latlon[1], "MAPAltitude": 35.0,
                       "MAPCaptureTime": when.strftime("%Y_%m_%d_%H_%M_%S_") + f"{when.microsecond // 1000:03d}",
                       "MAPCompassHeading": compass, "MAPSequenceUUID": sequence, "MAPDeviceMake": "Test"})


def xmp_packet(inner: str, **namespaces: str) -> str:
    ns = " ".join(f'xmlns:{k.replace("_", "-")}="{v}"' for k, v in namespaces.items())
    return ('<?xpacket begin="\ufeff" id="W5M0MpCehiHzreSzNTczkc9d"?><x:xmpmeta xmlns:x="adobe:ns:meta/">'
            '<rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">'
            f'<rdf:Description rdf:about="" {ns} {inner}/></rdf:RDF></x:xmpmeta><?xpacket end="w"?>')


def chain_of(g) -> list[str]:
    """The node ids of a graph that is one edge, in edge order."""
    assert len(g.edges) == 1, f"expected one road, got {len(g.edges)}"
    e = g.edges[0]
    return [g.node_ids[i] for i in (e.u, *e.secondary, e.v)]


# ---------------------------------------------------------------------------------------------- Mapillary
def _mapillary_drive(folder: Path, n: int = 8, pause_after: int | None = None) -> list[str]:
    """A drive north, 10 m apart, with GPS in EXIF and time / heading / sequence only in the Mapillary JSON. File
    names are shuffled against capture order. Returns the names in capture order."""
    names = [f"m_{k:02d}.jpg" for k in np.random.default_rng(3).permutation(n)]
    for k, name in enumerate(names):
        when = T0 + timedelta(seconds=1.5 * k, minutes=20 if pause_after is not None and k > pause_after else 0)
        ll = direct(ORIGIN, 0.0, 10.0 * k)
        write_image(folder / name, latlon=ll, description=mapillary_json(ll, when, true_heading=4.0 + k))
    return names


def test_mapillary_folder_builds_one_sequence_in_capture_time_order(tmp_path):
    names = _mapillary_drive(tmp_path)
    g = build_from_images(tmp_path)
    b = g.metadata["build"]
    assert b["sequences"] == 1 and b["images_used"] == 8 and b["images_skipped"] == 0
    assert b["time_from_mapillary"] == 8 and b["heading_from_mapillary"] == 8 and b["position_from_mapillary"] == 8
    assert chain_of(g) in (names, names[::-1])
    for i, nid in enumerate(g.node_ids):
        assert g.yaw_deg[i] == pytest.approx(4.0 + names.index(nid), abs=1e-9)   # MAPCompassHeading.TrueHeading


def test_mapillary_sequence_id_is_not_split_by_a_pause(tmp_path):
    names = _mapillary_drive(tmp_path, pause_after=3)       # 20 minutes between the 4th and 5th image
    g = build_from_images(tmp_path, max_gap_s=60.0)
    assert g.metadata["build"]["sequences"] == 1 and chain_of(g) in (names, names[::-1])


def test_mapillary_magnetic_heading_gets_the_declination(tmp_path):
    for k in range(3):
        ll = direct(ORIGIN, 0.0, 10.0 * k)
        write_image(tmp_path / f"{k}.jpg", latlon=ll,
                    description=mapillary_json(ll, T0 + timedelta(seconds=k), magnetic_heading=350.0))
    g = build_from_images(tmp_path, magnetic_declination_deg=15.0)
    np.testing.assert_allclose(g.yaw_deg, 5.0, atol=1e-9)
    assert g.metadata["build"]["headings_magnetic"] == 3


def test_mapillary_beats_exif_and_plain_descriptions_are_ignored(tmp_path):
    ll = direct(ORIGIN, 0.0, 10.0)
    write_image(tmp_path / "a.jpg", latlon=ORIGIN, when=T0, heading=90.0,
                description=mapillary_json(ORIGIN, T0, true_heading=30.0))
    write_image(tmp_path / "b.jpg", latlon=ll, when=T0 + timedelta(seconds=1), heading=90.0,
                description="OLYMPUS DIGITAL CAMERA")
    g = build_from_images(tmp_path)
    yaw = dict(zip(g.node_ids, g.yaw_deg))
    assert yaw["a.jpg"] == pytest.approx(30.0) and yaw["b.jpg"] == pytest.approx(90.0)


def test_malformed_mapillary_time_is_a_bad_image_naming_the_field(tmp_path):
    write_image(tmp_path / "ok.jpg", latlon=ORIGIN, when=T0)
    doc = json.loads(mapillary_json(ORIGIN, T0))
    doc["MAPCaptureTime"] = "yesterday"
    write_image(tmp_path / "bad.jpg", latlon=ORIGIN, description=json.dumps(doc))
    g = build_from_images(tmp_path)
    [skip] = g.metadata["skipped_images"]
    assert skip["path"] == "bad.jpg" and skip["reason"] == "bad_metadata" and "MAPCaptureTime" in skip["detail"]


# ---------------------------------------------------------------------------------------------- XMP
GPANO = "http://ns.google.com/photos/1.0/panorama/"
DJI = "http://www.dji.com/drone-dji/1.0/"
PIX4D = "http://pix4d.com/camera/1.0/"
XMP_NS = "http://ns.adobe.com/xap/1.0/"


def test_xmp_gpano_heading_and_create_date(tmp_path):
    for k in range(4):   # EXIF has the position only; time and heading come from XMP
        when = (T0 + timedelta(seconds=2 * k)).strftime("%Y-%m-%dT%H:%M:%S") + "+00:00"
        packet = xmp_packet(f'GPano:PoseHeadingDegrees="{100.0 + k}" xmp:CreateDate="{when}"', GPano=GPANO,
                            xmp=XMP_NS)
        write_image(tmp_path / f"p{3 - k}.jpg", latlon=direct(ORIGIN, 90.0, 10.0 * k), xmp=packet)
    g = build_from_images(tmp_path)
    assert chain_of(g) in (["p3.jpg", "p2.jpg", "p1.jpg", "p0.jpg"], ["p0.jpg", "p1.jpg", "p2.jpg", "p3.jpg"])
    yaw = dict(zip(g.node_ids, g.yaw_deg))
    assert yaw["p3.jpg"] == pytest.approx(100.0) and yaw["p0.jpg"] == pytest.approx(103.0)
    assert g.metadata["build"]["heading_from_xmp"] == 4 and g.metadata["build"]["time_from_xmp"] == 4


def test_xmp_drone_dji_position_and_gimbal_yaw(tmp_path):
    for k in range(3):   # no EXIF at all: DJI's XMP, with its own 'GpsLongtitude' spelling
        lat, lon = direct(ORIGIN, 0.0, 10.0 * k)
        when = (T0 + timedelta(seconds=k)).strftime("%Y-%m-%dT%H:%M:%SZ")
        packet = xmp_packet(f'drone-dji:GpsLatitude="{lat:+.9f}" drone-dji:GpsLongtitude="{lon:+.9f}" '
                            f'drone-dji:FlightYawDegree="-10.0" drone-dji:GimbalYawDegree="-90.5" '
                            f'xmp:CreateDate="{when}"', drone_dji=DJI, xmp=XMP_NS)
        write_image(tmp_path / f"DJI_{k:04d}.jpg", xmp=packet)
    g = build_from_images(tmp_path)
    assert g.num_nodes == 3 and g.metadata["build"]["position_from_xmp"] == 3
    np.testing.assert_allclose(g.yaw_deg, 269.5)                # gimbal yaw, not flight yaw, wrapped to [0, 360)
    i = g.node_ids.index("DJI_0002.jpg")
    np.testing.assert_allclose([g.lat[i], g.lon[i]], direct(ORIGIN, 0.0, 20.0), atol=1e-8)


def test_xmp_pix4d_camera_yaw_as_an_element(tmp_path):
    for k in range(2):
        inner = f'><Camera:Yaw>{45.0 + k}</Camera:Yaw></rdf:Description><rdf:Description rdf:about=""'
        write_image(tmp_path / f"c{k}.jpg", latlon=direct(ORIGIN, 45.0, 10.0 * k), when=T0 + timedelta(seconds=k),
                    xmp=xmp_packet(inner, Camera=PIX4D))
    g = build_from_images(tmp_path)
    np.testing.assert_allclose(sorted(g.yaw_deg), [45.0, 46.0])


def test_malformed_xmp_is_a_bad_image(tmp_path):
    write_image(tmp_path / "ok.jpg", latlon=ORIGIN, when=T0)
    write_image(tmp_path / "bad.jpg", latlon=ORIGIN, when=T0, xmp='<x:xmpmeta xmlns:x="adobe:ns:meta/"><unclosed')
    g = build_from_images(tmp_path)
    assert [(s["path"], s["reason"]) for s in g.metadata["skipped_images"]] == [("bad.jpg", "bad_metadata")]


# ---------------------------------------------------------------------------------------------- sidecar files
def _bare_images(folder: Path, n: int) -> list[str]:
    names = [f"sub/frame{k}.jpg" for k in range(n)]
    for name in names:
        write_image(folder / name)
    return names


def test_positions_csv_gives_position_heading_and_time(tmp_path):
    _bare_images(tmp_path / "imgs", 4)
    rows = ["filename;latitude;longitude;heading;time"]
    for k in range(4):   # capture order is the reverse of name order; one row by bare name, the others by path
        lat, lon = direct(ORIGIN, 180.0, 10.0 * k)
        name = "frame0.jpg" if k == 3 else f"sub/frame{3 - k}.jpg"
        rows.append(f"{name};{lat:.9f};{lon:.9f};{180 + k};{(T0 + timedelta(seconds=k)).isoformat()}")
    (tmp_path / "pos.csv").write_text("\n".join(rows) + "\n")
    g = build_from_images(tmp_path / "imgs", positions=tmp_path / "pos.csv")
    assert chain_of(g) in ([f"sub/frame{k}.jpg" for k in (3, 2, 1, 0)], [f"sub/frame{k}.jpg" for k in range(4)])
    yaw = dict(zip(g.node_ids, g.yaw_deg))
    assert yaw["sub/frame3.jpg"] == pytest.approx(180.0) and yaw["sub/frame0.jpg"] == pytest.approx(183.0)
    assert g.metadata["build"]["positions_matched"] == 4 and g.metadata["build"]["position_from_positions"] == 4


def test_positions_geojson_overrides_exif_and_counts_unmatched_rows(tmp_path):
    write_image(tmp_path / "imgs" / "a.jpg", latlon=direct(ORIGIN, 0.0, 500.0), when=T0)   # EXIF is 500 m off
    write_image(tmp_path / "imgs" / "b.jpg", latlon=direct(ORIGIN, 0.0, 10.0), when=T0 + timedelta(seconds=1))
    feats = [{"type": "Feature", "geometry": {"type": "Point", "coordinates": [ORIGIN[1], ORIGIN[0]]},
              "properties": {"file": "a.jpg", "compass_angle": 12.5,
                             "captured_at": int(T0.timestamp() * 1000)}},          # Mapillary-API style, ms
             {"type": "Feature", "geometry": {"type": "Point", "coordinates": [ORIGIN[1], ORIGIN[0]]},
              "properties": {"file": "ghost.jpg"}}]
    (tmp_path / "pos.geojson").write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    g = build_from_images(tmp_path / "imgs", positions=tmp_path / "pos.geojson")
    i = g.node_ids.index("a.jpg")
    np.testing.assert_allclose([g.lat[i], g.lon[i]], ORIGIN, atol=1e-9)
    assert g.yaw_deg[i] == pytest.approx(12.5)
    assert g.metadata["build"]["positions_unmatched"] == 1 and g.metadata["build"]["sequences"] == 1


@pytest.mark.parametrize("text, message", [
    ("name,lat\nx.jpg,1\n", "lacks a column for lon"),
    ("file,lat,lon\nx.jpg,91,0\n", "out of range"),
    ("file,lat,lon\nx.jpg,abc,0\n", "'abc' is not a number"),
    ("file,lat,lon,time\nx.jpg,1,1,soon\n", "line 2: time 'soon'"),
    ("file,lat,lon\nx.jpg,1,1\nx.jpg,1,1\n", "line 3: 'x.jpg' is listed twice"),
    ('{"type": "FeatureCollection", "features": [{"geometry": {"type": "LineString"}}]}', "features.0. must have"),
    ("file,lat,lon\n", "lists no images"),
])
def test_positions_file_errors_name_the_file_and_row(tmp_path, text, message):
    path = tmp_path / "pos.csv"
    path.write_text(text)
    with pytest.raises(GraphFormatError, match=message) as info:
        read_positions(path)
    assert "pos.csv" in str(info.value)


def test_positions_naming_no_image_is_an_error(tmp_path):
    _bare_images(tmp_path / "imgs", 2)
    (tmp_path / "pos.csv").write_text("file,lat,lon\nelsewhere/x.jpg,52.5,13.4\n")
    with pytest.raises(GraphFormatError, match="none of its 1 file names .*'elsewhere/x.jpg'"):
        build_from_images(tmp_path / "imgs", positions=tmp_path / "pos.csv")


# ---------------------------------------------------------------------------------------------- name order
def test_order_name_for_folders_without_capture_times(tmp_path):
    for k in (1, 2, 10, 11):      # natural order 1, 2, 10, 11 is along the road; plain string order is not
        write_image(tmp_path / f"img_{k}.jpg", latlon=direct(ORIGIN, 0.0, 10.0 * [1, 2, 10, 11].index(k)))
    with pytest.raises(GraphFormatError, match="no capture time") as info:
        build_from_images(tmp_path)
    assert "order='name'" in str(info.value) and "--order name" in info.value.cli_message()
    g = build_from_images(tmp_path, order="name")
    assert chain_of(g) in (["img_1.jpg", "img_2.jpg", "img_10.jpg", "img_11.jpg"],
                           ["img_11.jpg", "img_10.jpg", "img_2.jpg", "img_1.jpg"])
    assert g.metadata["build"]["order"] == "name" and g.metadata["build"]["headings_missing"] == 4


def test_order_name_splits_on_a_jump(tmp_path):
    for k in range(6):
        write_image(tmp_path / f"{k}.jpg", latlon=direct(ORIGIN, 0.0, 10.0 * k + (400.0 if k >= 3 else 0.0)))
    g = build_from_images(tmp_path, order="name", max_jump_m=50.0)
    assert g.metadata["build"]["sequences"] == 2 and len(g.edges) == 2


# ---------------------------------------------------------------------------------------------- time parsing
@pytest.mark.parametrize("stamp, expected", [
    ("2024_05_01_10_00_00_250", T0.timestamp() + 0.25),            # Mapillary, UTC
    ("2024-05-01T12:00:00+02:00", T0.timestamp()),                # ISO 8601 with an offset
    ("2024-05-01T10:00:00.5Z", T0.timestamp() + 0.5),
    ("2024:05:01 10:00:00", T0.timestamp()),                      # EXIF, no offset
    ("0000:00:00 00:00:00", None), ("soon", None), (None, None),
])
def test_parse_timestamp(stamp, expected):
    got = parse_timestamp(stamp)
    assert got == (pytest.approx(expected) if expected is not None else None)
