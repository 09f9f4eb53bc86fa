"""Tests of the OSM and geotagged-image graph builders against independent ground truth.

Positions are placed with geographiclib's Direct problem and lengths / bearings checked with its Inverse problem;
the image tests write their own EXIF (GPS rationals, headings, times) with Pillow, so the answers are known.
"""
from __future__ import annotations

import gzip
import time
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import pytest
from geographiclib.geodesic import Geodesic
from PIL import Image, TiffImagePlugin

from peng_geo.errors import GraphFormatError, ImageError
from peng_geo.graph import DRIVABLE, build_from_images, build_from_osm

WGS84 = Geodesic.WGS84
ORIGIN = (52.5, 13.4)


def direct(latlon: tuple[float, float], azimuth: float, dist: float) -> tuple[float, float]:
    g = WGS84.Direct(latlon[0], latlon[1], azimuth, dist)
    return g["lat2"], g["lon2"]


def geodesic_m(a: tuple[float, float], b: tuple[float, float]) -> float:
    return WGS84.Inverse(a[0], a[1], b[0], b[1])["s12"]


def azimuth_deg(a: tuple[float, float], b: tuple[float, float]) -> float:
    return WGS84.Inverse(a[0], a[1], b[0], b[1])["azi1"] % 360.0


def angle_diff(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


# ============================================================================================== OSM: hand-made file
def _osm_nodes() -> dict[int, tuple[float, float]]:
    """A plus-shaped junction C with arms N (through a shape point), E, S, W of 100 m; a road going on 50 m north of
    N (T1) and out of the file; a service road east of E; a footway; an L-shaped road (80 m north then 60 m east)
    split into two ways at a point of its second leg; an area=yes residential square."""
    c = ORIGIN
    n = {1: c, 2: direct(c, 0, 50), 3: direct(c, 0, 100), 4: direct(c, 90, 100), 5: direct(c, 180, 100),
         6: direct(c, 270, 100)}
    n[7] = direct(n[3], 0, 50)
    n[8] = direct(n[4], 90, 50)
    n[9] = direct(c, 45, 60)
    n[10] = direct(c, 135, 500)
    n[11] = direct(n[10], 0, 80)
    n[12] = direct(n[11], 90, 30)
    n[13] = direct(n[11], 90, 60)
    sq = direct(c, 225, 300)
    n.update({20: sq, 21: direct(sq, 90, 20), 22: direct(direct(sq, 90, 20), 0, 20), 23: direct(sq, 0, 20)})
    return n


_WAYS = [  # (way id, node refs, tags)
    (101, [3, 2, 1, 5], {"highway": "primary", "name": "Nord-Süd"}),
    (102, [6, 1, 4], {"highway": "residential"}),
    (103, [3, 7, 999], {"highway": "tertiary"}),               # 999 is not in the file: a dangling reference
    (104, [4, 8], {"highway": "service"}),
    (105, [1, 9], {"highway": "footway"}),
    (106, [10, 11, 12], {"highway": "residential"}),
    (107, [12, 13], {"highway": "residential"}),                # the L continues: node 12 is not a junction
    (108, [20, 21, 22, 23, 20], {"highway": "residential", "area": "yes"}),
]
# The OSM nodes along each expected edge (from one junction to the other), for geodesic lengths.
_EXPECTED_EDGES = {(1, 7): [1, 2, 3, 7], (1, 4): [1, 4], (1, 5): [1, 5], (1, 6): [1, 6], (10, 13): [10, 11, 12, 13]}


def _osm_xml(nodes: dict[int, tuple[float, float]], ways: list) -> str:
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', '<osm version="0.6" generator="test">']
    for nid, (lat, lon) in nodes.items():
        lines.append(f' <node id="{nid}" version="1" lat="{lat:.9f}" lon="{lon:.9f}"/>')
    lines.append(' <node id="50" lat="52.6" lon="13.5"><tag k="amenity" v="bench"/></node>')
    for wid, refs, tags in ways:
        lines.append(f' <way id="{wid}" version="1">')
        lines += [f'  <nd ref="{r}"/>' for r in refs]
        lines += [f'  <tag k="{k}" v="{v}"/>' for k, v in tags.items()]
        lines.append(" </way>")
    lines.append(' <relation id="1"><member type="way" ref="101" role=""/></relation>')
    lines.append("</osm>")
    return "\n".join(lines) + "\n"


@pytest.fixture()
def osm_nodes() -> dict[int, tuple[float, float]]:
    return _osm_nodes()


@pytest.fixture()
def osm_plain(tmp_path: Path, osm_nodes) -> Path:
    p = tmp_path / "town.osm"
    p.write_text(_osm_xml(osm_nodes, _WAYS), encoding="utf-8")
    return p


@pytest.fixture()
def osm_gz(tmp_path: Path, osm_plain: Path) -> Path:
    p = tmp_path / "town.osm.gz"
    p.write_bytes(gzip.compress(osm_plain.read_bytes()))
    return p


def _edge_between(g, a: int, b: int):
    ia, ib = g.index_of(f"osm:{a}"), g.index_of(f"osm:{b}")
    found = [e for e in g.edges if {e.u, e.v} == {ia, ib}]
    assert len(found) == 1, f"expected one edge between osm:{a} and osm:{b}, found {len(found)}"
    return found[0]


def _primary_ids(g) -> set[str]:
    return {g.node_ids[i] for i in g.primary_indices()}


def test_osm_plain_topology_and_cleaning_counts(osm_plain):
    g = build_from_osm(osm_plain)
    # Junction C, dead ends T1 (the arm north goes on to it), E, S, W, and the two ends of the L.
    assert _primary_ids(g) == {f"osm:{i}" for i in (1, 7, 4, 5, 6, 10, 13)}
    assert len(g.edges) == 5
    for a, b in _EXPECTED_EDGES:
        _edge_between(g, a, b)
    build = g.metadata["build"]
    assert build["dangling_refs"] == 1 and build["segments_dropped_dangling"] == 1
    assert build["highway_areas_skipped"] == 1
    assert build["ways:primary"] == 1 and build["ways:residential"] == 3 and "ways:service" not in build
    assert build["ways_read"] == len(_WAYS)
    # OSM shape points and the split node of the L are not nodes of the city graph.
    assert not {"osm:2", "osm:3", "osm:11", "osm:12"} & set(g.node_ids)


@pytest.mark.parametrize("which", ["plain", "gz"])
def test_osm_edge_lengths_spacing_and_bearings(which, osm_plain, osm_gz, osm_nodes):
    g = build_from_osm(osm_plain if which == "plain" else osm_gz)
    for (a, b), refs in _EXPECTED_EDGES.items():
        e = _edge_between(g, a, b)
        truth = sum(geodesic_m(osm_nodes[p], osm_nodes[q]) for p, q in zip(refs[:-1], refs[1:]))
        assert e.length_m == pytest.approx(truth, rel=0.005), (a, b)
        steps = np.diff([0.0, *e.offsets_m, e.length_m])
        assert len(e.secondary) == round(truth / 10.0) - 1
        np.testing.assert_allclose(steps, 10.0, atol=0.1)
        # Secondaries lie on the way geometry: within 1 cm of the road, wherever it bends.
        for q in e.secondary:
            assert g.nearest_edge(g.lat[q], g.lon[q]).distance_m < 0.01
    c = g.index_of("osm:1")
    expected_leaving_c = {7: 0.0, 4: 90.0, 5: 180.0, 6: 270.0}
    for b, bearing in expected_leaving_c.items():
        assert angle_diff(_edge_between(g, 1, b).bearing_leaving(c), bearing) < 0.5
    assert angle_diff(_edge_between(g, 1, 7).bearing_leaving(g.index_of("osm:7")), 180.0) < 0.5
    ell = _edge_between(g, 10, 13)
    assert angle_diff(ell.bearing_leaving(g.index_of("osm:10")), 0.0) < 0.5     # the L leaves L0 northwards
    assert angle_diff(ell.bearing_leaving(g.index_of("osm:13")), 270.0) < 0.5   # and L2 westwards


def test_osm_gzip_detected_by_magic_bytes_not_extension(tmp_path, osm_plain, osm_gz):
    gz_named_osm = tmp_path / "gzipped.osm"
    gz_named_osm.write_bytes(osm_gz.read_bytes())
    plain_named_gz = tmp_path / "plain.osm.gz"
    plain_named_gz.write_bytes(osm_plain.read_bytes())
    ref = build_from_osm(osm_plain)
    for p in (gz_named_osm, plain_named_gz):
        g = build_from_osm(p)
        assert g.node_ids == ref.node_ids
        np.testing.assert_array_equal(g.lat, ref.lat)


def test_osm_highway_selection_bbox_and_components(osm_plain, osm_nodes):
    with_service = build_from_osm(osm_plain, highway_types=DRIVABLE | {"service"})
    assert "osm:4" not in _primary_ids(with_service) and "osm:8" in _primary_ids(with_service)
    assert _edge_between(with_service, 1, 8).length_m == pytest.approx(150.0, rel=0.005)

    lats = [osm_nodes[i][0] for i in (1, 3, 5, 7)]
    lons = [osm_nodes[i][1] for i in (4, 6)]
    boxed = build_from_osm(osm_plain, bbox=(min(lats) - 1e-4, min(lons) - 1e-4, max(lats) + 1e-4, max(lons) + 1e-4))
    assert _primary_ids(boxed) == {f"osm:{i}" for i in (1, 7, 4, 5, 6)}
    assert boxed.metadata["build"]["segments_dropped_bbox"] == 3

    big_only = build_from_osm(osm_plain, min_component_size=5)   # the L has 4 OSM nodes
    assert _primary_ids(big_only) == {f"osm:{i}" for i in (1, 7, 4, 5, 6)}
    assert big_only.metadata["build"]["components_dropped"] == 1


def test_osm_secondary_ids_unique_and_spacing_parameter(osm_plain):
    g = build_from_osm(osm_plain, secondary_spacing_m=25.0)
    sec = [g.node_ids[i] for i in g.secondary_indices()]
    assert len(sec) == len(set(sec)) and all(s.startswith("osm:") for s in sec)
    e = _edge_between(g, 1, 4)
    np.testing.assert_allclose(np.diff([0.0, *e.offsets_m, e.length_m]), 25.0, atol=0.1)


# ---------------------------------------------------------------------------------------------- OSM: bad inputs
def _write(tmp_path: Path, name: str, data: bytes) -> Path:
    p = tmp_path / name
    p.write_bytes(data)
    return p


@pytest.mark.parametrize("name,data,match", [
    ("text.osm", b"this is not xml at all\n", "not an OSM file"),
    ("empty.osm", b"", "empty"),
    ("html.osm", b"<html><body>hello</body></html>", "not <osm>"),
    ("cut.osm", b'<?xml version="1.0"?>\n<osm version="0.6">\n <node id="1" lat="52.5" lon="13.4"/>\n <way id=',
     "malformed OSM XML"),
])
def test_osm_not_osm_xml_gives_clear_error(tmp_path, name, data, match):
    p = _write(tmp_path, name, data)
    with pytest.raises(GraphFormatError, match=match) as info:
        build_from_osm(p)
    assert str(p) in str(info.value)


def test_osm_truncated_gzip(tmp_path, osm_gz):
    data = osm_gz.read_bytes()
    p = _write(tmp_path, "cut.osm.gz", data[: len(data) // 2])
    with pytest.raises(GraphFormatError, match="truncated") as info:
        build_from_osm(p)
    assert str(p) in str(info.value)


def test_osm_missing_file_and_no_drivable_ways(tmp_path, osm_nodes):
    with pytest.raises(GraphFormatError, match="not found"):
        build_from_osm(tmp_path / "nope.osm")
    p = tmp_path / "paths.osm"
    p.write_text(_osm_xml(osm_nodes, [w for w in _WAYS if w[2]["highway"] == "footway"]), encoding="utf-8")
    with pytest.raises(GraphFormatError, match="no ways with highway") as info:
        build_from_osm(p)
    assert str(p) in str(info.value)


def test_osm_only_dangling_segments(tmp_path, osm_nodes):
    p = tmp_path / "cut.osm"
    p.write_text(_osm_xml(osm_nodes, [(1, [998, 999], {"highway": "primary"})]), encoding="utf-8")
    with pytest.raises(GraphFormatError, match="no road segment left"):
        build_from_osm(p)


def test_osm_pbf_is_read_or_refused_clearly(tmp_path):
    # A PBF header without the optional pyosmium reader: the error says how to convert; with it: truncated.
    p = _write(tmp_path, "x.osm.pbf", b"\x00\x00\x00\x0e\n\tOSMHeader\x18\x10" + b"\x00" * 8)
    with pytest.raises(GraphFormatError) as info:
        build_from_osm(p)
    assert str(p) in str(info.value)
    try:
        import osmium  # noqa: F401
    except ImportError:
        assert "osmium cat" in str(info.value)


def test_osm_pbf_round_trip_with_pyosmium(tmp_path, osm_plain):
    osmium = pytest.importorskip("osmium", reason="PBF reading needs the optional package pyosmium")
    pbf = tmp_path / "town.pbf.osm"   # a misleading extension: the format comes from the magic bytes
    writer = osmium.SimpleWriter(osmium.io.File(str(pbf), "pbf"))
    for obj in osmium.FileProcessor(str(osm_plain)):
        writer.add(obj)
    writer.close()
    g, ref = build_from_osm(pbf), build_from_osm(osm_plain)
    assert g.node_ids == ref.node_ids
    np.testing.assert_allclose(g.lat, ref.lat, atol=1e-7)  # PBF stores 1e-7 degree fixed point


# ============================================================================================== OSM: real Berlin file
@pytest.mark.realdata
def test_osm_berlin_siegessaeule(data_root):
    path = data_root / "osm" / "berlin-siegessaeule.osm.gz"
    if not path.is_file():
        pytest.skip(f"data file {path} is absent")
    t0 = time.perf_counter()
    g = build_from_osm(path)
    elapsed = time.perf_counter() - t0
    s = g.stats()
    print(f"\nBerlin Siegessaeule OSM: n_primary={s['n_primary']} n_secondary={s['n_secondary']} "
          f"n_edges={s['n_edges']} junctions={s['n_junctions']} dead_ends={s['n_dead_ends']} "
          f"median_primary_spacing_m={s['median_primary_spacing_m']:.1f} "
          f"median_secondary_spacing_m={s['median_secondary_spacing_m']:.2f} road_km={s['total_road_km']:.2f} "
          f"build_s={elapsed:.2f} build={g.metadata['build']}")
    assert s["n_primary"] > 5 and s["n_secondary"] > 100

    on_edges = np.concatenate([np.asarray(e.secondary, dtype=int) for e in g.edges])
    assert len(on_edges) == len(set(on_edges.tolist()))                     # no secondary on two edges
    assert set(on_edges.tolist()) == set(g.secondary_indices().tolist())   # and none on no edge
    assert s["median_secondary_spacing_m"] == pytest.approx(10.0, abs=1.5)

    for e in g.edges:
        if not e.secondary:
            continue
        for end, first in ((e.u, e.secondary[0]), (e.v, e.secondary[-1])):
            truth = azimuth_deg((g.lat[end], g.lon[end]), (g.lat[first], g.lon[first]))
            assert angle_diff(e.bearing_leaving(end), truth) < 2.0, (e.index, g.node_ids[end])
        # The edge length follows the way geometry: geodesic sum over its polyline's points.
        lat, lon = g.frame.to_latlon(e.shape_xy)
        truth_len = sum(geodesic_m((lat[k], lon[k]), (lat[k + 1], lon[k + 1])) for k in range(len(lat) - 1))
        assert e.length_m == pytest.approx(truth_len, rel=0.005)


# ============================================================================================== images
T0 = datetime(2024, 5, 1, 10, 0, 0, tzinfo=timezone.utc)


def _rational(x: float, den: int = 10000) -> TiffImagePlugin.IFDRational:
    return TiffImagePlugin.IFDRational(int(round(x * den)), den)


def _dms(value: float) -> tuple:
    """Decimal degrees -> EXIF degree, minute, second rationals (seconds to 1e-4", ~3 mm)."""
    value = abs(value)
    d = int(value)
    m = int((value - d) * 60)
    s = (value - d - m / 60) * 3600
    return (TiffImagePlugin.IFDRational(d, 1), TiffImagePlugin.IFDRational(m, 1), _rational(s))


def write_geotagged(path: Path, latlon: tuple[float, float] | None, when: datetime, *, heading: float | None = None,
                    heading_ref: str = "T", offset: str | None = None, size: tuple[int, int] = (64, 48)) -> Path:
    """A JPEG whose EXIF says where (GPS rationals), when (local time, sub-seconds, offset) and which way."""
    path.parent.mkdir(parents=True, exist_ok=True)
    img = Image.new("RGB", size, (90, 120, 150))
    exif = Image.Exif()
    if latlon is not None:
        gps = exif.get_ifd(0x8825)
        gps[1], gps[2] = ("N" if latlon[0] >= 0 else "S"), _dms(latlon[0])
        gps[3], gps[4] = ("E" if latlon[1] >= 0 else "W"), _dms(latlon[1])
        if heading is not None:
            gps[16], gps[17] = heading_ref, _rational(heading, 100)
    ex = exif.get_ifd(0x8769)
    ex[0x9003] = when.strftime("%Y:%m:%d %H:%M:%S")
    ex[0x9291] = f"{when.microsecond // 1000:03d}"
    if offset is not None:
        ex[0x9011] = offset
    img.save(path, exif=exif, quality=90)
    return path


def _crossing_drives(folder: Path) -> dict[str, dict]:
    """Drive A northwards through ORIGIN (21 images, 10 m apart, every 0.5 s, true headings 3.25) and, later,
    drive B eastwards across it (20 images; magnetic headings 87.5) in a subfolder. File names are shuffled so that
    name order is not time order. Returns the truth per relative path."""
    truth = {}
    rng = np.random.default_rng(7)
    names = rng.permutation(41)
    for k in range(21):
        ll = direct(ORIGIN, 0 if k >= 10 else 180, abs(k - 10) * 10.0)
        rel = f"img_{names[k]:03d}.jpg"
        write_geotagged(folder / rel, ll, T0 + timedelta(seconds=0.5 * k), heading=3.25, heading_ref="T")
        truth[rel] = {"seq": "A", "k": k, "latlon": ll}
    for k in range(20):
        x = -96.0 + 10.0 * k   # passes 4 m east of A's image at ORIGIN
        ll = direct(ORIGIN, 90 if x >= 0 else 270, abs(x))
        rel = f"drive2/img_{names[21 + k]:03d}.jpg"
        write_geotagged(folder / rel, ll, T0 + timedelta(minutes=30, seconds=2 * k), heading=87.5, heading_ref="M")
        truth[rel] = {"seq": "B", "k": k, "latlon": ll}
    return truth


def test_images_crossing_drives_make_a_junction(tmp_path):
    truth = _crossing_drives(tmp_path)
    g = build_from_images(tmp_path, magnetic_declination_deg=2.5)
    assert g.num_nodes == 41 and set(g.node_ids) == set(truth)
    assert g.street_images == g.node_ids
    for i, nid in enumerate(g.node_ids):
        np.testing.assert_allclose([g.lat[i], g.lon[i]], truth[nid]["latlon"], atol=1e-7)
    b = g.metadata["build"]
    assert b["sequences"] == 2 and b["junction_links"] == 1
    assert b["headings_true"] == 21 and b["headings_magnetic"] == 20
    s = g.stats()
    assert s["n_junctions"] == 2 and s["n_dead_ends"] == 4 and s["n_edges"] == 5
    junctions = {(truth[g.node_ids[i]]["seq"], truth[g.node_ids[i]]["k"]) for i in g.primary_indices()
                 if len(g.edges_at(i)) == 3}
    assert junctions == {("A", 10), ("B", 10)}   # A's image at the crossing and B's image 4 m east of it


def test_images_ordered_by_time_not_name(tmp_path):
    truth = _crossing_drives(tmp_path)
    g = build_from_images(tmp_path)
    for e in g.edges:
        chain = [e.u, *e.secondary, e.v]
        seqs = {truth[g.node_ids[i]]["seq"] for i in chain}
        if len(seqs) == 1:   # a road along one drive: consecutive capture indices, 10 m apart
            ks = np.array([truth[g.node_ids[i]]["k"] for i in chain])
            assert np.all(np.abs(np.diff(ks)) == 1)
            steps = [geodesic_m(truth[g.node_ids[p]]["latlon"], truth[g.node_ids[q]]["latlon"])
                     for p, q in zip(chain[:-1], chain[1:])]
            np.testing.assert_allclose(steps, 10.0, atol=0.01)


def test_images_headings_true_and_magnetic(tmp_path):
    truth = _crossing_drives(tmp_path)
    for declination, expect_b in ((2.5, 90.0), (0.0, 87.5)):
        g = build_from_images(tmp_path, magnetic_declination_deg=declination)
        for i, nid in enumerate(g.node_ids):
            expected = 3.25 if truth[nid]["seq"] == "A" else expect_b
            assert g.yaw_deg[i] == pytest.approx(expected, abs=0.01)


def test_images_without_heading_face_the_direction_of_travel(tmp_path):
    for k in range(6):
        write_geotagged(tmp_path / f"{k}.jpg", direct(ORIGIN, 60.0, 8.0 * k), T0 + timedelta(seconds=k))
    g = build_from_images(tmp_path)
    assert g.metadata["build"]["headings_missing"] == 6
    np.testing.assert_allclose(g.yaw_deg, 60.0, atol=0.05)


def test_images_time_offsets_and_subseconds(tmp_path):
    # Local clock strings sort as b, c, a; in UTC (offsets applied) the order is a, b, c along the road.
    write_geotagged(tmp_path / "a.jpg", direct(ORIGIN, 0, 0.0), datetime(2024, 5, 1, 12, 0, 0), offset="+02:00")
    write_geotagged(tmp_path / "b.jpg", direct(ORIGIN, 0, 10.0), datetime(2024, 5, 1, 10, 0, 2), offset="+00:00")
    write_geotagged(tmp_path / "c.jpg", direct(ORIGIN, 0, 20.0), datetime(2024, 5, 1, 11, 0, 4), offset="+01:00")
    # Same second, ordered by SubSecTimeOriginal only.
    write_geotagged(tmp_path / "d.jpg", direct(ORIGIN, 0, 30.0),
                    datetime(2024, 5, 1, 10, 0, 5, 200000, tzinfo=timezone.utc))
    write_geotagged(tmp_path / "e.jpg", direct(ORIGIN, 0, 40.0),
                    datetime(2024, 5, 1, 10, 0, 5, 700000, tzinfo=timezone.utc))
    g = build_from_images(tmp_path)
    assert len(g.edges) == 1
    e = g.edges[0]
    chain = [g.node_ids[i] for i in (e.u, *e.secondary, e.v)]
    assert chain in (["a.jpg", "b.jpg", "c.jpg", "d.jpg", "e.jpg"], ["e.jpg", "d.jpg", "c.jpg", "b.jpg", "a.jpg"])
    assert g.metadata["build"]["sequences"] == 1


def test_images_split_on_time_gap_and_jump(tmp_path):
    for k in range(3):
        write_geotagged(tmp_path / f"a{k}.jpg", direct(ORIGIN, 0, 10.0 * k), T0 + timedelta(seconds=k))
    for k in range(3):  # resumes where a stopped, 10 minutes later: a new sequence, joined to a by a link
        write_geotagged(tmp_path / f"b{k}.jpg", direct(ORIGIN, 0, 20.0 + 10.0 * k),
                        T0 + timedelta(minutes=10, seconds=k))
    for k in range(3):  # one second later but 300 m away: a new sequence
        write_geotagged(tmp_path / f"c{k}.jpg", direct(ORIGIN, 180, 500 + 10.0 * k),
                        T0 + timedelta(minutes=10, seconds=3 + k))
    g = build_from_images(tmp_path)
    assert g.metadata["build"]["sequences"] == 3 and g.metadata["build"]["junction_links"] == 1
    chains = sorted(sorted(g.node_ids[i] for i in (e.u, *e.secondary, e.v)) for e in g.edges)
    assert chains == [["a0.jpg", "a1.jpg", "a2.jpg", "b0.jpg", "b1.jpg", "b2.jpg"], ["c0.jpg", "c1.jpg", "c2.jpg"]]


def _at(x: float, y: float) -> tuple[float, float]:
    """The point x m east and y m north of ORIGIN (geodesic from ORIGIN by azimuth and distance)."""
    return direct(ORIGIN, float(np.degrees(np.arctan2(x, y))), float(np.hypot(x, y)))


def _drive(folder: Path, prefix: str, xy: list[tuple[float, float]], start: datetime) -> None:
    for k, (x, y) in enumerate(xy):
        write_geotagged(folder / f"{prefix}{k:03d}.jpg", _at(x, y), start + timedelta(seconds=2 * k))


def test_images_one_link_per_contact(tmp_path):
    # A: north along x = 0. B (later, the other way) 3 m beside A for 100 m: one contact, linked once, no ladder.
    _drive(tmp_path / "par", "a", [(0.0, 10.0 * k) for k in range(11)], T0)
    _drive(tmp_path / "par", "b", [(3.0, 105.0 - 10.0 * k) for k in range(11)], T0 + timedelta(hours=1))
    assert build_from_images(tmp_path / "par").metadata["build"]["junction_links"] == 1
    # C: east along y = 0, north at x = 104, west along y = 200: it crosses A twice, so two junction links.
    leg1 = [(-96.0 + 10.0 * k, 0.0) for k in range(21)]
    leg2 = [(104.0, 10.0 * k) for k in range(1, 20)]
    leg3 = [(104.0 - 10.0 * k, 200.0) for k in range(21)]
    _drive(tmp_path / "cross", "a", [(0.0, -50.0 + 10.0 * k) for k in range(31)], T0)
    _drive(tmp_path / "cross", "c", leg1 + leg2 + leg3, T0 + timedelta(hours=1))
    g = build_from_images(tmp_path / "cross")
    assert g.metadata["build"]["junction_links"] == 2 and g.stats()["n_junctions"] == 4
    # Dense capture (1 m apart): many image pairs within the radius at one crossing, still a single link.
    _drive(tmp_path / "dense", "a", [(0.0, -20.0 + k) for k in range(41)], T0)
    _drive(tmp_path / "dense", "b", [(-20.4 + k, 0.0) for k in range(41)], T0 + timedelta(hours=1))
    assert build_from_images(tmp_path / "dense").metadata["build"]["junction_links"] == 1


# ---------------------------------------------------------------------------------------------- images: bad inputs
def test_images_missing_gps_is_skipped_and_listed_or_an_error(tmp_path):
    for k in range(3):
        write_geotagged(tmp_path / f"ok{k}.jpg", direct(ORIGIN, 0, 10.0 * k), T0 + timedelta(seconds=k))
    write_geotagged(tmp_path / "sub" / "nogps.jpg", None, T0 + timedelta(seconds=5))
    g = build_from_images(tmp_path)
    assert g.num_nodes == 3 and g.metadata["build"]["images_skipped_no_gps"] == 1
    assert [(s["path"], s["reason"]) for s in g.metadata["skipped_images"]] == [("sub/nogps.jpg", "no_gps")]
    with pytest.raises(GraphFormatError, match="no GPS position") as info:
        build_from_images(tmp_path, on_bad_image="error")
    assert "nogps.jpg" in str(info.value) and "on_bad_image" in str(info.value)
    assert "--strict" in info.value.cli_message() and "on_bad_image" not in info.value.cli_message()
    with pytest.raises(GraphFormatError, match="nogps.jpg"):
        build_from_images(tmp_path, on_missing_gps="error")


def test_images_folder_with_no_gps_at_all(tmp_path):
    write_geotagged(tmp_path / "x.jpg", None, T0)
    with pytest.raises(GraphFormatError, match="none of the 1 images is usable .1 no gps.") as info:
        build_from_images(tmp_path)
    assert "positions=FILE" in str(info.value) and "--positions FILE" in info.value.cli_message()


def test_images_corrupt_jpeg_is_skipped_or_an_error_naming_it(tmp_path):
    write_geotagged(tmp_path / "ok.jpg", ORIGIN, T0)
    (tmp_path / "garbage.jpg").write_bytes(b"\xff\xd8\xff\xe0 definitely not a jpeg" * 10)
    g = build_from_images(tmp_path)
    assert g.node_ids == ["ok.jpg"] and g.metadata["skipped_images"][0]["path"] == "garbage.jpg"
    assert g.metadata["skipped_images"][0]["reason"] == "unreadable"
    with pytest.raises(ImageError, match="garbage.jpg"):
        build_from_images(tmp_path, on_bad_image="error")


def test_images_truncated_jpeg_is_an_error_naming_it(tmp_path):
    rng = np.random.default_rng(0)
    full = tmp_path / "full.jpg"
    write_geotagged(full, ORIGIN, T0, size=(256, 256))
    Image.fromarray(rng.integers(0, 255, (256, 256, 3), dtype=np.uint8)).save(
        full, exif=Image.open(full).getexif(), quality=95)
    data = full.read_bytes()
    full.unlink()
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(ImageError, match="cut.jpg"):
        build_from_images(tmp_path, on_bad_image="error")
    with pytest.raises(GraphFormatError, match="none of the 1 images is usable .1 unreadable.*cut.jpg"):
        build_from_images(tmp_path)


def test_images_missing_or_empty_folder(tmp_path):
    with pytest.raises(GraphFormatError, match="not found"):
        build_from_images(tmp_path / "nope")
    (tmp_path / "notes.txt").write_text("no images here")
    with pytest.raises(GraphFormatError, match="no image files"):
        build_from_images(tmp_path)
