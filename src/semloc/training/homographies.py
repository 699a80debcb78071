"""Random homographies and warping helpers shared by augmentation, homographic adaptation and
SuperPoint pair generation.

Convention: ``H`` maps pixel coordinates of the source image to the warped image
(``x_warped ~ H @ x_src``, pixel centres at integer coordinates), and
``cv2.warpPerspective(src, H, (w, h))`` produces the warped image.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from semloc.config import field


@dataclass
class HomographyConfig:
    """Ranges of the random homographies (thesis §4.7.3; values in the spirit of the paper)."""

    patch_ratio: float = field(0.85, help="side of the source patch before zooming, share of the image")
    scale: tuple[float, float] = field((0.8, 1.2), help="range of the zoom factor")
    rotation_deg: float = field(25.0, help="maximum in-plane rotation in degrees")
    perspective: float = field(0.2, help="maximum corner displacement for perspective, share of the size")
    translation: float = field(1.0, help="share of the free room used for translation (0..1)")
    allow_border: bool = field(False, help="allow the warped image to show regions outside the source")


def _corners(w: int, h: int) -> np.ndarray:
    return np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)


def sample_homography(
    rng: np.random.Generator, width: int, height: int, conf: HomographyConfig | None = None, tries: int = 50
) -> np.ndarray:
    """A random homography whose warped image sees only the source image (unless ``allow_border``).

    Built as the map from a random quadrilateral inside the source (zoomed, rotated, perspective-
    jittered and shifted) onto the output frame.
    """
    conf = conf or HomographyConfig()
    dst = _corners(width, height)
    centre = dst.mean(0)
    for attempt in range(tries):
        shrink = 1.0 - attempt / tries  # fall back to milder warps when a sample does not fit
        s = 1.0 / rng.uniform(*conf.scale)
        a = np.deg2rad(rng.uniform(-conf.rotation_deg, conf.rotation_deg) * shrink)
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        quad = (dst - centre) * conf.patch_ratio * s
        jitter = rng.uniform(-conf.perspective, conf.perspective, size=(4, 2)) * np.array([width, height]) * 0.5
        quad = (quad + jitter * shrink) @ rot.T + centre
        lo, hi = quad.min(0), quad.max(0)
        room_lo, room_hi = -lo, np.array([width - 1, height - 1]) - hi
        if conf.allow_border:
            shift = rng.uniform(-0.1, 0.1, 2) * np.array([width, height]) * conf.translation
        else:
            if np.any(room_lo > room_hi):
                continue
            shift = rng.uniform(room_lo, room_hi) * conf.translation
        src = quad + shift
        if not conf.allow_border and (
            src.min() < -1e-6 or np.any(src.max(0) > np.array([width - 1, height - 1]) + 1e-6)
        ):
            continue
        if cv2.contourArea(src.astype(np.float32)) < 0.1 * width * height:
            continue
        return cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32)).astype(np.float64)
    return np.eye(3)


def warp_points(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply ``H`` to N×2 points."""
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    if len(pts) == 0:
        return pts
    ph = np.concatenate([pts, np.ones((len(pts), 1))], 1) @ H.T
    return ph[:, :2] / ph[:, 2:3]


def inside(pts: np.ndarray, width: int, height: int, border: float = 0.0) -> np.ndarray:
    """Mask of points within the image (pixel centres, ``border`` px margin)."""
    pts = np.asarray(pts).reshape(-1, 2)
    return (
        (pts[:, 0] >= border)
        & (pts[:, 1] >= border)
        & (pts[:, 0] <= width - 1 - border)
        & (pts[:, 1] <= height - 1 - border)
    )


def warp_image(img: np.ndarray, H: np.ndarray, size: tuple[int, int], nearest: bool = False) -> np.ndarray:
    """Warp ``img`` by ``H`` into an image of ``size`` (w, h); outside → 0."""
    flags = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.warpPerspective(img, H, size, flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
