"""EXIF of photos: orientation and the intrinsics a photo's EXIF implies (Pillow only).

Orientation: the pixels semloc works on are always the *displayed* (upright) image, i.e. EXIF
orientation applied (:func:`semloc.io.images.read_image`, :func:`decode_image`); image sizes,
cameras and keypoints refer to that upright image.

Focal length from EXIF (:func:`focal_from_exif`), first rule that applies:

1. ``FocalLengthIn35mmFilm`` (tag 0xA405): the focal length a 36×24 mm frame would need for the same
   field of view, defined on the diagonal (CIPA DC-008): ``f_px = f35 / 43.27 mm × diagonal_px``.
2. ``FocalLength`` (0x920A) with ``FocalPlaneXResolution`` / ``FocalPlaneResolutionUnit``
   (0xA20E / 0xA210, sensor pixels per inch/cm/mm): ``f_px = f_mm × px_per_mm × (image width /
   the width the focal-plane resolution refers to)``; that width is ``PixelXDimension`` (0xA002) when
   present, else the image's own width (orientation-aware).
3. Nothing usable: no EXIF camera (the caller falls back to a default field of view).

The principal point is the image centre and there is no distortion (``SIMPLE_RADIAL`` with k = 0).
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from semloc.errors import SemlocError
from semloc.geometry import Camera

ORIENTATION_TAG = 0x0112
EXIF_IFD = 0x8769
FOCAL_LENGTH = 0x920A
FOCAL_35MM = 0xA405
FOCAL_PLANE_X_RES = 0xA20E
FOCAL_PLANE_UNIT = 0xA210
PIXEL_X_DIMENSION = 0xA002
PIXEL_Y_DIMENSION = 0xA003
#: diagonal of a 36×24 mm frame (mm)
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)
#: focal-plane resolution units (EXIF 0xA210) in millimetres
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}
#: default focal length when nothing is known: this factor × the longest side (COLMAP's prior;
#: a horizontal field of view of about 45° across the longest side)
DEFAULT_FOCAL_FACTOR = 1.2


class ImageDecodeError(SemlocError, ValueError):
    """Bytes or a file are not a decodable image; the message says why."""


@dataclass(frozen=True)
class ExifInfo:
    """The EXIF fields semloc uses (None when absent)."""

    orientation: int = 1
    focal_mm: float | None = None
    focal_35mm: float | None = None
    focal_plane_px_per_mm: float | None = None
    pixel_x_dimension: int | None = None
    pixel_y_dimension: int | None = None
    make: str = ""
    model: str = ""


def _number(value: object) -> float | None:
    try:
        out = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return out if math.isfinite(out) and out > 0 else None


def exif_info(img: Image.Image) -> ExifInfo:
    """The EXIF fields of an opened Pillow image."""
    exif = img.getexif()
    sub = exif.get_ifd(EXIF_IFD)
    orientation = int(exif.get(ORIENTATION_TAG, 1) or 1)
    fp_res = _number(sub.get(FOCAL_PLANE_X_RES))
    unit = _UNIT_MM.get(int(sub.get(FOCAL_PLANE_UNIT, 2) or 2))
    px_per_mm = fp_res / unit if (fp_res is not None and unit) else None
    px_x, px_y = _number(sub.get(PIXEL_X_DIMENSION)), _number(sub.get(PIXEL_Y_DIMENSION))
    return ExifInfo(
        orientation=orientation if 1 <= orientation <= 8 else 1,
        focal_mm=_number(sub.get(FOCAL_LENGTH)),
        focal_35mm=_number(sub.get(FOCAL_35MM)),
        focal_plane_px_per_mm=px_per_mm,
        pixel_x_dimension=int(px_x) if px_x else None,
        pixel_y_dimension=int(px_y) if px_y else None,
        make=str(exif.get(0x010F, "") or "").strip("\x00 "),
        model=str(exif.get(0x0110, "") or "").strip("\x00 "),
    )


def read_exif(source: str | Path | bytes) -> ExifInfo:
    """EXIF fields of an image file or of encoded image bytes (no pixel decoding)."""
    try:
        with Image.open(io.BytesIO(source) if isinstance(source, bytes) else source) as img:
            return exif_info(img)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        where = "image bytes" if isinstance(source, bytes) else str(source)
        raise ImageDecodeError(f"cannot read {where}: {type(err).__name__}: {err}") from None


def swaps_axes(orientation: int) -> bool:
    """Whether an EXIF orientation turns the stored image by 90° (width and height swap)."""
    return orientation in (5, 6, 7, 8)


def focal_from_exif(info: ExifInfo, width: int, height: int) -> tuple[float, str] | None:
    """``(focal length in pixels, rule)`` for an upright image of ``width``×``height`` (see module doc)."""
    if info.focal_35mm:
        return info.focal_35mm / FULL_FRAME_DIAGONAL_MM * math.hypot(width, height), "35mm-equivalent"
    if info.focal_mm and info.focal_plane_px_per_mm:
        # the focal-plane resolution refers to the stored (unrotated) frame of PixelXDimension pixels
        stored_w = height if swaps_axes(info.orientation) else width
        ref_w = info.pixel_x_dimension or stored_w
        return info.focal_mm * info.focal_plane_px_per_mm * stored_w / ref_w, "focal-length+sensor"
    return None


def centred_camera(focal: float, width: int, height: int) -> Camera:
    """SIMPLE_RADIAL camera with principal point at the centre and no distortion (COLMAP convention)."""
    return Camera("SIMPLE_RADIAL", width, height, np.array([float(focal), width / 2.0, height / 2.0, 0.0]))


def default_camera(width: int, height: int) -> Camera:
    """The camera assumed without EXIF or given intrinsics: focal = 1.2 × the longest side."""
    return centred_camera(DEFAULT_FOCAL_FACTOR * max(width, height), width, height)


def exif_camera(info: ExifInfo, width: int, height: int) -> tuple[Camera, str] | None:
    """``(camera, rule)`` from EXIF for the upright image size, or None without usable EXIF."""
    focal = focal_from_exif(info, width, height)
    if focal is None:
        return None
    return centred_camera(focal[0], width, height), focal[1]


def orient_array(arr: np.ndarray, orientation: int) -> np.ndarray:
    """Apply an EXIF orientation (1–8) to stored H×W(×C) pixels → the upright image."""
    ops = {
        2: lambda a: a[:, ::-1],
        3: lambda a: a[::-1, ::-1],
        4: lambda a: a[::-1],
        5: lambda a: a.swapaxes(0, 1),
        6: lambda a: np.rot90(a, -1),
        7: lambda a: a[::-1, ::-1].swapaxes(0, 1),
        8: lambda a: np.rot90(a, 1),
    }
    op = ops.get(int(orientation))
    return np.ascontiguousarray(op(arr)) if op else arr


def decode_image(data: bytes, max_pixels: int = 100_000_000) -> tuple[np.ndarray, ExifInfo]:
    """Encoded image bytes → (upright H×W×3 uint8 RGB, EXIF fields). Raises :class:`ImageDecodeError`
    with a one-line reason for non-images, truncated files and images beyond ``max_pixels``."""
    if not data:
        raise ImageDecodeError("empty upload: no image bytes")
    try:
        with Image.open(io.BytesIO(data)) as img:
            w, h = img.size
            if w * h > max_pixels:
                raise ImageDecodeError(f"image of {w}x{h} pixels is larger than the limit of {max_pixels} pixels")
            info = exif_info(img)
            img.load()
            upright = ImageOps.exif_transpose(img)
            rgb = upright.convert("RGB")
            arr = np.asarray(rgb, dtype=np.uint8).copy()
    except ImageDecodeError:
        raise
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as err:
        raise ImageDecodeError(f"not a decodable image ({type(err).__name__}: {err})") from None
    return arr, info
