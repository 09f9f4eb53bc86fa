"""The matcher interface: value types, image loading, resizing with exact coordinate mapping, base classes.

Pixel convention (OpenCV, used throughout the project): the centre of the top-left pixel is ``(0, 0)``; an image of
width ``W`` spans ``[-0.5, W - 0.5]`` horizontally. Every keypoint a matcher returns is in this convention and in the
ORIGINAL image's pixels, whatever resizing happened inside.

Resizing rule: an image of width ``W`` resized to ``W'`` has scale ``s = W' / W`` and the pixel-centre rule
``x' = (x + 0.5) * s - 0.5``, i.e. ``x = (x' + 0.5) / s - 0.5``. This is the geometry ``cv2.resize`` implements
(both INTER_AREA and INTER_LINEAR align pixel *edges*, not pixel centres), so mapping back is exact, not approximate.
Width and height are rounded separately, so ``s_x`` and ``s_y`` can differ slightly; both are kept.

This module imports only numpy and OpenCV: a matcher's heavy dependencies (torch, kornia) load in its own module.
"""
from __future__ import annotations

import abc
import math
import os
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar, Mapping, Union

import numpy as np

from matchers.errors import MatcherError

ImageLike = Union[np.ndarray, str, os.PathLike]
"""An image: a numpy ``(H, W)`` or ``(H, W, 3)`` uint8 array (RGB), or a path to an image file."""


# ---------------------------------------------------------------------------------------------------------------------
# Array validation helpers (shared by the value types)
# ---------------------------------------------------------------------------------------------------------------------

def _real_array(value: Any, name: str) -> np.ndarray:
    """``value`` as a numpy array of a real numeric dtype (bool, complex, object and strings are refused)."""
    array = np.asarray(value)
    if array.dtype == bool or not (np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating)):
        raise MatcherError(f"{name} must be a real numeric array, got dtype {array.dtype}")
    return array


def _float_matrix(value: Any, name: str, columns: int, rows: int | None = None) -> np.ndarray:
    """``value`` as a finite float64 array of shape ``(rows, columns)`` (any number of rows when ``rows`` is None)."""
    array = _real_array(value, name)
    if array.ndim != 2 or array.shape[1] != columns:
        raise MatcherError(f"{name} must have shape (N, {columns}), got {array.shape}")
    if rows is not None and array.shape[0] != rows:
        raise MatcherError(f"{name} must have {rows} rows to match the keypoints, got shape {array.shape}")
    array = array.astype(np.float64, copy=False)
    if not np.isfinite(array).all():
        raise MatcherError(f"{name} contains NaN or infinite values")
    return array


def _float_vector(value: Any, name: str, length: int) -> np.ndarray:
    """``value`` as a finite float64 array of shape ``(length,)``."""
    array = _real_array(value, name)
    if array.shape != (length,):
        raise MatcherError(f"{name} must have shape ({length},) to match the keypoints, got {array.shape}")
    array = array.astype(np.float64, copy=False)
    if not np.isfinite(array).all():
        raise MatcherError(f"{name} contains NaN or infinite values")
    return array


def _image_size(value: Any, name: str = "image_size") -> tuple[int, int]:
    """``value`` as a ``(width, height)`` tuple of positive ints."""
    try:
        width, height = (int(v) for v in value)
        exact = all(float(v) == int(v) for v in value)
    except (TypeError, ValueError):
        raise MatcherError(f"{name} must be (width, height), two positive integers, got {value!r}") from None
    if not exact or width <= 0 or height <= 0:
        raise MatcherError(f"{name} must be (width, height), two positive integers, got {value!r}")
    return width, height


# ---------------------------------------------------------------------------------------------------------------------
# Value types
# ---------------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Features:
    """Local features of one image, in the ORIGINAL image's pixels (OpenCV convention).

    Attributes:
        keypoints: ``(N, 2)`` float64, ``(x, y)`` pixel positions.
        descriptors: ``(N, D)``; float32 for SIFT / learned features, uint8 (packed bits) for ORB / AKAZE.
        scores: ``(N,)`` float64 detector responses (larger is stronger).
        image_size: ``(width, height)`` of the original image.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    scores: np.ndarray
    image_size: tuple[int, int]

    def __post_init__(self) -> None:
        keypoints = _float_matrix(self.keypoints, "Features.keypoints", 2)
        n = keypoints.shape[0]
        descriptors = _real_array(self.descriptors, "Features.descriptors")
        if descriptors.ndim != 2 or descriptors.shape[0] != n:
            raise MatcherError(f"Features.descriptors must have shape ({n}, D) to match {n} keypoints, "
                               f"got {descriptors.shape}")
        if np.issubdtype(descriptors.dtype, np.floating) and not np.isfinite(descriptors).all():
            raise MatcherError("Features.descriptors contains NaN or infinite values")
        object.__setattr__(self, "keypoints", keypoints)
        object.__setattr__(self, "descriptors", descriptors)
        object.__setattr__(self, "scores", _float_vector(self.scores, "Features.scores", n))
        object.__setattr__(self, "image_size", _image_size(self.image_size, "Features.image_size"))

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    def __repr__(self) -> str:
        return (f"Features(n={len(self)}, descriptors={self.descriptors.shape[1]}x{self.descriptors.dtype}, "
                f"image_size={self.image_size})")


@dataclass(frozen=True, eq=False)
class Matches:
    """Correspondences between two images, in each ORIGINAL image's pixels (OpenCV convention).

    Attributes:
        keypoints0: ``(N, 2)`` float64 positions in image 0.
        keypoints1: ``(N, 2)`` float64 positions in image 1; row ``i`` corresponds to ``keypoints0[i]``.
        scores: ``(N,)`` float64 match confidences in ``[0, 1]`` where the matcher defines them (larger is better).
        timings: seconds spent per step, e.g. ``{"extract_s": 0.07, "match_s": 0.02, "total_s": 0.09}``.
        points3D: ``(N, 3)`` float64 3D points of image 0's pixels in camera-0 coordinates, for pointmap matchers
            (MASt3R); ``None`` otherwise. Their scale is the model's, not metric.
        indices: ``(N, 2)`` int64 indices into ``Features`` of images 0 and 1 for feature matchers; ``None`` for dense
            matchers that have no keypoint lists.
    """

    keypoints0: np.ndarray
    keypoints1: np.ndarray
    scores: np.ndarray
    timings: Mapping[str, float] = field(default_factory=dict)
    points3D: np.ndarray | None = None
    indices: np.ndarray | None = None

    def __post_init__(self) -> None:
        keypoints0 = _float_matrix(self.keypoints0, "Matches.keypoints0", 2)
        n = keypoints0.shape[0]
        object.__setattr__(self, "keypoints0", keypoints0)
        object.__setattr__(self, "keypoints1", _float_matrix(self.keypoints1, "Matches.keypoints1", 2, rows=n))
        object.__setattr__(self, "scores", _float_vector(self.scores, "Matches.scores", n))
        object.__setattr__(self, "timings", self._check_timings(self.timings))
        if self.points3D is not None:
            object.__setattr__(self, "points3D", _float_matrix(self.points3D, "Matches.points3D", 3, rows=n))
        if self.indices is not None:
            object.__setattr__(self, "indices", self._check_indices(self.indices, n))

    @staticmethod
    def _check_timings(timings: Any) -> dict[str, float]:
        if not isinstance(timings, Mapping):
            raise MatcherError(f"Matches.timings must be a dict of name -> seconds, got {type(timings).__name__}")
        out: dict[str, float] = {}
        for key, value in timings.items():
            if not isinstance(key, str) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise MatcherError(f"Matches.timings must map str -> finite seconds, got {key!r}: {value!r}")
            out[key] = float(value)
        return out

    @staticmethod
    def _check_indices(indices: Any, n: int) -> np.ndarray:
        array = np.asarray(indices)
        if array.shape != (n, 2) or not np.issubdtype(array.dtype, np.integer):
            raise MatcherError(f"Matches.indices must be an integer array of shape ({n}, 2), "
                               f"got {array.dtype} {array.shape}")
        if n and array.min() < 0:
            raise MatcherError("Matches.indices must be non-negative")
        return array.astype(np.int64, copy=False)

    def __len__(self) -> int:
        return int(self.keypoints0.shape[0])

    def __repr__(self) -> str:
        extra = ", points3D" if self.points3D is not None else ""
        return f"Matches(n={len(self)}{extra}, timings={ {k: round(v, 4) for k, v in self.timings.items()} })"


# ---------------------------------------------------------------------------------------------------------------------
# Image loading
# ---------------------------------------------------------------------------------------------------------------------

# Limits every image file is checked against, from its header, before a single pixel is decoded.
MAX_IMAGE_PIXELS = 64_000_000
"""Default largest image (width x height) that :func:`load_image` decodes: 64 megapixels.

Why 64 MP: it covers every camera the project meets (phones 12-50 MP, full-frame DSLRs up to 61 MP, StreetLearn
panoramas 1664x832 = 1.4 MP) while bounding one decode. Measured at the limit (8000 x 8000, VmHWM of a fresh
process): 0.42 GB for a JPEG, 0.46 GB for an 8-bit PNG, 0.87 GB for a 16-bit PNG (OpenCV's decoder itself peaks at
about twice its output). A file that claims more, such as a 1.2 MB PNG of 20000 x 20000 (400 MP, 1.2 GB of RGB), is
refused from its header, naming its size, and never decoded; nor is it downscaled, which would need the full decode.
Raise the limit per call with ``max_pixels=``, or for a whole process (the command line included) with the
environment variable ``PENG_GEO_MAX_IMAGE_PIXELS``. (Matching costs more than decoding: RootSIFT at full resolution
peaks near 230 bytes per pixel, 2.8 GB for a 12 MP photo; a matcher's ``resize_max`` is what bounds that.)"""

MIN_IMAGE_SIDE = 4
"""Default smallest width and height, in pixels, that :func:`load_image` accepts from a file: 4.

Why 4: it is the smallest image that any detector here can look at (a 3x3 gradient needs a pixel on each side of the
one it centres on, a pyramid level halves the size); 1x1 to 3xN files are placeholders (tracking pixels, failed
exports), never photographs. Users of an image that need more say so with ``min_side=`` (the pipeline's queries ask
for 32 px: :data:`peng_geo.pipeline.MIN_QUERY_SIDE`)."""

MAX_PIXELS_ENV = "PENG_GEO_MAX_IMAGE_PIXELS"


@dataclass(frozen=True)
class ImageHeader:
    """What an image file's header says, read without decoding a pixel (:func:`probe_image`).

    Attributes:
        format: ``"PNG"``, ``"JPEG"``, or PIL's name of another format (``"TIFF"``, ``"BMP"``, ``"WEBP"``...).
        width, height: size in pixels (a JPEG that leaves its height to a later DNL marker reads 0, and is refused
            as too small: libjpeg cannot decode it either).
        bit_depth: bits per sample (1-16 for images OpenCV decodes to uint8 / uint16; 0 when the format does not say).
        channels: samples per pixel (1 grey, 2 grey + alpha, 3 colour or palette, 4 with alpha or CMYK; 0 unknown).
    """

    format: str
    width: int
    height: int
    bit_depth: int
    channels: int

    @property
    def pixels(self) -> int:
        return self.width * self.height

    def describe(self) -> str:
        """``"20000x20000 px = 400.0 MP"``."""
        return f"{self.width}x{self.height} px = {self.pixels / 1e6:.1f} MP"


class _Unreadable(Exception):
    """The header could not be read: the file is empty, not an image, or broken before its size is known."""


class _TooLarge(Exception):
    """PIL refused a header as a decompression bomb (above twice its own 89 MP) before giving the size."""

    def __init__(self, pixels: int) -> None:
        super().__init__(pixels)
        self.pixels = pixels


class _Truncated(Exception):
    """The header was read but the file stops before the image data ends."""


class _Damaged(Exception):
    """The header was read but the data is inconsistent (a CRC mismatch, a library's corrupt-data warning)."""


def default_max_pixels() -> int:
    """The pixel limit in force when a call gives none: ``$PENG_GEO_MAX_IMAGE_PIXELS`` if set, else
    :data:`MAX_IMAGE_PIXELS`. Raises :class:`MatcherError` for a value that is not a positive integer."""
    text = os.environ.get(MAX_PIXELS_ENV, "").strip()
    if not text:
        return MAX_IMAGE_PIXELS
    try:
        number = float(text)                      # "100000000" and "1e8" alike
        value = int(number) if number.is_integer() else 0
    except (ValueError, OverflowError):
        value = 0
    if value <= 0:
        raise MatcherError(f"{MAX_PIXELS_ENV} must be a positive number of pixels (e.g. 100000000), got {text!r}")
    return value


def _check_limit(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
        raise MatcherError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def probe_image(path: str | os.PathLike) -> ImageHeader:
    """Read an image file's header (size, bit depth, channels) without decoding it.

    PNG and JPEG headers are parsed here (so a size is known however large it is); other formats through PIL's lazy
    ``Image.open`` with its own decompression-bomb check kept from firing (the limit is ours, see
    :func:`check_image_header`). Raises :class:`MatcherError` naming the file when there is no readable header.
    """
    path = Path(path)
    try:
        with open(path, "rb") as fp:
            return _read_header(fp, path)
    except _Unreadable as exc:
        raise MatcherError(_unreadable_message(path, str(exc))) from None
    except _TooLarge as exc:
        raise MatcherError(f"image file {path} is too large: {exc.pixels / 1e6:.1f} MP by its header, far above the "
                           f"limit (PIL's decompression-bomb check, at 179 MP, refuses it before giving its size)"
                           ) from None
    except OSError as exc:
        raise MatcherError(f"image file {path} cannot be read: {exc.strerror or exc}") from None


def check_image_header(header: ImageHeader, source: str, *, max_pixels: int | None = None,
                       min_side: int | None = None) -> None:
    """Refuse an image whose header is out of bounds, before anything is decoded; ``source`` names it in messages.

    Raises:
        MatcherError: smaller than ``min_side`` (default :data:`MIN_IMAGE_SIDE`) on either side, more than
            ``max_pixels`` (default :func:`default_max_pixels`) pixels, more than 16 bits per sample, or a channel
            count other than 1-4.
    """
    limit = default_max_pixels() if max_pixels is None else _check_limit(max_pixels, "max_pixels")
    floor = MIN_IMAGE_SIDE if min_side is None else _check_limit(min_side, "min_side")
    if header.width < floor or header.height < floor:
        raise MatcherError(f"{source} is too small: {header.width}x{header.height} px, at least {floor} px per side")
    if header.pixels > limit:
        raise MatcherError(f"{source} is too large: {header.describe()}, limit {limit / 1e6:g} MP "
                           f"(pass max_pixels= or set {MAX_PIXELS_ENV} to allow more; or downscale the image)")
    if header.bit_depth > 16:
        raise MatcherError(f"{source} has an unsupported bit depth: {header.bit_depth} bits per sample "
                           f"({header.format}); peng-geo reads 1- to 16-bit images")
    if header.channels > 4:
        raise MatcherError(f"{source} has an unsupported number of channels: {header.channels} ({header.format}); "
                           "peng-geo reads grey, grey + alpha, RGB and RGBA images")


def _unreadable_message(path: Path, detail: str) -> str:
    # The leading words are kept from the earlier decoder: callers and tests match "is empty, corrupt".
    return f"image file {path} is empty, corrupt or not an image format peng-geo can read ({detail})"


# --- headers ---------------------------------------------------------------------------------------------------------

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}       # IHDR colour type -> samples per pixel (palette: RGB)
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}   # frame headers (DHT, JPG, DAC share the range)
_JPEG_STANDALONE = frozenset([0x01, *range(0xD0, 0xD8)])         # TEM and RSTn carry no length
# Modes PIL reports for the other formats -> (bits per sample, channels).
_PIL_LAYOUT = {"1": (1, 1), "L": (8, 1), "P": (8, 3), "LA": (8, 2), "La": (8, 2), "PA": (8, 4), "RGB": (8, 3),
               "RGBA": (8, 4), "RGBa": (8, 4), "RGBX": (8, 4), "CMYK": (8, 4), "YCbCr": (8, 3), "LAB": (8, 3),
               "HSV": (8, 3), "I;16": (16, 1), "I;16B": (16, 1), "I;16L": (16, 1), "I;16N": (16, 1),
               "I": (32, 1), "F": (32, 1)}
# Only formats OpenCV can decode are worth identifying; PIL's others (EPS, PDF...) would only be refused later.
_PIL_FORMATS = ("BMP", "DIB", "TIFF", "WEBP", "PPM", "JPEG2000", "SUN", "GIF", "AVIF")


def _read_exact(fp: Any, n: int, what: str) -> bytes:
    data = fp.read(n)
    if len(data) < n:
        raise _Unreadable(f"the file ends inside the {what}")
    return data


def _read_header(fp: Any, path: Path) -> ImageHeader:
    start = fp.read(8)
    if not start:
        raise _Unreadable("the file is empty, 0 bytes")
    if start == _PNG_SIGNATURE:
        chunk = _read_exact(fp, 25, "PNG header (IHDR)")
        length, ctype = int.from_bytes(chunk[:4], "big"), chunk[4:8]
        if ctype != b"IHDR" or length != 13:
            raise _Unreadable("a PNG signature without its IHDR header chunk")
        width, height = int.from_bytes(chunk[8:12], "big"), int.from_bytes(chunk[12:16], "big")
        depth, colour = chunk[16], chunk[17]
        if colour not in _PNG_CHANNELS or depth not in (1, 2, 4, 8, 16):
            raise _Unreadable(f"a PNG header with an invalid colour type {colour} / bit depth {depth}")
        return ImageHeader("PNG", width, height, depth, _PNG_CHANNELS[colour])
    if start[:2] == b"\xff\xd8":
        fp.seek(2)
        return _jpeg_header(fp)
    return _pil_header(path)


def _jpeg_header(fp: Any) -> ImageHeader:
    """Walk a JPEG's marker segments (seeking over APPn / EXIF / tables) to its frame header (SOFn)."""
    while True:
        byte = fp.read(1)
        while byte and byte != b"\xff":          # libjpeg skips stray bytes before a marker too
            byte = fp.read(1)
        marker = b"\xff"
        while marker == b"\xff":                 # any number of 0xFF fill bytes precede a marker
            marker = fp.read(1)
        if not byte or not marker:
            raise _Unreadable("a JPEG that ends before its frame header (SOF)")
        code = marker[0]
        if code in _JPEG_STANDALONE:
            continue
        if code in (0xD8, 0xD9, 0xDA):
            raise _Unreadable(f"a JPEG with marker 0x{code:02X} before its frame header (SOF)")
        length = int.from_bytes(_read_exact(fp, 2, "JPEG segment lengths"), "big")
        if length < 2:
            raise _Unreadable(f"a JPEG segment 0x{code:02X} with an invalid length {length}")
        if code in _JPEG_SOF:
            frame = _read_exact(fp, 6, "JPEG frame header (SOF)")
            precision = frame[0]
            height, width = int.from_bytes(frame[1:3], "big"), int.from_bytes(frame[3:5], "big")
            return ImageHeader("JPEG", width, height, precision, frame[5])
        fp.seek(length - 2, os.SEEK_CUR)


def _pil_header(path: Path) -> ImageHeader:
    import re
    import warnings

    from PIL import Image, UnidentifiedImageError

    Image.init()
    formats = [f for f in _PIL_FORMATS if f in Image.OPEN]
    with warnings.catch_warnings():
        # PIL's own bomb check warns above 89 MP and raises above 179 MP; our limit decides (check_image_header),
        # so its warning is silenced and its error turned into our message.
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        try:
            with Image.open(path, formats=formats) as im:
                depth, channels = _PIL_LAYOUT.get(im.mode, (0, 0))
                return ImageHeader(str(im.format), int(im.width), int(im.height), depth, channels)
        except Image.DecompressionBombError as exc:
            # PIL raises before saying the width and height; its message has the pixel count
            found = re.search(r"\((\d+) pixels\)", str(exc))
            raise _TooLarge(int(found.group(1)) if found else 0) from None
        except UnidentifiedImageError:
            raise _Unreadable("no PNG, JPEG or other known image header") from None
        except (OSError, SyntaxError, ValueError, EOFError) as exc:
            raise _Unreadable(f"a broken header: {exc}") from None


# --- integrity of the data -------------------------------------------------------------------------------------------

def _check_png(data: bytes) -> None:
    """Every chunk present and its CRC right, up to IEND. A truncated PNG or any flipped byte in it is caught (the
    CRC covers every byte of every chunk); zlib.crc32 runs at memory speed, so this costs far less than the decode."""
    import zlib

    view, pos, last = memoryview(data), len(_PNG_SIGNATURE), "signature"
    while True:
        if pos + 12 > len(data):
            raise _Truncated(f"no IEND chunk: the file ends at byte {len(data)}, after the {last}")
        length, ctype = int.from_bytes(data[pos:pos + 4], "big"), bytes(data[pos + 4:pos + 8])
        name = ctype.decode("latin-1")
        end = pos + 12 + length
        if end > len(data):
            raise _Truncated(f"the {name} chunk at byte {pos} holds {length} bytes but the file ends "
                             f"{len(data) - pos - 8} bytes into it")
        if zlib.crc32(view[pos + 4:pos + 8 + length]) != int.from_bytes(data[end - 4:end], "big"):
            raise _Damaged(f"CRC mismatch in the {name} chunk at byte {pos}")
        if ctype == b"IEND":
            return
        pos, last = end, f"{name} chunk at byte {pos}"


def _check_jpeg(data: bytes) -> None:
    """Walk the marker segments and the compressed scans to the end-of-image marker: a file cut anywhere before it
    is truncated. Bytes after EOI (a phone's appended video, a second picture) are not looked at."""
    import re

    # the end of a scan: 0xFF followed by anything but a stuffed 0x00, a restart marker or another fill byte
    scan_end = re.compile(rb"\xff[^\x00\xd0-\xd7\xff]")
    pos = 2
    while True:
        pos = data.find(b"\xff", pos)
        if pos < 0:
            raise _Truncated(f"no end-of-image marker: the file ends at byte {len(data)}")
        while pos + 1 < len(data) and data[pos + 1] == 0xFF:
            pos += 1
        if pos + 1 >= len(data):
            raise _Truncated(f"no end-of-image marker: the file ends at byte {len(data)}")
        code = data[pos + 1]
        if code == 0xD9:
            return
        if code in _JPEG_STANDALONE or code == 0x00:
            pos += 2
            continue
        if pos + 4 > len(data):
            raise _Truncated(f"the file ends at byte {len(data)} inside the marker at byte {pos}")
        length = int.from_bytes(data[pos + 2:pos + 4], "big")
        if pos + 2 + length > len(data):
            raise _Truncated(f"the segment 0x{code:02X} at byte {pos} holds {length} bytes but the file ends "
                             f"{len(data) - pos - 2} bytes into it")
        pos += 2 + length
        if code == 0xDA:                          # start of scan: compressed data up to the next real marker
            found = scan_end.search(data, pos)
            if found is None:
                raise _Truncated(f"no end-of-image marker: the file ends at byte {len(data)} inside the compressed "
                                 f"data of the scan at byte {pos}")
            pos = found.start()


# libjpeg reports data missing or undecodable mid-file only as a warning on stderr, and OpenCV then returns the
# image with the rest filled grey. "N extraneous bytes before marker" is the one warning that leaves every pixel
# intact (padding between segments), so it is let through.
_JPEG_DAMAGE = ("Corrupt JPEG data", "Premature end of JPEG file", "Invalid SOS", "Bogus", "Huffman")


def _jpeg_damage(messages: str) -> str | None:
    for line in messages.splitlines():
        if any(key in line for key in _JPEG_DAMAGE) and "extraneous bytes before marker" not in line:
            return line.strip()
    return None


_STDERR_LOCK = threading.Lock()


def _decode_capturing(buffer: np.ndarray, flags: int) -> tuple[np.ndarray | None, str]:
    """``cv2.imdecode`` with what the codecs print on stderr (file descriptor 2) captured and returned.

    OpenCV's codecs report problems only there (libjpeg's "Corrupt JPEG data: ...", libpng's errors), so this is the
    only way to learn of them. The descriptor is swapped for the call alone, under a lock (so two threads never
    swap it at once); text another thread writes meanwhile is captured too, and the caller writes it back whenever
    the image is accepted. Without a usable stderr or temporary folder it decodes without capturing.
    """
    import cv2

    with _STDERR_LOCK:
        try:
            sink = tempfile.TemporaryFile()
            saved = os.dup(2)                     # inside the lock: never another thread's sink
        except OSError:
            return cv2.imdecode(buffer, flags), ""
        with sink:
            try:
                if sys.stderr is not None:
                    sys.stderr.flush()           # Python's pending text goes to the real stderr first
            except (ValueError, OSError):        # a closed sys.stderr: nothing pending to keep in order
                pass
            try:
                os.dup2(sink.fileno(), 2)
                decoded = cv2.imdecode(buffer, flags)
            finally:
                os.dup2(saved, 2)
                os.close(saved)
            sink.seek(0)
            return decoded, sink.read().decode("utf-8", "replace")


def _codec_detail(messages: str) -> str:
    """The gist of a codec's complaint: libpng's own words, or OpenCV's error text without its log prefix."""
    import re

    for line in messages.splitlines():
        line = line.strip()
        if not line:
            continue
        found = re.search(r"error: \(-?\d+:[^)]*\) (.*?)(?: in function .*)?$", line)
        return (found.group(1) if found else line)[:160]
    return ""


def _emit(messages: str) -> None:
    """Write back what was captured during an accepted decode (another thread's text, a codec's harmless note)."""
    if messages and sys.stderr is not None:
        try:
            sys.stderr.write(messages)
        except (ValueError, OSError):
            pass


def _read_file(path: Path, max_pixels: int | None = None, min_side: int | None = None) -> np.ndarray:
    """Check an image file from its header, then its integrity, then decode it with OpenCV: ``(H, W)`` grey or
    ``(H, W, 3|4)`` BGR(A), uint8 or uint16, exactly as stored (converted by :func:`load_image`).

    Order matters for memory: nothing but the header is read until the size is known to be within the limits, and
    the whole file is read only once its length is plausible for that size. Raises :class:`MatcherError` naming the
    file and the problem: missing, not a file, unreadable, too small, too large, unsupported depth or channels,
    corrupt (truncated), corrupt (damaged data).
    """
    import cv2

    if not path.exists():
        raise MatcherError(f"image file {path} does not exist")
    if not path.is_file():
        raise MatcherError(f"image path {path} is not a file")
    source = f"image file {path}"
    header = probe_image(path)
    check_image_header(header, source, max_pixels=max_pixels, min_side=min_side)
    size = path.stat().st_size
    # No image needs more bytes than twice its raw pixels (PNG of noise, JPEG at quality 100) plus metadata and an
    # appended video; more is not an image of that size, and reading it would spend memory the header did not show.
    raw = header.pixels * max(header.channels, 4) * (2 if header.bit_depth > 8 else 1)
    if size > 2 * raw + (64 << 20):
        raise MatcherError(f"{source} is {size / 2**20:.0f} MiB, more than a {header.width}x{header.height} image "
                           "can hold: not an image of that size, or padded with other data")
    data = path.read_bytes()
    try:
        if header.format == "PNG":
            _check_png(data)
        elif header.format == "JPEG":
            _check_jpeg(data)
    except _Truncated as exc:
        raise MatcherError(f"{source} is corrupt (truncated): {exc}") from None
    except _Damaged as exc:
        raise MatcherError(f"{source} is corrupt: {exc}") from None
    # IMREAD_UNCHANGED keeps 16-bit depth and alpha, and ignores EXIF orientation: keypoints stay in the stored
    # pixel grid, the one camera intrinsics refer to. imdecode of the bytes (not imread) works for non-ASCII paths.
    decoded, messages = _decode_capturing(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    del data
    if decoded is None or decoded.size == 0:
        detail = _codec_detail(messages)
        raise MatcherError(f"{source} is corrupt: OpenCV cannot decode its {header.format} data"
                           + (f" ({detail})" if detail else ""))
    damage = _jpeg_damage(messages) if header.format == "JPEG" else None
    if damage is not None:
        raise MatcherError(f"{source} is corrupt: damaged or missing JPEG data (libjpeg: {damage})")
    _emit(messages)
    if header.height and decoded.shape[:2] != (header.height, header.width):
        raise MatcherError(f"{source} is corrupt: its header says {header.width}x{header.height} px but it decodes "
                           f"to {decoded.shape[1]}x{decoded.shape[0]}")
    if decoded.dtype not in (np.uint8, np.uint16):
        raise MatcherError(f"{source} has an unsupported bit depth: it decodes to {decoded.dtype}; peng-geo reads "
                           "8- and 16-bit images")
    return decoded


def _as_rgb8(array: np.ndarray, *, bgr: bool) -> np.ndarray:
    """``(H, W)``, ``(H, W, 1|3|4)`` uint8 / uint16 -> ``(H, W, 3)`` uint8 RGB, alpha dropped, in few copies.

    ``bgr`` says the channels are in OpenCV's order. 16-bit samples map by ``(v + 128) // 257`` (0..65535 onto
    0..255, exact for 8-bit values stored as ``257 v``), a block of rows at a time so that a large image never needs
    a full-size 32-bit temporary; an 8-bit BGR array is swapped in place.
    """
    import cv2

    if array.ndim == 2:
        array = array[:, :, None]
    channels = array.shape[2]
    order = (0, 0, 0) if channels == 1 else ((2, 1, 0) if bgr else (0, 1, 2))
    if array.dtype == np.uint8 and channels == 3:
        if not bgr:
            return np.ascontiguousarray(array)
        if array.flags.c_contiguous and array.flags.writeable:
            return cv2.cvtColor(array, cv2.COLOR_BGR2RGB, dst=array)
    height, width = array.shape[:2]
    out = np.empty((height, width, 3), np.uint8)
    step = max(1, (1 << 20) // max(width, 1))         # about a megapixel per block
    for top in range(0, height, step):
        block = array[top:top + step]
        for k, c in enumerate(order):
            if array.dtype == np.uint16:
                out[top:top + step, :, k] = (block[:, :, c].astype(np.uint32) + 128) // 257
            else:
                out[top:top + step, :, k] = block[:, :, c]
    return out


def to_rgb_uint8(array: np.ndarray, source: str = "image array") -> np.ndarray:
    """Normalise an image array to ``(H, W, 3)`` uint8 RGB.

    Accepts ``(H, W)`` grey, ``(H, W, 1)``, ``(H, W, 3)`` RGB and ``(H, W, 4)`` RGBA (alpha dropped), in uint8 or
    uint16 (divided by 257, which maps 0..65535 onto 0..255). Float arrays are refused rather than guessed at
    (is 1.0 white or nearly black?): convert them to uint8 yourself.

    Raises:
        MatcherError: empty, 1-D or 4-D arrays, other channel counts, other dtypes; ``source`` names the image.
    """
    if not isinstance(array, np.ndarray):
        raise MatcherError(f"{source}: expected a numpy array or a path, got {type(array).__name__}")
    if array.size == 0:
        raise MatcherError(f"{source}: the image is empty (shape {array.shape})")
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] not in (1, 3, 4)):
        raise MatcherError(f"{source}: expected shape (H, W), (H, W, 3) or (H, W, 4), got {array.shape}")
    if array.dtype not in (np.uint8, np.uint16):
        raise MatcherError(f"{source}: expected dtype uint8 (or uint16), got {array.dtype}; "
                           "convert with e.g. (img * 255).clip(0, 255).astype(np.uint8)")
    return _as_rgb8(array, bgr=False)


def load_image(image: ImageLike, *, max_pixels: int | None = None, min_side: int | None = None) -> np.ndarray:
    """An image (array or file path) as ``(H, W, 3)`` uint8 RGB. Raises :class:`MatcherError` naming the input.

    A file is checked from its header before it is decoded (:func:`check_image_header`: at least ``min_side`` px
    per side, default :data:`MIN_IMAGE_SIDE`; at most ``max_pixels``, default :data:`MAX_IMAGE_PIXELS` or
    ``$PENG_GEO_MAX_IMAGE_PIXELS``; at most 16 bits and 4 channels), then for integrity (a PNG's chunk CRCs, a JPEG's
    markers through to end-of-image, libjpeg's corrupt-data warnings): a truncated or damaged file is refused as
    corrupt, never handed on partly grey. An array is already decoded, so it is checked against the size limits only
    when ``max_pixels`` or ``min_side`` is given (the pipeline gives both for its queries).
    """
    if isinstance(image, (str, os.PathLike)):
        path = Path(image)
        return _as_rgb8(_read_file(path, max_pixels, min_side), bgr=True)
    if (max_pixels is not None or min_side is not None) and isinstance(image, np.ndarray) and image.ndim in (2, 3):
        height, width = image.shape[:2]              # before any conversion copies it
        check_image_header(ImageHeader("array", width, height, 8, 3), "image array",
                           max_pixels=max_pixels, min_side=min_side)
    return to_rgb_uint8(image)


def rgb_to_grey(image: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB -> ``(H, W)`` uint8 grey (ITU-R 601 weights, as OpenCV)."""
    import cv2

    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


# ---------------------------------------------------------------------------------------------------------------------
# Resizing and the exact coordinate mapping
# ---------------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Resize:
    """How an image was resized: original and new ``(width, height)``; per-axis scales ``new / original``."""

    original_size: tuple[int, int]
    new_size: tuple[int, int]

    @property
    def scale(self) -> tuple[float, float]:
        """``(s_x, s_y)`` with ``s = new / original`` per axis."""
        return (self.new_size[0] / self.original_size[0], self.new_size[1] / self.original_size[1])

    @property
    def identity(self) -> bool:
        return self.new_size == self.original_size

    def to_original(self, points: np.ndarray) -> np.ndarray:
        """``(N, 2)`` points in the resized image -> the original image: ``x = (x' + 0.5) / s - 0.5``."""
        points = np.asarray(points, dtype=np.float64)
        if self.identity:
            return points
        scale = np.asarray(self.scale)
        return (points + 0.5) / scale - 0.5

    def to_resized(self, points: np.ndarray) -> np.ndarray:
        """``(N, 2)`` points in the original image -> the resized image: ``x' = (x + 0.5) * s - 0.5``."""
        points = np.asarray(points, dtype=np.float64)
        if self.identity:
            return points
        scale = np.asarray(self.scale)
        return (points + 0.5) * scale - 0.5


def plan_resize(width: int, height: int, resize_max: int | None, multiple: int = 1) -> Resize:
    """The resize that makes the longest side at most ``resize_max`` (downscaling only; ``None`` keeps the size).

    ``multiple`` rounds each new side to a multiple of it (for networks with a stride, e.g. 8 for LoFTR, 16 for
    DISK); the per-axis scales then differ slightly, which :meth:`Resize.to_original` accounts for exactly.
    """
    scale = 1.0
    if resize_max is not None and max(width, height) > resize_max:
        scale = resize_max / max(width, height)
    new_w = max(multiple, int(round(width * scale / multiple)) * multiple)
    new_h = max(multiple, int(round(height * scale / multiple)) * multiple)
    return Resize((int(width), int(height)), (new_w, new_h))


def apply_resize(image: np.ndarray, plan: Resize) -> np.ndarray:
    """Resize ``image`` (H, W[, C]) to ``plan.new_size``: INTER_AREA to shrink (anti-aliased), INTER_LINEAR to grow."""
    import cv2

    if plan.identity:
        return image
    shrinking = plan.new_size[0] * plan.new_size[1] < plan.original_size[0] * plan.original_size[1]
    interpolation = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
    return cv2.resize(image, plan.new_size, interpolation=interpolation)


def set_option(config: "MatcherConfig", key: str, value: Any) -> None:
    """Store a normalised option value on a (frozen) config, from its ``__post_init__``."""
    object.__setattr__(config, key, value)


def check_positive_int(config: "MatcherConfig", key: str, allow_none: bool = False) -> None:
    """Config validator: option ``key`` is a positive integer (or None when allowed); normalised to ``int``."""
    value = getattr(config, key)
    if value is None and allow_none:
        return
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
        raise MatcherError(f"{key} must be a positive integer{' or None' if allow_none else ''}, got {value!r}")
    set_option(config, key, int(value))


def check_path(config: "MatcherConfig", key: str) -> None:
    """Config validator: option ``key`` is a path (str or PathLike) or None."""
    value = getattr(config, key)
    if value is not None and not isinstance(value, (str, os.PathLike)):
        raise MatcherError(f"{key} must be a path (str or Path) or None, got {type(value).__name__}")


def _check_resize_max(value: Any) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 16:
        raise MatcherError(f"resize_max must be None or an integer >= 16 (the longest side in pixels), got {value!r}")
    return int(value)


# ---------------------------------------------------------------------------------------------------------------------
# Base classes
# ---------------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class MatcherConfig:
    """A matcher's options. Each matcher declares a frozen dataclass subclass of this as its ``Config``: every option
    a field with its default (a subclass may redeclare a field to change its default), values checked and normalised
    in ``__post_init__`` (call ``super().__post_init__()``; raise :class:`MatcherError`; store a normalised value with
    :func:`set_option`). ``resize_max``: the longest side in pixels images are resized to, None for full resolution.
    """

    resize_max: int | None = None

    def __post_init__(self) -> None:
        set_option(self, "resize_max", _check_resize_max(self.resize_max))

    def to_dict(self) -> dict[str, Any]:
        """The options as plain data (what feature caches and stores record)."""
        return asdict(self)

    def changed(self) -> dict[str, Any]:
        """The options that differ from their defaults."""
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) != f.default}


def make_matcher_config(config_type: type[MatcherConfig], options: Mapping[str, Any], matcher: str) -> MatcherConfig:
    """``config_type(**options)``, refusing an unknown option by name and listing the valid ones."""
    valid = sorted(f.name for f in fields(config_type))
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise MatcherError(f"unknown config key(s) {unknown} for matcher {matcher!r}; valid keys: {valid}")
    return config_type(**options)


class Matcher(abc.ABC):
    """An image-pair matcher: ``match(image0, image1) -> Matches``.

    Configuration is typed: ``Matcher(**options)`` builds the class's ``Config`` (a :class:`MatcherConfig` dataclass;
    unknown options refused, values checked) as ``self.config``. Subclasses that need optional packages or weights
    override :meth:`availability` (which must not import heavy packages) so that the registry can say why a matcher
    cannot run without constructing it.
    """

    name: ClassVar[str] = ""
    Config: ClassVar[type[MatcherConfig]] = MatcherConfig

    def __init__(self, **options: Any) -> None:
        self.config = make_matcher_config(self.Config, options, self.name or type(self).__name__)

    def with_options(self, **changes: Any) -> "Matcher":
        """A new matcher of the same kind with some options changed (e.g. ``matcher="bf"``)."""
        return type(self)(**{**self.config.to_dict(), **changes})

    @classmethod
    def availability(cls, **options: Any) -> bool | str:
        """``True`` when the matcher can run with ``options``, else a reason saying how to fix it. Must stay cheap."""
        return True

    @abc.abstractmethod
    def match(self, image0: ImageLike, image1: ImageLike) -> Matches:
        """Match two images (arrays or paths); coordinates in the original images' pixels."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}({', '.join(f'{k}={v!r}' for k, v in self.config.changed().items())})"


class FeatureMatcher(Matcher):
    """A matcher with separable features: ``extract`` each image once, then ``match_features`` any pair.

    Subclasses implement :meth:`_detect` (on the resized RGB image) and :meth:`_match_descriptors`; this class does
    loading, resizing, mapping back to the original frame, validation and timing.
    """

    def extract(self, image: ImageLike) -> Features:
        """Detect and describe ``image``; keypoints in the ORIGINAL image's pixels."""
        rgb = load_image(image)
        height, width = rgb.shape[:2]
        plan = plan_resize(width, height, self.config.resize_max)
        keypoints, descriptors, scores = self._detect(apply_resize(rgb, plan))
        return Features(plan.to_original(keypoints), descriptors, scores, (width, height))

    def match_features(self, features0: Features, features1: Features) -> Matches:
        """Match two feature sets (from :meth:`extract` or a :class:`~matchers.store.FeatureStore`)."""
        for label, features in (("features0", features0), ("features1", features1)):
            if not isinstance(features, Features):
                raise MatcherError(f"{label} must be a matchers.Features, got {type(features).__name__}")
        start = time.perf_counter()
        if len(features0) == 0 or len(features1) == 0:
            indices, scores = np.empty((0, 2), np.int64), np.empty(0)
        else:
            indices, scores = self._match_descriptors(features0, features1)
        elapsed = time.perf_counter() - start
        return Matches(features0.keypoints[indices[:, 0]], features1.keypoints[indices[:, 1]], scores,
                       {"match_s": elapsed}, indices=indices)

    def match(self, image0: ImageLike, image1: ImageLike) -> Matches:
        start = time.perf_counter()
        features0 = self.extract(image0)
        features1 = self.extract(image1)
        extracted = time.perf_counter()
        matches = self.match_features(features0, features1)
        timings = {"extract_s": extracted - start, "match_s": matches.timings["match_s"],
                   "total_s": time.perf_counter() - start}
        return Matches(matches.keypoints0, matches.keypoints1, matches.scores, timings, indices=matches.indices)

    @abc.abstractmethod
    def _detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Detect on ``(H, W, 3)`` uint8 RGB -> keypoints ``(N, 2)`` in THIS image's pixels, descriptors ``(N, D)``,
        scores ``(N,)``."""

    @abc.abstractmethod
    def _match_descriptors(self, features0: Features, features1: Features) -> tuple[np.ndarray, np.ndarray]:
        """Both feature sets non-empty -> ``(indices (M, 2) int64, scores (M,) float)``."""


__all__ = ["ImageLike", "Features", "Matches", "Matcher", "FeatureMatcher", "Resize", "plan_resize", "apply_resize",
           "load_image", "to_rgb_uint8", "rgb_to_grey", "ImageHeader", "probe_image", "check_image_header",
           "default_max_pixels", "MAX_IMAGE_PIXELS", "MIN_IMAGE_SIDE", "MAX_PIXELS_ENV"]
