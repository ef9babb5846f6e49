"""The one reader of image files (photos and depth maps) and its checks.

Every command reads pixels through :func:`read_image` / :func:`read_depth_png`, and checks a file
without decoding it through :func:`image_size`; ``validate`` runs the same functions, so what it
rejects every command rejects with the same one-line message:

* the file is missing or unreadable, or no image format recognises it;
* its mode is not 8-bit grey / RGB / palette (16-bit, CMYK, float ... are refused, not converted);
* its EXIF orientation is not "upright" (readers that honour the tag would rotate the pixels
  relative to the intrinsics, readers that ignore it would not: the two disagree);
* its size differs from what the intrinsics (or the COLMAP camera, or the colour image) say;
* its data is truncated or corrupt (found by decoding all of it: OpenCV alone fills a truncated
  JPEG with grey and says nothing).

Pixels come from OpenCV's decoder (as the map build has always read them); the checks from
Pillow's, which reports a truncated file.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from .errors import LimlocError

# Pillow modes of the photos limloc reads; anything else (I;16, I, F, CMYK, YCbCr, LAB, ...) is refused.
PHOTO_MODES = ("1", "L", "P", "RGB", "RGBA", "LA", "PA")
# Pillow modes of a 16-bit single-channel PNG (depth in millimetres).
DEPTH_MODES = ("I;16", "I;16B", "I;16L", "I")
SIXTEEN_BIT_DEPTH_MODES = ("I;16", "I;16B", "I;16L")
EXIF_ORIENTATION_TAG = 0x0112
ORIENTATIONS = {2: "mirrored", 3: "rotated 180°", 4: "mirrored vertically", 5: "transposed", 6: "rotated 90° clockwise",
                7: "transversed", 8: "rotated 90° counter-clockwise"}


def _name(src, what: str | None) -> str:
    return what or (os.fspath(src) if not isinstance(src, (bytes, bytearray, memoryview)) else "image")


def _read_bytes(src, what: str) -> bytes:
    if isinstance(src, (bytes, bytearray, memoryview)):
        data = bytes(src)
    else:
        path = Path(src)
        if not path.is_file():
            raise LimlocError(f"{what}: image file not found")
        try:
            data = path.read_bytes()
        except OSError as e:
            raise LimlocError(f"{what}: unreadable file ({e.strerror or e})") from e
    if not data:
        raise LimlocError(f"{what}: empty file")
    return data


def _open(src, what: str, noun: str = "image"):
    from PIL import Image, UnidentifiedImageError

    try:
        return Image.open(io.BytesIO(src) if isinstance(src, bytes) else src)
    except (UnidentifiedImageError, OSError, ValueError, Image.DecompressionBombError) as e:
        raise LimlocError(f"{what}: unreadable {noun} ({e.__class__.__name__})") from e


def _check_photo_header(im, what: str) -> None:
    if im.mode not in PHOTO_MODES or _sixteen_bit(im):
        mode = f"{im.mode}, 16 bits per sample" if _sixteen_bit(im) else im.mode
        raise LimlocError(f"{what}: unsupported image mode {mode} (limloc reads 8-bit grey, RGB or palette images)")
    try:
        orientation = im.getexif().get(EXIF_ORIENTATION_TAG, 1)
    except Exception:  # an unparsable EXIF block says nothing about orientation
        orientation = 1
    if orientation not in (None, 1):
        how = ORIENTATIONS.get(orientation, f"value {orientation}")
        raise LimlocError(f"{what}: EXIF orientation {orientation} ({how}) would turn the pixels relative to the "
                          "intrinsics; store the image upright without the tag")


def _sixteen_bit(im) -> bool:
    # Pillow opens a 48/64-bit PNG or TIFF as 8-bit RGB(A); its raw mode tells the truth.
    return any(";16" in str(t[3]) for t in (getattr(im, "tile", None) or []) if len(t) > 3)


def _check_size(size: tuple[int, int], expect_size, what: str, against: str) -> None:
    if expect_size is not None and tuple(size) != tuple(expect_size):
        raise LimlocError(f"{what}: image is {size[0]}x{size[1]} but {against} says {expect_size[0]}x{expect_size[1]}")


def image_size(path: str | os.PathLike, expect_size: tuple[int, int] | None = None,
               against: str = "intrinsics.json") -> tuple[int, int]:
    """(W, H) of a photo from its header, with every check that needs no decoding (format, mode,
    EXIF orientation, size against ``expect_size`` from ``against``)."""
    what = os.fspath(path)
    if not Path(path).is_file():
        raise LimlocError(f"{what}: image file not found")
    with _open(path, what) as im:
        _check_photo_header(im, what)
        size = im.size
    _check_size(size, expect_size, what, against)
    return size


def read_image(src, grayscale: bool = False, expect_size: tuple[int, int] | None = None,
               against: str = "intrinsics.json", what: str | None = None) -> np.ndarray:
    """(H, W) uint8 grey or (H, W, 3) uint8 RGB pixels of a photo (a path or the file's bytes),
    after all checks of :func:`image_size` and a full decode that finds truncated or corrupt data."""
    import cv2

    what = _name(src, what)
    data = _read_bytes(src, what)
    with _open(data, what) as im:
        _check_photo_header(im, what)
        _check_size(im.size, expect_size, what, against)
        try:
            im.load()
        except (OSError, SyntaxError, ValueError, EOFError) as e:
            raise LimlocError(f"{what}: image data is corrupt or truncated ({e.__class__.__name__}: {e})") from e
        size = im.size
    flags = (cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR) | cv2.IMREAD_IGNORE_ORIENTATION
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None or (img.shape[1], img.shape[0]) != tuple(size):
        raise LimlocError(f"{what}: unreadable image (OpenCV cannot decode it)")
    return img if grayscale else np.ascontiguousarray(img[:, :, ::-1])


def read_depth_png(path: str | os.PathLike, expect_size: tuple[int, int] | None = None,
                   against: str = "the image") -> np.ndarray:
    """(H, W) uint16 millimetres of a 16-bit single-channel PNG, fully decoded; ``expect_size`` (W, H)."""
    import cv2

    what = os.fspath(path)
    data = _read_bytes(path, what)
    with _open(data, what, "depth map") as im:
        if im.mode not in DEPTH_MODES:
            raise LimlocError(f"{what}: depth map must be single-channel uint16 millimetres, got mode {im.mode}")
        try:
            im.load()
        except (OSError, SyntaxError, ValueError, EOFError) as e:
            raise LimlocError(f"{what}: depth data is corrupt or truncated ({e.__class__.__name__}: {e})") from e
        # 16-bit samples as decoded by the check above (lossless: OpenCV's decode gives the same);
        # other modes go through OpenCV, which refuses what is not 16 bits.
        d = np.asarray(im).astype(np.uint16) if im.mode in SIXTEEN_BIT_DEPTH_MODES else None
    if d is None:
        d = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_ANYDEPTH)
    if d is None or d.dtype != np.uint16 or d.ndim != 2:
        raise LimlocError(f"{what}: unreadable depth map")
    if expect_size is not None and (d.shape[1], d.shape[0]) != tuple(expect_size):
        raise LimlocError(f"{what}: depth map is {d.shape[1]}x{d.shape[0]} but {against} is "
                          f"{expect_size[0]}x{expect_size[1]}")
    return d
