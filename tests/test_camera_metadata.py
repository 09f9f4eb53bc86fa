"""The image-folder builder reads each reference photo's camera (pitch, roll, height, intrinsics) from every source
that has it and puts it in the graph's ``cameras`` column.

Ground truth is independent of the code under test: JPEGs are written with Pillow carrying known EXIF and XMP, CSVs
carry known values, and the COLMAP model is written by hand from rotations made with ``camera_rotation`` (its
quaternions by SciPy); expected fields of view, focal lengths and heights are computed here by the textbook formulas
(e.g. hfov = 2 atan(18 / f35) for a landscape image, 36 mm across).
"""
from __future__ import annotations

import json
import math
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest
from geographiclib.geodesic import Geodesic
from PIL import Image, TiffImagePlugin
from scipy.spatial.transform import Rotation

from peng_geo.errors import GraphFormatError, UsageError
from peng_geo.graph import NodeCamera, build_from_images
from peng_geo.graph.capture import Capture, merge, read_positions
from peng_geo.graph.colmap_model import read_colmap_text
from peng_geo.graph.io import load_graph, save_graph
from peng_geo.imagery import camera_rotation, yaw_pitch_roll_deg
from test_cli_graph import run_cli
from test_graph_builders import ORIGIN, _dms, _rational, direct
from test_image_metadata import DJI, GPANO, PIX4D, T0, xmp_packet

W, H = 64, 48   # the test images' size, pixels (landscape)


def write_photo(path: Path, *, size: tuple[int, int] = (W, H), latlon: tuple[float, float] | None = None,
                seconds: float | None = None, exif_ifd: dict | None = None, gps: dict | None = None,
                xmp: str | None = None) -> Path:
    """A JPEG of ``size`` with a GPS position, a DateTimeOriginal ``seconds`` after T0, extra Exif-IFD and GPS-IFD
    tags, and an XMP packet, as asked."""
    path.parent.mkdir(parents=True, exist_ok=True)
    exif = Image.Exif()
    if latlon is not None or gps:
        g = exif.get_ifd(0x8825)
        if latlon is not None:
            g[1], g[2] = ("N" if latlon[0] >= 0 else "S"), _dms(latlon[0])
            g[3], g[4] = ("E" if latlon[1] >= 0 else "W"), _dms(latlon[1])
        g.update(gps or {})
    ifd = exif.get_ifd(0x8769)
    if seconds is not None:
        ifd[0x9003] = (T0 + timedelta(seconds=seconds)).strftime("%Y:%m:%d %H:%M:%S")
    ifd.update(exif_ifd or {})
    extra = {"xmp": xmp.encode("utf-8")} if xmp is not None else {}
    Image.new("RGB", size, (90, 100, 110)).save(path, exif=exif, quality=90, **extra)
    return path


def camera_of(g, node_id: str) -> NodeCamera | None:
    return g.cameras[g.node_ids.index(node_id)]


def hfov_35mm(f35: float, width: int, height: int) -> float:
    """The 36 mm of a 35 mm frame across the image's long side: a portrait image spans 36 * w / h mm across."""
    across = 36.0 if width >= height else 36.0 * width / height
    return math.degrees(2 * math.atan(across / 2 / f35))


# ---------------------------------------------------------------------------------------------- the rotation inverse
def test_yaw_pitch_roll_round_trips_through_camera_rotation():
    rng = np.random.default_rng(0)
    for yaw, pitch, roll in zip(rng.uniform(0, 360, 200), rng.uniform(-89, 89, 200), rng.uniform(-179, 179, 200)):
        R = camera_rotation(yaw, pitch, roll)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        got = yaw_pitch_roll_deg(R)
        assert got[0] == pytest.approx(yaw, abs=1e-9) and got[1] == pytest.approx(pitch, abs=1e-9)
        assert got[2] == pytest.approx(roll, abs=1e-9)
        np.testing.assert_allclose(camera_rotation(*got), R, atol=1e-12)


def test_positive_roll_puts_the_cameras_right_side_down():
    right_axis_in_world = camera_rotation(0.0, 0.0, 10.0)[0]      # row 0: the camera's x (right) in world ENU
    assert right_axis_in_world[2] == pytest.approx(-math.sin(math.radians(10.0)))


# ---------------------------------------------------------------------------------------------- EXIF
def test_exif_focal_length_in_35mm_gives_the_horizontal_fov(tmp_path):
    write_photo(tmp_path / "land.jpg", latlon=ORIGIN, seconds=0, exif_ifd={0xA405: 28})
    write_photo(tmp_path / "port.jpg", size=(H, W), latlon=direct(ORIGIN, 0, 10), seconds=1, exif_ifd={0xA405: 28})
    g = build_from_images(tmp_path)
    land, port = camera_of(g, "land.jpg"), camera_of(g, "port.jpg")
    assert land.hfov_deg == pytest.approx(math.degrees(2 * math.atan(18 / 28)), abs=1e-9)
    assert port.hfov_deg == pytest.approx(math.degrees(2 * math.atan(18 * (H / W) / 28)), abs=1e-9)
    assert port.hfov_deg == pytest.approx(hfov_35mm(28, H, W))
    assert land.fx is None and land.sources == {"intrinsics": "exif"}
    assert g.metadata["build"]["intrinsics_from_exif"] == 2


@pytest.mark.parametrize("unit, xres, yres, exif_size, fx, fy", [
    (4, _rational(12, 1), _rational(13, 1), None, 5.0 * 12, 5.0 * 13),               # pixels per mm
    (3, _rational(120, 1), None, None, 5.0 * 120 / 10, 5.0 * 120 / 10),              # per cm; Y defaults to X
    (None, _rational(254, 1), None, None, 5.0 * 254 / 25.4, 5.0 * 254 / 25.4),       # absent unit: inches
    (5, TiffImagePlugin.IFDRational(12, 1000), None, None, 5.0 * 12, 5.0 * 12),     # per micrometre
    (4, _rational(12, 1), _rational(13, 1), (2 * W, 2 * H), 5.0 * 12 / 2, 5.0 * 13 / 2),   # resized to half
])
def test_exif_focal_length_and_focal_plane_resolution_give_pixel_focal_lengths(tmp_path, unit, xres, yres,
                                                                               exif_size, fx, fy):
    tags = {0x920A: _rational(5.0, 10), 0xA20E: xres}
    if yres is not None:
        tags[0xA20F] = yres
    if unit is not None:
        tags[0xA210] = unit
    if exif_size is not None:
        tags[0xA002], tags[0xA003] = exif_size
    write_photo(tmp_path / "a.jpg", latlon=ORIGIN, seconds=0, exif_ifd=tags)
    cam = camera_of(build_from_images(tmp_path), "a.jpg")
    assert cam.fx == pytest.approx(fx, rel=1e-9) and cam.fy == pytest.approx(fy, rel=1e-9)
    assert (cam.cx, cam.cy, cam.width, cam.height) == ((W - 1) / 2, (H - 1) / 2, W, H)   # OpenCV image centre
    assert cam.hfov_deg is None and cam.sources == {"intrinsics": "exif"}


def test_exif_35mm_wins_over_focal_plane_and_unknown_focal_tags_give_nothing(tmp_path):
    write_photo(tmp_path / "both.jpg", latlon=ORIGIN, seconds=0,
                exif_ifd={0xA405: 35, 0x920A: _rational(5.0), 0xA20E: _rational(12), 0xA210: 4})
    write_photo(tmp_path / "zero.jpg", latlon=direct(ORIGIN, 0, 10), seconds=1,
                exif_ifd={0xA405: 0, 0x920A: TiffImagePlugin.IFDRational(0, 1)})   # "unknown", as cameras write
    g = build_from_images(tmp_path)
    assert camera_of(g, "both.jpg").hfov_deg == pytest.approx(math.degrees(2 * math.atan(18 / 35)))
    assert camera_of(g, "zero.jpg") is None


@pytest.mark.parametrize("ref, expected", [(None, 123.4), (0, 123.4), (1, -123.4), (b"\x01", -123.4)])
def test_exif_gps_altitude_and_its_below_sea_level_ref(tmp_path, ref, expected):
    gps = {6: TiffImagePlugin.IFDRational(1234, 10)}
    if ref is not None:
        gps[5] = ref
    write_photo(tmp_path / "a.jpg", latlon=ORIGIN, seconds=0, gps=gps)
    g = build_from_images(tmp_path)
    assert g.metadata["build"]["altitude_from_exif"] == 1
    # One image: the ground is its own altitude less the assumed 1.6 m, so its height is 1.6 m.
    assert g.metadata["altitude_ground_m"] == pytest.approx(expected - 1.6)
    assert camera_of(g, "a.jpg").height_m == pytest.approx(1.6)


def test_altitudes_become_heights_above_the_median_ground_and_say_so(tmp_path):
    altitudes = [100.0, 101.0, 102.5, 140.0]     # the last one a GPS altitude glitch: the median ignores it
    for k, alt in enumerate(altitudes):
        write_photo(tmp_path / f"{k}.jpg", latlon=direct(ORIGIN, 0, 10 * k), seconds=k,
                    gps={6: _rational(alt, 10), 5: 0})
    g = build_from_images(tmp_path)
    ground = float(np.median(altitudes)) - 1.6
    assert g.metadata["altitude_ground_m"] == pytest.approx(ground)
    for k, alt in enumerate(altitudes):
        cam = camera_of(g, f"{k}.jpg")
        assert cam.height_m == pytest.approx(alt - ground) and cam.sources == {"height_m": "altitude:exif"}
    assert "median altitude - 1.6 m" in g.metadata["assumed"]["height_m"]
    assert "4 images" in g.metadata["assumed"]["height_m"]
    assert g.metadata["build"]["heights_from_altitude"] == 4

    g2 = build_from_images(tmp_path, camera_height_m=2.5)        # a camera height the build is told
    assert g2.metadata["altitude_ground_m"] == pytest.approx(float(np.median(altitudes)) - 2.5)
    assert g2.metadata["camera_height_m"] == 2.5 and "given camera height" in g2.metadata["assumed"]["height_m"]


def test_yaw_from_the_travel_direction_is_recorded_as_assumed(tmp_path):
    for k in range(3):
        write_photo(tmp_path / f"{k}.jpg", latlon=direct(ORIGIN, 90, 10 * k), seconds=k)
    g = build_from_images(tmp_path)
    assert "3 of 3 images have their yaw from the direction of travel" in g.metadata["assumed"]["yaw_deg"]
    assert "direction of travel" in g.metadata["assumed"]["yaw_deg"]
    np.testing.assert_allclose(g.yaw_deg, 90.0, atol=1e-3)
    assert g.cameras == [None, None, None]
    with_heading = tmp_path / "h"
    for k in range(2):
        write_photo(with_heading / f"{k}.jpg", latlon=direct(ORIGIN, 90, 10 * k), seconds=k,
                    gps={16: "T", 17: _rational(91.0, 100)})
    assert "assumed" not in build_from_images(with_heading).metadata


# ---------------------------------------------------------------------------------------------- XMP
def test_xmp_gpano_dji_and_pix4d_pitch_roll_and_heights(tmp_path):
    write_photo(tmp_path / "gpano.jpg", latlon=ORIGIN, seconds=0,
                xmp=xmp_packet('GPano:PosePitchDegrees="5.5" GPano:PoseRollDegrees="-2.25"', GPano=GPANO))
    write_photo(tmp_path / "dji.jpg", latlon=direct(ORIGIN, 0, 10), seconds=1,
                xmp=xmp_packet('drone-dji:GimbalPitchDegree="-30.5" drone-dji:GimbalRollDegree="+1.5" '
                               'drone-dji:RelativeAltitude="+45.20" drone-dji:AbsoluteAltitude="+120.70"',
                               drone_dji=DJI))
    write_photo(tmp_path / "pix4d.jpg", latlon=direct(ORIGIN, 0, 20), seconds=2,
                xmp=xmp_packet('Camera:Pitch="80" Camera:Roll="3"', Camera=PIX4D))
    g = build_from_images(tmp_path)
    gp, dj, px = camera_of(g, "gpano.jpg"), camera_of(g, "dji.jpg"), camera_of(g, "pix4d.jpg")
    assert (gp.pitch_deg, gp.roll_deg, gp.height_m) == (5.5, -2.25, None)
    assert (dj.pitch_deg, dj.roll_deg, dj.height_m) == (-30.5, 1.5, 45.2)      # DJI's pitch sign is ours
    assert dj.sources == {"pitch_deg": "xmp", "roll_deg": "xmp", "height_m": "xmp"}
    assert (px.pitch_deg, px.roll_deg) == (80.0 - 90.0, None)   # Pix4D: 90 looks forward; its roll is not read
    assert "altitude_ground_m" not in g.metadata      # the one altitude (DJI) comes with a height: nothing assumed


def test_xmp_pitch_out_of_range_is_a_bad_image_naming_the_property(tmp_path):
    write_photo(tmp_path / "ok.jpg", latlon=ORIGIN, seconds=0)
    write_photo(tmp_path / "bad.jpg", latlon=ORIGIN, seconds=1,
                xmp=xmp_packet('drone-dji:GimbalPitchDegree="-120"', drone_dji=DJI))
    [skip] = build_from_images(tmp_path).metadata["skipped_images"]
    assert skip["path"] == "bad.jpg" and skip["reason"] == "bad_metadata"
    assert "drone-dji:GimbalPitchDegree -120 is outside [-90, 90]" in skip["detail"]


# ---------------------------------------------------------------------------------------------- sidecar columns
def _csv_drive(folder: Path, n: int = 4) -> list[tuple[float, float]]:
    positions = [direct(ORIGIN, 0, 10 * k) for k in range(n)]
    for k in range(n):
        write_photo(folder / f"f{k}.jpg", seconds=k)
    return positions


def test_positions_csv_with_every_camera_column(tmp_path):
    ll = _csv_drive(tmp_path / "imgs")
    rows = ["File,Lat,Lon,Heading,Pitch_Deg,Roll,Attitude_Sigma,Height_M,Alt,fx,fy,cx,cy,k1,k2,HFOV,Focal_35mm",
            f"f0.jpg,{ll[0][0]:.9f},{ll[0][1]:.9f},12,-4.5,1.25,0.8,2.2,,50.5,51.5,30.25,22.75,-0.12,0.03,,",
            f"f1.jpg,{ll[1][0]:.9f},{ll[1][1]:.9f},13,,,,,,,,,,0.01,,70,24",      # fov wins over focal_35mm
            f"f2.jpg,{ll[2][0]:.9f},{ll[2][1]:.9f},14,,,,,50.0,,,,,,,,24",
            f"f3.jpg,{ll[3][0]:.9f},{ll[3][1]:.9f},15,,,,,50.4,,,,,,,,"]
    (tmp_path / "pos.csv").write_text("\n".join(rows) + "\n")
    g = build_from_images(tmp_path / "imgs", positions=tmp_path / "pos.csv")
    c0, c1, c2, c3 = (camera_of(g, f"f{k}.jpg") for k in range(4))
    assert c0 == NodeCamera(pitch_deg=-4.5, roll_deg=1.25, attitude_sigma_deg=0.8, height_m=2.2, fx=50.5, fy=51.5,
                            cx=30.25, cy=22.75, width=W, height=H, k1=-0.12, k2=0.03)
    assert c0.sources == {"pitch_deg": "positions", "roll_deg": "positions", "attitude_sigma_deg": "positions",
                          "height_m": "positions", "intrinsics": "positions"}
    assert c1 == NodeCamera(hfov_deg=70.0, k1=0.01)
    assert c2.hfov_deg == pytest.approx(math.degrees(2 * math.atan(18 / 24)), abs=1e-9)
    ground = (50.0 + 50.4) / 2 - 1.6              # the median of the two altitudes without a height
    assert c2.height_m == pytest.approx(50.0 - ground) and c3.height_m == pytest.approx(50.4 - ground)
    assert c3.sources == {"height_m": "altitude:positions"}
    assert g.yaw_deg[g.node_ids.index("f0.jpg")] == pytest.approx(12.0)        # heading stays the node yaw
    assert g.metadata["build"]["intrinsics_from_positions"] == 3


def test_geojson_third_coordinate_is_the_altitude(tmp_path):
    feats = [{"type": "Feature", "geometry": {"type": "Point", "coordinates": [ORIGIN[1], ORIGIN[0], 37.5]},
              "properties": {"file": "a.jpg", "pitch": 3}},
             {"type": "Feature", "geometry": {"type": "Point", "coordinates": [ORIGIN[1], ORIGIN[0], 37.5]},
              "properties": {"file": "b.jpg", "altitude_m": 12.0}}]
    (tmp_path / "pos.geojson").write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    rows = read_positions(tmp_path / "pos.geojson")
    assert rows["a.jpg"].altitude_m == 37.5 and rows["a.jpg"].camera.pitch_deg == 3.0
    assert rows["b.jpg"].altitude_m == 12.0            # a property wins over the coordinate


@pytest.mark.parametrize("header, values, message", [
    ("pitch", "nan", r"line 2: x.jpg: column 'pitch': 'nan' is not a finite number"),
    ("pitch_deg", "95", r"column 'pitch_deg': 95 is not in \[-90, 90\]"),
    ("attitude_sigma", "0", r"column 'attitude_sigma': 0 is not in \(0, 90\] degrees"),
    ("roll", "abc", r"column 'roll': 'abc' is not a number"),
    ("fov", "0", r"column 'fov': 0 is not in \[1, 180\)"),
    ("hfov_deg", "180", r"column 'hfov_deg': 180 is not in \[1, 180\)"),
    ("fx,fy,cx", "50,50,32", r"need all of fx, fy, cx, cy; column\(s\) cy missing"),
    ("fx", "50", r"column\(s\) fy, cx, cy missing"),
    ("fx,fy,cx,cy", "-5,50,32,24", r"column 'fx': -5 is not a positive number of pixels"),
    ("k1", "0.1", r"columns k1, k2 need intrinsics"),
    ("focal_35mm", "-24", r"column 'focal_35mm': -24 is not a positive"),
    ("height_m", "inf", r"column 'height_m': 'inf' is not a finite number"),
    ("altitude", "1e6", r"column 'altitude': 1e\+06 is not metres"),
    ("width,height", "64,48", r"'width' and 'height' look like an image size"),
])
def test_bad_camera_columns_name_the_file_row_and_column(tmp_path, header, values, message):
    path = tmp_path / "pos.csv"
    path.write_text(f"file,lat,lon,{header}\nx.jpg,52.5,13.4,{values}\n")
    with pytest.raises(GraphFormatError, match=message) as info:
        read_positions(path)
    assert "pos.csv" in str(info.value)


def test_a_principal_point_outside_the_image_is_caught_once_its_size_is_known(tmp_path):
    write_photo(tmp_path / "imgs" / "a.jpg", seconds=0)
    (tmp_path / "pos.csv").write_text("file,lat,lon,fx,fy,cx,cy\na.jpg,52.5,13.4,50,50,500,24\n")
    with pytest.raises(GraphFormatError, match=r"pos.csv: line 2: a.jpg: cx=500 lies outside the image"):
        build_from_images(tmp_path / "imgs", positions=tmp_path / "pos.csv", on_bad_image="error")


# ---------------------------------------------------------------------------------------------- priority
def test_camera_fields_merge_by_source_priority():
    caps = {"xmp": Capture(camera=NodeCamera(pitch_deg=7.0, roll_deg=2.0, hfov_deg=90.0,
                                             sources={"pitch_deg": "xmp", "roll_deg": "xmp", "intrinsics": "xmp"})),
            "exif": Capture(camera=NodeCamera(hfov_deg=60.0, sources={"intrinsics": "exif"}), altitude_m=80.0),
            "positions": Capture(camera=NodeCamera(pitch_deg=3.0, sources={"pitch_deg": "positions"}),
                                 altitude_m=90.0)}
    merged = merge(caps)
    cam = merged.capture.camera
    assert (cam.pitch_deg, cam.roll_deg, cam.hfov_deg) == (3.0, 2.0, 60.0)
    assert cam.sources == {"pitch_deg": "positions", "roll_deg": "xmp", "intrinsics": "exif"}
    assert merged.capture.altitude_m == 90.0 and merged.sources["altitude"] == "positions"
    assert merged.sources["pitch_deg"] == "positions" and merged.sources["intrinsics"] == "exif"


def test_sidecar_pitch_beats_xmp_and_exif_intrinsics_fill_in(tmp_path):
    write_photo(tmp_path / "imgs" / "a.jpg", seconds=0, exif_ifd={0xA405: 35},
                xmp=xmp_packet('GPano:PosePitchDegrees="7" GPano:PoseRollDegrees="2"', GPano=GPANO))
    (tmp_path / "pos.csv").write_text("file,lat,lon,pitch\na.jpg,52.5,13.4,3\n")
    cam = camera_of(build_from_images(tmp_path / "imgs", positions=tmp_path / "pos.csv"), "a.jpg")
    assert (cam.pitch_deg, cam.roll_deg) == (3.0, 2.0)
    assert cam.hfov_deg == pytest.approx(math.degrees(2 * math.atan(18 / 35)))
    assert cam.sources == {"pitch_deg": "positions", "roll_deg": "xmp", "intrinsics": "exif"}


# ---------------------------------------------------------------------------------------------- COLMAP
COLMAP_ORIGIN = (52.5, 13.4, 40.0)
#: name: (yaw, pitch, roll degrees, centre east/north/up metres, camera id)
COLMAP_POSES = {"c0.jpg": (80.0, -5.0, 2.0, (0.0, 0.0, 1.5), 1),
                "c1.jpg": (81.5, -2.0, 1.0, (10.0, 2.0, 1.6), 2),
                "sub/c2.jpg": (83.0, 1.0, -0.5, (20.0, 4.0, 1.7), 3)}
COLMAP_CAMERAS = {1: ("PINHOLE", [50.0, 52.0, 32.5, 24.5]),
                  2: ("OPENCV", [55.0, 56.0, 31.0, 23.0, -0.1, 0.02, 0.001, 0.0]),
                  3: ("SIMPLE_RADIAL", [60.0, 32.0, 24.0, 0.05])}


def write_colmap_model(folder: Path, extra_names: tuple[str, ...] = ()) -> Path:
    """cameras.txt and images.txt of COLMAP_POSES, quaternions by SciPy (scalar last there, first in COLMAP)."""
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    lines += [f"{cid} {model} {W} {H} " + " ".join(repr(p) for p in params)
              for cid, (model, params) in COLMAP_CAMERAS.items()]
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n")
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME"]
    poses = dict(COLMAP_POSES, **{n: (0.0, 0.0, 0.0, (500.0, 0.0, 1.0), 1) for n in extra_names})
    for k, (name, (yaw, pitch, roll, centre, cid)) in enumerate(poses.items(), start=1):
        R = camera_rotation(yaw, pitch, roll)
        t = -R @ np.array(centre)
        qx, qy, qz, qw = Rotation.from_matrix(R).as_quat()
        values = " ".join(f"{v:.17g}" for v in (qw, qx, qy, qz, *t))
        lines.append(f"{k} {values} {cid} {name}")
        lines.append("" if k % 2 else "10.5 20.5 -1 11.0 21.0 7")      # 2D points: empty, or two of them
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    return folder


def _colmap_folder(tmp_path: Path) -> Path:
    for k, name in enumerate(COLMAP_POSES):
        write_photo(tmp_path / "imgs" / name, seconds=k)      # no GPS: the model places them
    return tmp_path / "imgs"


def test_read_colmap_text_gives_rotation_centre_and_opencv_intrinsics(tmp_path):
    model = read_colmap_text(write_colmap_model(tmp_path / "model"))
    assert sorted(model) == sorted(COLMAP_POSES)
    for name, (yaw, pitch, roll, centre, cid) in COLMAP_POSES.items():
        np.testing.assert_allclose(model[name].R_world_to_cam, camera_rotation(yaw, pitch, roll), atol=1e-12)
        np.testing.assert_allclose(model[name].center, centre, atol=1e-9)
    pinhole, opencv, radial = (model[n].camera for n in COLMAP_POSES)
    assert (pinhole.fx, pinhole.fy, pinhole.cx, pinhole.cy) == (50.0, 52.0, 32.5 - 0.5, 24.5 - 0.5)
    assert (opencv.k1, opencv.k2, model["c1.jpg"].tangential) == (-0.1, 0.02, (0.001, 0.0))
    assert (radial.fx, radial.fy, radial.cx, radial.cy, radial.k1) == (60.0, 60.0, 31.5, 23.5, 0.05)
    assert (pinhole.width, pinhole.height) == (W, H)


def test_colmap_model_places_and_orients_the_images(tmp_path):
    folder = _colmap_folder(tmp_path)
    model = write_colmap_model(tmp_path / "model", extra_names=("elsewhere.jpg",))
    g = build_from_images(folder, colmap=model, colmap_origin=COLMAP_ORIGIN)
    assert g.metadata["build"]["colmap_matched"] == 3 and g.metadata["build"]["colmap_unmatched"] == 1
    for name, (yaw, pitch, roll, (x, y, z), cid) in COLMAP_POSES.items():
        i = g.node_ids.index(name)
        inv = Geodesic.WGS84.Inverse(COLMAP_ORIGIN[0], COLMAP_ORIGIN[1], g.lat[i], g.lon[i])
        assert inv["s12"] == pytest.approx(math.hypot(x, y), abs=0.01)
        if (x, y) != (0.0, 0.0):
            assert inv["azi1"] % 360 == pytest.approx(math.degrees(math.atan2(x, y)), abs=1e-4)
        cam = g.cameras[i]
        assert g.yaw_deg[i] == pytest.approx(yaw, abs=1e-6)
        assert cam.pitch_deg == pytest.approx(pitch, abs=1e-6) and cam.roll_deg == pytest.approx(roll, abs=1e-6)
        assert cam.height_m == pytest.approx(z, abs=1e-6)
        model_name, params = COLMAP_CAMERAS[cid]
        colmap_cx = params[1] if model_name == "SIMPLE_RADIAL" else params[2]
        assert cam.cx == pytest.approx(colmap_cx - 0.5, abs=1e-12)
        assert cam.sources == {"pitch_deg": "colmap", "roll_deg": "colmap", "height_m": "colmap",
                               "intrinsics": "colmap"}
    assert g.metadata["build"]["heading_from_colmap"] == 3 and g.metadata["build"]["position_from_colmap"] == 3
    assert "p1, p2" in g.metadata["assumed"]["distortion"]


def test_sidecar_beats_colmap(tmp_path):
    folder = _colmap_folder(tmp_path)
    model = write_colmap_model(tmp_path / "model")
    (tmp_path / "pos.csv").write_text(f"file,lat,lon,pitch\nc0.jpg,{ORIGIN[0]},{ORIGIN[1]},-20\n")
    g = build_from_images(folder, colmap=model, colmap_origin=COLMAP_ORIGIN, positions=tmp_path / "pos.csv")
    cam = camera_of(g, "c0.jpg")
    assert cam.pitch_deg == -20.0 and cam.roll_deg == pytest.approx(2.0) and cam.sources["pitch_deg"] == "positions"


@pytest.mark.parametrize("cameras, images, message", [
    ("1 FULL_OPENCV 64 48 1 2 3 4 5 6 7 8 9 10 11 12\n", None, "camera model 'FULL_OPENCV' is not read"),
    ("1 PINHOLE 64 48 50 50 32\n", None, "a PINHOLE camera has 4 parameters"),
    ("1 PINHOLE 64 48 50 nan 32 24\n", None, "not all finite"),
    ("1 PINHOLE 64 48 50 50 32 24\n", "1 1 0 0 0 0 0 0 2 a.jpg\n\n", "camera id 2 is not in cameras.txt"),
    ("1 PINHOLE 64 48 50 50 32 24\n", "1 0 0 0 0 0 0 0 1 a.jpg\n\n", "quaternion QW QX QY QZ is zero"),
    ("1 PINHOLE 64 48 50 50 32 24\n", "1 1 0 0 0 0 0 0 1 a.jpg\n\n2 1 0 0 0 0 0 0 1 a.jpg\n\n", "listed twice"),
])
def test_bad_colmap_models_name_file_and_line(tmp_path, cameras, images, message):
    (tmp_path / "cameras.txt").write_text(cameras)
    (tmp_path / "images.txt").write_text(images or "1 1 0 0 0 0 0 0 1 a.jpg\n\n")
    with pytest.raises(GraphFormatError, match=message) as info:
        read_colmap_text(tmp_path)
    assert ".txt: line" in str(info.value)


def test_colmap_needs_an_origin_and_a_model(tmp_path):
    folder = _colmap_folder(tmp_path)
    with pytest.raises(UsageError, match="colmap_origin"):
        build_from_images(folder, colmap=write_colmap_model(tmp_path / "model"))
    with pytest.raises(UsageError, match="needs a COLMAP model"):
        build_from_images(folder, colmap_origin=COLMAP_ORIGIN)
    with pytest.raises(GraphFormatError, match="no cameras.txt"):
        build_from_images(folder, colmap=tmp_path, colmap_origin=COLMAP_ORIGIN)


# ---------------------------------------------------------------------------------------------- save, load, CLI
def test_cameras_survive_save_and_load(tmp_path):
    ll = _csv_drive(tmp_path / "imgs", 3)
    rows = ["file,lat,lon,pitch,roll,height_m,fx,fy,cx,cy,k1,k2,fov",
            f"f0.jpg,{ll[0][0]:.9f},{ll[0][1]:.9f},-4.5,1.25,2.2,50.5,51.5,30.25,22.75,-0.12,0.03,",
            f"f1.jpg,{ll[1][0]:.9f},{ll[1][1]:.9f},2,,,,,,,,,65"]
    (tmp_path / "pos.csv").write_text("\n".join(rows) + "\n")
    write_photo(tmp_path / "imgs" / "f2.jpg", seconds=2, latlon=ll[2], gps={6: _rational(44.0, 10)})
    g = build_from_images(tmp_path / "imgs", positions=tmp_path / "pos.csv")
    save_graph(g, tmp_path / "g.json")
    back = load_graph(tmp_path / "g.json")
    assert back.node_ids == g.node_ids and back.cameras == g.cameras
    assert [c.sources if c else None for c in back.cameras] == [c.sources if c else None for c in g.cameras]
    f0 = camera_of(back, "f0.jpg")
    assert (f0.fx, f0.fy, f0.cx, f0.cy, f0.width, f0.height, f0.k1, f0.k2) == (50.5, 51.5, 30.25, 22.75, W, H,
                                                                               -0.12, 0.03)
    assert back.metadata["assumed"] == g.metadata["assumed"]
    assert back.metadata["altitude_ground_m"] == pytest.approx(44.0 - 1.6)


def test_cli_graph_build_with_colmap_prints_each_assumption_once(tmp_path):
    folder = _colmap_folder(tmp_path)
    model = write_colmap_model(tmp_path / "model")
    out = tmp_path / "g.json"
    built = run_cli("graph", "build", "--from", "images", folder, "--colmap", model, "--colmap-origin",
                    *COLMAP_ORIGIN, "--out", out)
    assert built.stderr.count("peng-geo: warning: distortion: the tangential distortion") == 1
    g = load_graph(out)
    assert sum(c is not None and c.pitch_deg is not None for c in g.cameras) == 3
    report = json.loads((tmp_path / "g.report.json").read_text())
    assert "distortion" in report["assumed"]
    alone = run_cli("graph", "build", "--from", "images", folder, "--colmap", model, "--out", out, check=False)
    assert alone.returncode == 2 and "--colmap needs --colmap-origin" in alone.stderr
    wrong_kind = run_cli("graph", "build", "--from", "panos", folder, "--camera-height", "2", "--out", out,
                         check=False)
    assert wrong_kind.returncode == 2 and "--camera-height applies to --from images only" in wrong_kind.stderr
