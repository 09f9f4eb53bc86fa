"""Panorama crops against closed-form pinhole geometry, and image loading/validation."""
import math

import cv2
import numpy as np
import pytest

from peng_geo.errors import ImageError
from peng_geo.imagery import camera_rotation, load_image, perspective_crop, save_image

PANO_W, PANO_H = 4096, 2048


def pano_with_blob(pano_yaw, bearing, elevation, sigma_px=2.5):
    """A black equirectangular panorama with one Gaussian blob at (bearing, elevation), painted from the
    StreetLearn definition: column centre u faces pano_yaw + ((u + 0.5)/W - 0.5) * 360."""
    u0 = (((bearing - pano_yaw + 180.0) % 360.0 - 180.0) / 360.0 + 0.5) * PANO_W - 0.5
    v0 = (90.0 - elevation) / 180.0 * PANO_H - 0.5
    u, v = np.meshgrid(np.arange(PANO_W), np.arange(PANO_H))
    du = (u - u0 + PANO_W / 2) % PANO_W - PANO_W / 2       # wrap around the seam
    blob = np.exp(-(du**2 + (v - v0) ** 2) / (2 * sigma_px**2))
    return np.repeat((blob * 255).astype(np.uint8)[:, :, None], 3, axis=2)


def centroid(img):
    w = img[:, :, 0].astype(float)
    w[w < 20] = 0
    v, u = np.mgrid[: w.shape[0], : w.shape[1]]
    return np.array([(w * u).sum() / w.sum(), (w * v).sum() / w.sum()])


def expected_pixel(f, cx, cy, rel_bearing, elevation, pitch):
    """Closed-form pinhole projection of a direction (bearing relative to the crop's yaw, elevation) seen by a
    camera pitched up by ``pitch``: written out with trigonometry, independent of the library's rotation code."""
    a, e, p = map(math.radians, (rel_bearing, elevation, pitch))
    d_right, d_fwd, d_up = math.cos(e) * math.sin(a), math.cos(e) * math.cos(a), math.sin(e)
    z = d_fwd * math.cos(p) + d_up * math.sin(p)           # along the pitched optical axis
    y_down = -(d_up * math.cos(p) - d_fwd * math.sin(p))
    return np.array([cx + f * d_right / z, cy + f * y_down / z])


@pytest.mark.parametrize("pano_yaw, crop_yaw, bearing, elevation, pitch, fov", [
    (0.0, 0.0, 20.0, 10.0, 0.0, 90.0),
    (117.0, 150.0, 170.0, -12.0, 0.0, 70.0),
    (300.0, 350.0, 15.0, 5.0, 8.0, 120.0),       # crosses north and the panorama's seam
    (45.0, 225.0, 200.0, 25.0, -5.0, 90.0),      # looking backwards relative to the panorama heading
])
def test_crop_maps_known_direction_to_predicted_pixel(pano_yaw, crop_yaw, bearing, elevation, pitch, fov):
    pano = pano_with_blob(pano_yaw, bearing, elevation)
    crop = perspective_crop(pano, pano_yaw, fov, crop_yaw, pitch, size=(640, 480))
    cam = crop.camera
    want = expected_pixel(cam.fx, cam.cx, cam.cy, bearing - crop_yaw, elevation, pitch)
    got = centroid(crop.image)
    # Measured 0.025-0.041 px; sampling shifted by half a panorama pixel gives 0.10-0.40 px (less at wide FOV,
    # where a crop pixel spans more panorama pixels), so 0.08 px is both ~2x headroom and a test of that shift.
    assert np.linalg.norm(got - want) < 0.08
    # The returned pose agrees with the same closed form (camera_rotation is the crop's orientation).
    d = np.array([math.sin(math.radians(bearing)) * math.cos(math.radians(elevation)),
                  math.cos(math.radians(bearing)) * math.cos(math.radians(elevation)), math.sin(math.radians(elevation))])
    np.testing.assert_allclose(cam.project(crop.pose.transform(d))[0], want, atol=1e-6)


def test_centre_column_faces_the_panorama_heading():
    pano = pano_with_blob(pano_yaw=73.0, bearing=73.0, elevation=0.0)
    u, v = centroid(pano)
    assert u == pytest.approx(PANO_W / 2 - 0.5, abs=0.05) and v == pytest.approx(PANO_H / 2 - 0.5, abs=0.05)


def test_camera_rotation_axes():
    R = camera_rotation(90.0)                  # looking east: forward = east, right = south, down = -up
    np.testing.assert_allclose(R[2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R[0], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(R[1], [0, 0, -1], atol=1e-12)
    assert np.linalg.det(camera_rotation(12.0, 5.0, -3.0)) == pytest.approx(1.0)


def test_crop_rejects_non_equirectangular():
    with pytest.raises(ImageError, match="equirectangular"):
        perspective_crop(np.zeros((100, 150, 3), np.uint8), 0.0, 90.0, 0.0)


def test_load_image_normalises_layouts(tmp_path):
    grey = (np.arange(12 * 10) % 256).astype(np.uint8).reshape(12, 10)
    cv2.imwrite(str(tmp_path / "grey.png"), grey)
    rgba = np.zeros((7, 9, 4), np.uint8)
    rgba[..., 0], rgba[..., 2], rgba[..., 3] = 10, 200, 128          # BGRA on disk: blue 10, red 200
    cv2.imwrite(str(tmp_path / "rgba.png"), rgba)
    deep = np.full((5, 6, 3), 65535, np.uint16)
    deep[..., 2] = 257 * 100                                          # red channel 100 after scaling
    cv2.imwrite(str(tmp_path / "deep.png"), deep)
    g = load_image(tmp_path / "grey.png")
    assert g.shape == (12, 10, 3) and g.dtype == np.uint8 and np.array_equal(g[..., 0], grey)
    c = load_image(tmp_path / "rgba.png")
    assert c.shape == (7, 9, 3) and tuple(c[0, 0]) == (200, 0, 10)
    d = load_image(tmp_path / "deep.png")
    assert d.dtype == np.uint8 and tuple(d[0, 0]) == (100, 255, 255)


def test_load_image_errors_name_the_file(tmp_path):
    with pytest.raises(ImageError, match="missing.jpg does not exist"):
        load_image(tmp_path / "missing.jpg")
    (tmp_path / "empty.jpg").write_bytes(b"")
    with pytest.raises(ImageError, match="empty.jpg is empty, corrupt"):
        load_image(tmp_path / "empty.jpg")
    (tmp_path / "corrupt.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg" * 10)
    with pytest.raises(ImageError, match="corrupt.jpg is empty, corrupt"):
        load_image(tmp_path / "corrupt.jpg")


def test_save_image_round_trip_png(tmp_path):
    img = np.random.default_rng(0).integers(0, 255, (31, 47, 3), dtype=np.uint8)
    save_image(tmp_path / "a.png", img)
    assert np.array_equal(load_image(tmp_path / "a.png"), img)
    assert not list(tmp_path.glob(".*.tmp"))


def test_pano_pixel_grid_inverts_pano_pixel_from_direction():
    from peng_geo.imagery import pano_column_bearings_rad, pano_pixel_from_direction, pano_row_elevations_rad

    W, H, yaw = 64, 32, 200.0
    az, el = np.meshgrid(pano_column_bearings_rad(yaw, W), pano_row_elevations_rad(H))
    d = np.stack([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)], axis=-1).reshape(-1, 3)
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    np.testing.assert_allclose(pano_pixel_from_direction(d, yaw, W, H), np.stack([u.ravel(), v.ravel()], 1),
                               atol=1e-9)
