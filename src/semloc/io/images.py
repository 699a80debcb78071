"""Image loading: JPEG/PNG/TIFF, grayscale/RGB/RGBA/16-bit, EXIF orientation applied.

All loaders return float32 arrays in [0, 1]: H×W×3 (RGB) or H×W (grayscale).
"""

from __future__ import annotations

import io
import logging
import warnings
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from semloc.errors import SemlocError
from semloc.io.exif import orient_array

logger = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".ppm", ".pgm")


class ImageReadError(SemlocError, OSError):
    """An image file is missing, corrupt or in an unsupported format; ``path`` names it."""

    def __init__(self, path: str | Path, reason: str):
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"cannot read image {self.path}: {reason}")


def _to_float(arr: np.ndarray) -> np.ndarray:
    if arr.dtype == np.uint8:
        return arr.astype(np.float32) / 255.0
    if arr.dtype == np.uint16:
        return arr.astype(np.float32) / 65535.0
    if arr.dtype in (np.int32, np.int16):  # PIL "I" / "I;16" modes
        maxval = 65535.0 if arr.max(initial=0) > 255 else 255.0
        return np.clip(arr.astype(np.float32) / maxval, 0, 1)
    if arr.dtype == bool:
        return arr.astype(np.float32)
    arr = arr.astype(np.float32)
    if arr.max(initial=0) > 1.0:
        arr = arr / 255.0
    return np.clip(arr, 0, 1)


_ORIENTATION_TAG = 0x0112


def _is_16bit_colour(img: Image.Image) -> bool:
    """True for a 16-bit-per-channel RGB(A) file (PIL would decode it to 8 bits)."""
    if img.mode not in ("RGB", "RGBA"):
        return False
    tiles = getattr(img, "tile", None) or []  # set by the decoders; not in PIL's type stubs
    return any(";16" in str(getattr(tile, "args", "")) for tile in tiles)


def _read_unchanged(data: bytes) -> np.ndarray:
    """Decode at full bit depth with OpenCV; RGB(A) channel order. EXIF orientation NOT applied."""
    import cv2

    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise OSError("OpenCV could not decode the file")
    if arr.ndim == 3 and arr.shape[2] == 3:
        arr = cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)
    elif arr.ndim == 3 and arr.shape[2] == 4:
        arr = cv2.cvtColor(arr, cv2.COLOR_BGRA2RGBA)
    return arr


#: default pixel limit (width x height) of :func:`read_image`: larger files are refused before decoding
DEFAULT_MAX_PIXELS = 100_000_000


def _allow_pixels(max_pixels: int) -> None:
    """Let PIL open files up to ``max_pixels`` (its own bomb check refuses above 2x its limit); our
    check in :func:`read_image` applies the real limit with a clear reason."""
    limit = Image.MAX_IMAGE_PIXELS
    if limit is not None and max_pixels > limit:
        Image.MAX_IMAGE_PIXELS = max_pixels


def read_image(path: str | Path, grayscale: bool = False, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """Read an image as float32 in [0, 1] with its EXIF orientation applied.

    16-bit images keep their precision; RGBA is composited over black; palette images are
    expanded. Images with more than ``max_pixels`` pixels are refused from their header, before
    any decoding (a 14000x14000 PNG would need 0.6 GB as uint8 RGB, 2.4 GB as float32). Raises
    :class:`ImageReadError` naming the file on any failure.
    """
    path = Path(path)
    if not path.exists():
        raise ImageReadError(path, "file does not exist")
    _allow_pixels(max_pixels)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise ImageReadError(path, f"{type(err).__name__}: {err}") from err
    return decode_image(data, path, grayscale, max_pixels)


def decode_image(
    data: bytes, path: str | Path, grayscale: bool = False, max_pixels: int = DEFAULT_MAX_PIXELS
) -> np.ndarray:
    """:func:`read_image` on the bytes of an image file (e.g. shipped to a worker); ``path`` names
    the image in errors."""
    path = Path(path)
    _allow_pixels(max_pixels)
    try:
        with warnings.catch_warnings():  # the size is checked right below, with the file's name
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            img: Image.Image = Image.open(io.BytesIO(data))
        with img:
            w, h = img.size
            if w * h > max_pixels:
                raise ImageReadError(
                    path, f"{w}x{h} = {w * h} pixels is more than the limit of {max_pixels} (features.max_pixels)"
                )
            if _is_16bit_colour(img):
                # PIL reduces 16-bit colour to 8 bits; decode with OpenCV to keep the precision
                arr = orient_array(_read_unchanged(data), img.getexif().get(_ORIENTATION_TAG, 1))
            else:
                img.load()
                img = ImageOps.exif_transpose(img)
                mode = img.mode
                if mode in ("P", "PA", "LA", "CMYK", "YCbCr", "HSV"):
                    img = img.convert("RGBA" if "A" in mode or "transparency" in img.info else "RGB")
                arr = np.asarray(img)
    except ImageReadError:
        raise
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as err:
        raise ImageReadError(path, f"{type(err).__name__}: {err}") from err
    if arr.size == 0:
        raise ImageReadError(path, "image is empty")
    out = _to_float(arr)
    if out.ndim == 3 and out.shape[2] == 4:  # premultiply alpha: transparent -> black
        out = out[..., :3] * out[..., 3:4]
    elif out.ndim == 3 and out.shape[2] == 2:
        out = out[..., :1] * out[..., 1:2]
        out = out[..., 0]
    if grayscale:
        if out.ndim == 3:
            out = out @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    elif out.ndim == 2:
        out = np.repeat(out[..., None], 3, axis=2)
    return np.ascontiguousarray(out, dtype=np.float32)


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) after EXIF orientation, without decoding the pixels."""
    path = Path(path)
    try:
        with Image.open(path) as img:
            w, h = img.size
            orientation = img.getexif().get(_ORIENTATION_TAG, 1)
    except (UnidentifiedImageError, OSError) as err:
        raise ImageReadError(path, f"{type(err).__name__}: {err}") from err
    return (h, w) if orientation in (5, 6, 7, 8) else (w, h)


def list_images(root: str | Path, pattern: str | None = None) -> list[str]:
    """Image names (paths relative to ``root``, posix style) under ``root``, sorted."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"image folder not found: {root}")
    globs = [pattern] if pattern else ["**/*"]
    names = set()
    for g in globs:
        for p in root.glob(g):
            if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS:
                names.add(p.relative_to(root).as_posix())
    return sorted(names)
