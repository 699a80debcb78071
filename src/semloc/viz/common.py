"""What every semloc.viz picture shares: Agg figures (never a display), image loading, colours, saving.

Figures are :class:`matplotlib.figure.Figure` objects with an Agg canvas of their own: they do not
touch pyplot's global state or backend, so they work in scripts, servers and notebooks alike (a
notebook shows a returned figure as a PNG).
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from semloc.errors import SemlocError

#: match and keypoint colours (RGB 0..255), the same in every picture (report, web page, CLI)
INLIER = (40, 200, 60)
OUTLIER = (220, 50, 50)
UNKNOWN = (60, 120, 230)  # a match whose inlier status is unknown
DYNAMIC = (230, 0, 230)  # a keypoint on a dynamic object (human / vehicle)
KEYPOINT = (255, 215, 0)
CAMERA = (30, 90, 200)
QUERY = (220, 30, 30)
#: the longest side an image is drawn at (keypoints keep their original pixel coordinates)
DEFAULT_MAX_SIDE = 640


class VizError(SemlocError, ValueError):
    """Input a picture cannot be drawn from (an unreadable image, mismatched arrays); one line."""


def rgb(color: tuple[int, int, int]) -> tuple[float, float, float]:
    """An 0..255 RGB triple as matplotlib's 0..1."""
    return (color[0] / 255.0, color[1] / 255.0, color[2] / 255.0)


def new_figure(width: float, height: float, dpi: int = 100) -> Figure:
    """A figure (inches) on its own Agg canvas."""
    fig = Figure(figsize=(width, height), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def load_image(image: Any, max_side: int | None = DEFAULT_MAX_SIDE) -> tuple[np.ndarray, tuple[int, int]]:
    """(uint8 H×W×3 RGB for drawing, (width, height) of the full image) of a path or an array.

    A path is read with :func:`semloc.io.images.read_image` (EXIF orientation applied, as the
    features were extracted); an array may be H×W, H×W×3 or H×W×4, uint8 or float in [0, 1]. The
    returned pixels are downscaled to ``max_side``; the size is the full image's, the frame the
    keypoints are in.
    """
    if isinstance(image, str | Path):
        from semloc.io.images import read_image

        path = Path(image)
        if not path.is_file():
            raise VizError(f"image not found: {path}")
        arr = read_image(path)
    elif isinstance(image, np.ndarray):
        arr = image
    else:
        raise VizError(f"expected an image path or an array, got {type(image).__name__}")
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4) or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise VizError(f"expected an H×W×3 image, got an array of shape {arr.shape}")
    arr = arr[..., :3]
    if arr.dtype != np.uint8:
        arr = (np.clip(arr.astype(np.float32), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    h, w = arr.shape[:2]
    if max_side and max(h, w) > max_side:
        import cv2

        scale = max_side / max(h, w)
        arr = cv2.resize(arr, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(arr), (int(w), int(h))


def extent(size: tuple[int, int], dx: float = 0.0) -> tuple[float, float, float, float]:
    """The imshow extent that puts an image of ``size`` (w, h) in its own pixel frame (centres at
    integer coordinates), shifted right by ``dx``: keypoints are drawn in original pixels whatever
    resolution the image is shown at."""
    w, h = size
    return (dx - 0.5, dx + w - 0.5, h - 0.5, -0.5)


def bare_axes(ax: Any) -> None:
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_visible(False)


def figure_to_array(fig: Figure) -> np.ndarray:
    """The figure rendered as uint8 H×W×3 RGB (at its own size and dpi)."""
    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def figure_png(fig: Figure, dpi: int | None = None) -> bytes:
    """The figure as PNG bytes (trimmed to its content)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi or fig.dpi, bbox_inches="tight")
    return buf.getvalue()


def save_figure(fig: Figure, path: str | Path, dpi: int | None = None) -> Path:
    """Write the figure as an image file (format from the suffix, PNG by default) and return its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi or fig.dpi, bbox_inches="tight")
    return path
