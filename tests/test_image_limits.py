"""The one decoder's checks (matchers.base): every image file is judged from its header before it is decoded (size,
bit depth, channels against documented limits), then for integrity (truncated or damaged data), and every refusal
names the file and the actual problem. Layouts that are fine (grey + alpha, RGBA, 16-bit, palette, trailing data
after a JPEG's end) still load as before."""
from __future__ import annotations

import struct
import warnings
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

import matchers
from matchers import MatcherError, load_image, probe_image
from matchers.base import MAX_IMAGE_PIXELS, MAX_PIXELS_ENV, MIN_IMAGE_SIDE
from peng_geo.errors import ImageError
from peng_geo.imagery import load_image as peng_load_image


def _picture(h: int = 120, w: int = 160) -> np.ndarray:
    """A smooth RGB picture (H, W, 3) uint8: compresses like a photo, not like noise."""
    rng = np.random.default_rng(3)
    return cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), np.uint8), (0, 0), 2.0)


def _write(path: Path, rgb: np.ndarray, flags: tuple[int, ...] = ()) -> bytes:
    """Write RGB ``rgb`` with OpenCV (``flags``: its imwrite parameters); returns the file's bytes."""
    assert cv2.imwrite(str(path), np.ascontiguousarray(rgb[:, :, ::-1]), list(flags))
    return path.read_bytes()


def _png_chunk(ctype: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + ctype + data + struct.pack(">I", zlib.crc32(ctype + data))


def _png_with_header(path: Path, width: int, height: int) -> None:
    """A small valid PNG whose IHDR (and its CRC) is rewritten to claim ``width`` x ``height``: only the header
    check can tell, since the pixel data is a few bytes."""
    small = cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))[1].tobytes()
    ihdr = _png_chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
    path.write_bytes(small[:8] + ihdr + small[8 + 25:])


# --- size limits, from the header ----------------------------------------------------------------------------------

def test_a_header_claiming_400_megapixels_is_refused_with_its_size(tmp_path: Path) -> None:
    bomb = tmp_path / "bomb.png"
    _png_with_header(bomb, 20000, 20000)
    header = probe_image(bomb)
    assert (header.format, header.width, header.height, header.bit_depth, header.channels) == \
        ("PNG", 20000, 20000, 8, 3)
    with pytest.raises(MatcherError, match=r"bomb\.png is too large: 20000x20000 px = 400\.0 MP, limit 64 MP"):
        load_image(bomb)
    with pytest.raises(ImageError, match="too large: 20000x20000"):   # the peng_geo wrapper says the same
        peng_load_image(bomb)


def test_the_pixel_limit_is_a_parameter_and_an_environment_setting(tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / "a.png"
    _write(path, _picture(100, 120))
    assert MAX_IMAGE_PIXELS == 64_000_000
    with pytest.raises(MatcherError, match=r"too large: 120x100 px = 0\.0 MP, limit 0\.01 MP"):
        load_image(path, max_pixels=10_000)
    assert load_image(path, max_pixels=12_000).shape == (100, 120, 3)        # exactly at the limit is fine
    monkeypatch.setenv(MAX_PIXELS_ENV, "1e4")
    with pytest.raises(MatcherError, match="limit 0.01 MP"):
        load_image(path)
    monkeypatch.setenv(MAX_PIXELS_ENV, "lots")
    with pytest.raises(MatcherError, match=f"{MAX_PIXELS_ENV} must be a positive number"):
        load_image(path)
    with pytest.raises(MatcherError, match="max_pixels must be a positive integer"):
        load_image(path, max_pixels=True)  # type: ignore[arg-type]


def test_pil_formats_are_limited_by_our_limit_not_by_pils_warning(tmp_path: Path) -> None:
    """A BMP header of 108 MP (above PIL's own 89 MP warning) and one of 400 MP (above its 179 MP error): no
    DecompressionBombWarning escapes, both are refused by our limit, with the size."""
    def bmp(path: Path, w: int, h: int) -> None:
        path.write_bytes(b"BM" + struct.pack("<IHHI", 54 + 3 * w * h, 0, 0, 54)
                         + struct.pack("<IiiHHIIiiII", 40, w, h, 1, 24, 0, 0, 2835, 2835, 0, 0))
    bmp(tmp_path / "big.bmp", 12000, 9000)
    bmp(tmp_path / "huge.bmp", 20000, 20000)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(MatcherError, match=r"big\.bmp is too large: 12000x9000 px = 108\.0 MP, limit 64 MP"):
            load_image(tmp_path / "big.bmp")
        with pytest.raises(MatcherError, match=r"huge\.bmp is too large: 400\.0 MP"):
            load_image(tmp_path / "huge.bmp")


def test_too_small_images_are_refused_with_the_minimum(tmp_path: Path) -> None:
    assert MIN_IMAGE_SIDE == 4
    for name in ("one.png", "one.jpg"):
        _write(tmp_path / name, np.full((1, 1, 3), 200, np.uint8))
        with pytest.raises(MatcherError, match=rf"{name.replace('.', '[.]')} is too small: 1x1 px, at least 4 px"):
            load_image(tmp_path / name)
    _write(tmp_path / "strip.png", _picture(3, 50))
    with pytest.raises(MatcherError, match="too small: 50x3 px"):
        load_image(tmp_path / "strip.png")
    _write(tmp_path / "small.png", _picture(20, 30))
    assert load_image(tmp_path / "small.png").shape == (20, 30, 3)
    with pytest.raises(MatcherError, match="too small: 30x20 px, at least 32 px per side"):
        load_image(tmp_path / "small.png", min_side=32)


def test_arrays_are_checked_only_when_limits_are_given() -> None:
    tiny = np.zeros((1, 1, 3), np.uint8)
    assert load_image(tiny).shape == (1, 1, 3)                  # arrays are already decoded: no default limits
    with pytest.raises(MatcherError, match=r"image array is too small: 1x1 px, at least 32 px"):
        load_image(tiny, min_side=32)
    with pytest.raises(MatcherError, match=r"image array is too large: 200x100 px"):
        load_image(np.zeros((100, 200), np.uint8), max_pixels=10_000)


# --- integrity -------------------------------------------------------------------------------------------------------

def test_a_truncated_png_is_corrupt_truncated(tmp_path: Path) -> None:
    data = _write(tmp_path / "whole.png", _picture())
    for cut in (len(data) // 2, len(data) - 5):
        (tmp_path / "cut.png").write_bytes(data[:cut])
        with pytest.raises(MatcherError, match=r"cut\.png is corrupt \(truncated\)"):
            load_image(tmp_path / "cut.png")


def test_a_png_with_a_flipped_byte_is_corrupt(tmp_path: Path) -> None:
    data = bytearray(_write(tmp_path / "whole.png", _picture()))
    data[len(data) // 2] ^= 0x40
    (tmp_path / "flip.png").write_bytes(bytes(data))
    with pytest.raises(MatcherError, match=r"flip\.png is corrupt: CRC mismatch in the IDAT chunk"):
        load_image(tmp_path / "flip.png")


@pytest.mark.parametrize("progressive", [0, 1])
def test_a_truncated_jpeg_is_corrupt_truncated(tmp_path: Path, progressive: int) -> None:
    data = _write(tmp_path / "whole.jpg", _picture(), (cv2.IMWRITE_JPEG_PROGRESSIVE, progressive))
    for cut in (len(data) // 3, len(data) - 2):             # mid-scan, and only the end-of-image marker missing
        (tmp_path / "cut.jpg").write_bytes(data[:cut])
        with pytest.raises(MatcherError, match=r"cut\.jpg is corrupt \(truncated\): no end-of-image marker"):
            load_image(tmp_path / "cut.jpg")


def test_a_jpeg_missing_data_in_the_middle_is_corrupt(tmp_path: Path) -> None:
    """A quarter of the compressed data cut out of the middle: the markers are intact and OpenCV returns a
    partly grey image; libjpeg's warning is what tells, and it is turned into the refusal."""
    data = _write(tmp_path / "whole.jpg", _picture(240, 320))
    (tmp_path / "holed.jpg").write_bytes(data[:len(data) // 2] + data[3 * len(data) // 4:])
    with pytest.raises(MatcherError, match=r"holed\.jpg is corrupt: damaged or missing JPEG data \(libjpeg: "):
        load_image(tmp_path / "holed.jpg")


def test_data_after_a_jpegs_end_is_ignored(tmp_path: Path) -> None:
    """Phones append a video or a second picture after the end-of-image marker: the image itself is whole."""
    data = _write(tmp_path / "whole.jpg", _picture())
    (tmp_path / "motion.jpg").write_bytes(data + b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 40)
    assert np.array_equal(load_image(tmp_path / "motion.jpg"), load_image(tmp_path / "whole.jpg"))


def test_unreadable_files_say_so(tmp_path: Path) -> None:
    (tmp_path / "notes.jpg").write_text("not an image at all\n" * 20)
    with pytest.raises(MatcherError, match=r"notes\.jpg is empty, corrupt or not an image format peng-geo can read "
                                           r"\(no PNG, JPEG or other known image header\)"):
        load_image(tmp_path / "notes.jpg")
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(MatcherError, match=r"empty\.png is empty, corrupt .*\(the file is empty, 0 bytes\)"):
        load_image(tmp_path / "empty.png")
    (tmp_path / "head.png").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    with pytest.raises(MatcherError, match=r"head\.png is empty, corrupt .*ends inside the PNG header"):
        load_image(tmp_path / "head.png")
    with pytest.raises(MatcherError, match=r"missing\.png does not exist"):
        load_image(tmp_path / "missing.png")


def test_a_file_far_longer_than_its_header_allows_is_refused_before_reading(tmp_path: Path) -> None:
    path = tmp_path / "padded.png"
    _write(path, _picture(8, 8))
    with open(path, "r+b") as f:
        f.truncate(80 << 20)                      # sparse: 80 MiB on paper, nothing written
    with pytest.raises(MatcherError, match=r"padded\.png is 80 MiB, more than a 8x8 image can hold"):
        load_image(path)


# --- depth and channels ----------------------------------------------------------------------------------------------

def test_16_bit_and_alpha_layouts_still_load(tmp_path: Path) -> None:
    rgb = _picture()
    bgr16 = rgb[:, :, ::-1].astype(np.uint16) * 257
    cv2.imwrite(str(tmp_path / "deep.png"), bgr16)
    cv2.imwrite(str(tmp_path / "deep_alpha.png"), np.dstack([bgr16, np.full(rgb.shape[:2], 9, np.uint16)]))
    for name in ("deep.png", "deep_alpha.png"):
        header = probe_image(tmp_path / name)
        assert header.bit_depth == 16 and header.channels == (3 if name == "deep.png" else 4)
        assert np.array_equal(load_image(tmp_path / name), rgb), name
    grey_alpha = np.dstack([rgb[:, :, 0], np.full(rgb.shape[:2], 128, np.uint8)])
    Image.fromarray(grey_alpha, "LA").save(tmp_path / "la.png")
    assert probe_image(tmp_path / "la.png").channels == 2
    assert np.array_equal(load_image(tmp_path / "la.png"), np.repeat(rgb[:, :, :1], 3, axis=2))
    Image.fromarray(rgb).convert("P").save(tmp_path / "palette.png")
    assert load_image(tmp_path / "palette.png").shape == rgb.shape


def test_a_32_bit_float_tiff_is_refused_from_its_header(tmp_path: Path) -> None:
    Image.fromarray(np.zeros((10, 10), np.float32), "F").save(tmp_path / "depth.tif")
    with pytest.raises(MatcherError, match=r"depth\.tif has an unsupported bit depth: 32 bits per sample \(TIFF\)"):
        load_image(tmp_path / "depth.tif")


def test_a_jpeg_header_after_a_large_exif_block_is_found(tmp_path: Path) -> None:
    exif = Image.Exif()
    exif[0x010E] = "x" * 40000                    # ImageDescription: a 40 kB APP1 segment before the frame header
    Image.fromarray(_picture()).save(tmp_path / "exif.jpg", exif=exif, quality=90)
    header = probe_image(tmp_path / "exif.jpg")
    assert (header.format, header.width, header.height, header.bit_depth, header.channels) == ("JPEG", 160, 120, 8, 3)
    assert load_image(tmp_path / "exif.jpg").shape == (120, 160, 3)


def test_the_constants_are_exported() -> None:
    assert matchers.MAX_IMAGE_PIXELS == MAX_IMAGE_PIXELS and matchers.MIN_IMAGE_SIDE == MIN_IMAGE_SIDE
