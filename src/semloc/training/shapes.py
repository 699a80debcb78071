"""Synthetic Shapes: simple 2-D primitives with exact junction labels, generated on the fly.

Primitives (thesis §4.7.2, Fig. 9.1): lines, triangles, quadrilaterals, several polygons,
stars, checkerboards, cubes, ellipses (no corners) and pure noise (no points), drawn on a
random background (flat, blurred noise and soft blobs). Every image is a pure function of
``(seed, index)`` so a data set of any size is reproducible without storing it.

Ground truth: ``points`` (N×2 float, x y, pixel centres at integer coordinates) are polygon
vertices, line end points, star centres and tips, checkerboard grid corners and visible cube
vertices. Drawing uses OpenCV with 4 bits of sub-pixel precision, so a vertex lies exactly on
the drawn corner.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from semloc.config import field
from semloc.training.homographies import HomographyConfig, inside, sample_homography, warp_image, warp_points

PRIMITIVES = (
    "lines",
    "polygon",
    "multiple_polygons",
    "star",
    "checkerboard",
    "cube",
    "ellipses",
    "noise",
)
_SHIFT = 4
_SUB = 1 << _SHIFT


@dataclass
class ShapesConfig:
    height: int = field(120, help="image height")
    width: int = field(160, help="image width")
    primitives: list[str] = field(list(PRIMITIVES), help="primitives to draw (one per image, uniformly)")
    background_noise: bool = field(True, help="blurred-noise and blob background (False: flat)")
    blur: bool = field(True, help="final slight Gaussian blur")
    homographic: bool = field(True, help="random homographic warp of image and points")
    photometric: bool = field(True, help="random photometric changes (brightness, contrast, noise, blur, shade)")
    noise_sigma: float = field(0.0, help="extra Gaussian noise std added last (the 'noisy' evaluation set)")
    homography: HomographyConfig = field(HomographyConfig(), help="homographic augmentation ranges")


@dataclass
class ShapeSample:
    image: np.ndarray  # H×W float32 [0, 1]
    points: np.ndarray  # N×2 float32 (x, y)
    primitive: str


# -- drawing helpers ---------------------------------------------------------------------------


def _fix(pts: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(pts, np.float64) * _SUB).astype(np.int32)


def _snap(pts: np.ndarray) -> np.ndarray:
    """Coordinates as OpenCV draws them (1/16 px grid)."""
    return _fix(pts).astype(np.float64) / _SUB


def _contrasting(rng: np.random.Generator, ref: float | list[float], min_diff: float = 0.3) -> float:
    """A grey level at least ``min_diff`` away from ``ref`` (one level or several)."""
    refs = np.atleast_1d(np.asarray(ref, np.float64))
    for _ in range(50):
        c = rng.uniform(0, 1)
        if np.abs(c - refs).min() >= min_diff:
            return float(c)
    grid = np.linspace(0, 1, 21)
    return float(grid[np.argmax(np.abs(grid[:, None] - refs[None]).min(1))])


def background(rng: np.random.Generator, h: int, w: int, noisy: bool) -> np.ndarray:
    base = rng.uniform(0.1, 0.9)
    img = np.full((h, w), base, np.float32)
    if not noisy:
        return img
    noise: np.ndarray = rng.uniform(-1, 1, (h, w)).astype(np.float32)
    sigma = rng.uniform(3, 10)
    noise = np.asarray(cv2.GaussianBlur(noise, (0, 0), sigma), np.float32)  # float32 in, float32 out
    noise /= max(float(np.abs(noise).max()), 1e-6)
    img += noise * rng.uniform(0.03, 0.15)
    for _ in range(rng.integers(0, 6)):  # soft blobs: no corners
        blob: np.ndarray = np.zeros((h, w), np.float32)
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.circle(blob, c, int(rng.integers(5, max(6, min(h, w) // 3))), 1.0, -1)
        blob = cv2.GaussianBlur(blob, (0, 0), rng.uniform(4, 10))
        img += blob * rng.uniform(-0.15, 0.15)
    return np.clip(img, 0, 1)


def _ref_level(img: np.ndarray) -> float:
    return float(np.median(img))


def _polygon_vertices(rng: np.random.Generator, n: int, centre: np.ndarray, radius: float) -> np.ndarray | None:
    """A convex polygon with ``n`` vertices, interior angles in [25°, 160°], edges ≥ 8 px."""
    for _ in range(30):
        angles = np.sort(rng.uniform(0, 2 * np.pi, n))
        radii = radius * rng.uniform(0.6, 1.0, n)
        pts = centre + np.stack([np.cos(angles), np.sin(angles)], -1) * radii[:, None]
        pts = _snap(pts)
        if _valid_convex(pts):
            return pts
    return None


def interior_angles(pts: np.ndarray) -> np.ndarray:
    """Interior angle (degrees) at each vertex of a closed polygon (any orientation)."""
    prev = np.roll(pts, 1, 0) - pts
    nxt = np.roll(pts, -1, 0) - pts
    cos = (prev * nxt).sum(1) / (np.linalg.norm(prev, axis=1) * np.linalg.norm(nxt, axis=1) + 1e-12)
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def _valid_convex(pts: np.ndarray, min_angle: float = 25.0, max_angle: float = 160.0, min_edge: float = 8.0) -> bool:
    edges = np.roll(pts, -1, 0) - pts
    if np.linalg.norm(edges, axis=1).min() < min_edge:
        return False
    cross = edges[:, 0] * np.roll(edges, -1, 0)[:, 1] - edges[:, 1] * np.roll(edges, -1, 0)[:, 0]
    if not (np.all(cross > 0) or np.all(cross < 0)):
        return False
    ang = interior_angles(pts)
    return bool(ang.min() >= min_angle and ang.max() <= max_angle)


_SUPERSAMPLE = 4


def _fill(img: np.ndarray, pts: np.ndarray, colour: float) -> None:
    """Fill a polygon with exact area coverage: rasterised at 4× resolution and area-averaged.

    (OpenCV's own fill on float images is not anti-aliased and grows the shape by about half a
    pixel, which would move acute corners by a pixel or more.)
    """
    h, w = img.shape
    x0, y0 = (np.floor(pts.min(0)).astype(int) - 1).clip(0)
    x1, y1 = np.minimum(np.ceil(pts.max(0)).astype(int) + 2, [w, h])
    if x1 <= x0 or y1 <= y0:
        return
    s = _SUPERSAMPLE
    # pixel centre x of the crop ↔ sub-pixel centre s·(x − x0) + (s − 1)/2
    hi = (pts - np.array([x0, y0])) * s + (s - 1) / 2
    mask = np.zeros(((y1 - y0) * s, (x1 - x0) * s), np.float32)
    cv2.fillPoly(mask, [_fix(hi)], 1.0, shift=_SHIFT)
    cover = cv2.resize(mask, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
    region = img[y0:y1, x0:x1]
    region[:] = region * (1 - cover) + colour * cover


def _segments_intersect(p: np.ndarray, q: np.ndarray, margin: float = 4.0) -> bool:
    """Whether segments p (2×2) and q (2×2) come closer than ``margin`` px."""

    def point_seg(a, b, c):
        ab = b - a
        t = np.clip(np.dot(c - a, ab) / max(np.dot(ab, ab), 1e-12), 0, 1)
        return np.linalg.norm(a + t * ab - c)

    def ccw(a, b, c):
        return (c[1] - a[1]) * (b[0] - a[0]) - (b[1] - a[1]) * (c[0] - a[0])

    crosses = (ccw(p[0], q[0], q[1]) * ccw(p[1], q[0], q[1]) < 0) and (
        ccw(p[0], p[1], q[0]) * ccw(p[0], p[1], q[1]) < 0
    )
    if crosses:
        return True
    d = min(
        point_seg(q[0], q[1], p[0]),
        point_seg(q[0], q[1], p[1]),
        point_seg(p[0], p[1], q[0]),
        point_seg(p[0], p[1], q[1]),
    )
    return d < margin


# -- primitives --------------------------------------------------------------------------------


def draw_lines(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    h, w = img.shape
    ref = _ref_level(img)
    segs: list[np.ndarray] = []
    for _ in range(int(rng.integers(1, 6)) * 5):
        if len(segs) >= 5:
            break
        p0 = rng.uniform([4, 4], [w - 5, h - 5])
        ang = rng.uniform(0, 2 * np.pi)
        length = rng.uniform(15, max(16, 0.6 * max(h, w)))
        p1 = p0 + length * np.array([np.cos(ang), np.sin(ang)])
        seg = _snap(np.stack([p0, p1]))
        if not inside(seg, w, h, 4).all() or any(_segments_intersect(seg, s) for s in segs):
            continue
        segs.append(seg)
        thickness = int(rng.integers(1, 4))
        cv2.line(img, tuple(_fix(seg[0])), tuple(_fix(seg[1])), _contrasting(rng, ref), thickness, cv2.LINE_AA, _SHIFT)
    return np.concatenate(segs) if segs else np.zeros((0, 2))


def draw_polygon(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    h, w = img.shape
    n = int(rng.integers(3, 5))
    radius = rng.uniform(0.2, 0.45) * min(h, w)
    centre = rng.uniform([radius, radius], [w - 1 - radius, h - 1 - radius])
    pts = _polygon_vertices(rng, n, centre, radius)
    if pts is None:
        return np.zeros((0, 2))
    _fill(img, pts, _contrasting(rng, _ref_level(img)))
    return pts


def draw_multiple_polygons(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    h, w = img.shape
    occupied = np.zeros((h, w), np.uint8)
    ref = _ref_level(img)
    points: list[np.ndarray] = []
    for _ in range(int(rng.integers(2, 6)) * 4):
        if len(points) >= 5:
            break
        n = int(rng.integers(3, 5))
        radius = rng.uniform(0.1, 0.25) * min(h, w)
        centre = rng.uniform([radius, radius], [w - 1 - radius, h - 1 - radius])
        pts = _polygon_vertices(rng, n, centre, radius)
        if pts is None:
            continue
        mask: np.ndarray = np.zeros((h, w), np.uint8)
        cv2.fillPoly(mask, [_fix(pts)], 1, shift=_SHIFT)
        mask = np.asarray(cv2.dilate(mask, np.ones((7, 7), np.uint8)), np.uint8)  # uint8 in, uint8 out
        if (mask & occupied).any():
            continue
        occupied |= mask
        _fill(img, pts, _contrasting(rng, ref))
        points.append(pts)
    return np.concatenate(points) if points else np.zeros((0, 2))


def draw_star(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    h, w = img.shape
    radius = rng.uniform(0.25, 0.45) * min(h, w)
    centre = _snap(rng.uniform([radius, radius], [w - 1 - radius, h - 1 - radius]))
    n = int(rng.integers(3, 6))
    for _ in range(30):  # rays at least 30° apart
        angles = np.sort(rng.uniform(0, 2 * np.pi, n))
        gaps = np.diff(np.concatenate([angles, angles[:1] + 2 * np.pi]))
        if gaps.min() >= np.deg2rad(30):
            break
    else:
        angles = np.arange(n) * 2 * np.pi / n + rng.uniform(0, 2 * np.pi)
    tips = _snap(centre + np.stack([np.cos(angles), np.sin(angles)], -1) * (radius * rng.uniform(0.5, 1.0, n))[:, None])
    colour = _contrasting(rng, _ref_level(img))
    thickness = int(rng.integers(1, 4))
    for tip in tips:
        cv2.line(img, tuple(_fix(centre)), tuple(_fix(tip)), colour, thickness, cv2.LINE_AA, _SHIFT)
    return np.concatenate([centre[None], tips])


def draw_checkerboard(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A board of alternating cells, warped by a random perspective; points: all grid corners."""
    h, w = img.shape
    rows, cols = int(rng.integers(2, 6)), int(rng.integers(2, 6))
    cell = float(rng.uniform(0.5, 0.8) * min(h / rows, w / cols))
    board_w, board_h = cols * cell, rows * cell
    ref = _ref_level(img)
    c0 = _contrasting(rng, ref, 0.25)
    c1 = _contrasting(rng, [ref, c0], 0.25)
    # perspective map from the flat board to the image
    flat = np.array([[0, 0], [board_w, 0], [board_w, board_h], [0, board_h]])
    centre = np.array([w / 2, h / 2]) + rng.uniform(-0.15, 0.15, 2) * np.array([w, h])
    target = flat - flat.mean(0) + centre + rng.uniform(-0.12, 0.12, (4, 2)) * np.array([board_w, board_h])
    ang = rng.uniform(-np.pi / 6, np.pi / 6)
    rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    target = (target - centre) @ rot.T + centre
    H = cv2.getPerspectiveTransform(flat.astype(np.float32), target.astype(np.float32))
    gx, gy = np.meshgrid(np.arange(cols + 1) * cell, np.arange(rows + 1) * cell)
    grid = warp_points(H, np.stack([gx.ravel(), gy.ravel()], -1)).reshape(rows + 1, cols + 1, 2)
    grid = _snap(grid)
    if not inside(grid.reshape(-1, 2), w, h, 2).all():
        return np.zeros((0, 2))
    for i in range(rows):
        for j in range(cols):
            quad = np.stack([grid[i, j], grid[i, j + 1], grid[i + 1, j + 1], grid[i + 1, j]])
            _fill(img, quad, c0 if (i + j) % 2 == 0 else c1)
    return grid.reshape(-1, 2)


# vertex index = 4x + 2y + z; faces listed in ring order
_CUBE_FACES = ((0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5))


def draw_cube(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """An orthographically projected, randomly rotated cube; its visible faces in three shades."""
    h, w = img.shape
    size = rng.uniform(0.3, 0.5) * min(h, w) / np.sqrt(3)
    verts = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], np.float64) - 0.5
    verts *= size * rng.uniform(0.7, 1.3, 3)
    # rotation from random Euler angles with every face tilted away from edge-on
    a, b, c = rng.uniform(np.deg2rad(20), np.deg2rad(70), 3) * rng.choice([-1, 1], 3)
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    rv = verts @ (rz @ ry @ rx).T
    centre = rng.uniform([0.35 * w, 0.35 * h], [0.65 * w, 0.65 * h])
    proj = _snap(rv[:, :2] + centre)
    if not inside(proj, w, h, 2).all():
        return np.zeros((0, 2))
    ref = _ref_level(img)
    visible: set[int] = set()
    colours: list[float] = []
    for face in _CUBE_FACES:
        p = rv[list(face)]
        normal = np.cross(p[1] - p[0], p[2] - p[0])
        outward = np.dot(normal, p.mean(0))
        facing = normal[2] * np.sign(outward) < 0  # normal points to the viewer (−z)
        if not facing:
            continue
        colour = _contrasting(rng, [ref, *colours], 0.2)
        colours.append(colour)
        _fill(img, proj[list(face)], colour)
        visible.update(face)
    return proj[sorted(visible)]


def draw_ellipses(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    h, w = img.shape
    ref = _ref_level(img)
    for _ in range(int(rng.integers(1, 5))):
        axes = (int(rng.integers(5, max(6, w // 4))), int(rng.integers(5, max(6, h // 4))))
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.ellipse(img, centre, axes, float(rng.uniform(0, 180)), 0, 360, _contrasting(rng, ref), -1, cv2.LINE_AA)
    return np.zeros((0, 2))


def draw_noise(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    img[:] = np.clip(rng.normal(rng.uniform(0.3, 0.7), rng.uniform(0.05, 0.25), img.shape), 0, 1)
    img[:] = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.5, 1.5))
    return np.zeros((0, 2))


DRAWERS = {
    "lines": draw_lines,
    "polygon": draw_polygon,
    "multiple_polygons": draw_multiple_polygons,
    "star": draw_star,
    "checkerboard": draw_checkerboard,
    "cube": draw_cube,
    "ellipses": draw_ellipses,
    "noise": draw_noise,
}


# -- augmentation ------------------------------------------------------------------------------


def photometric_augment(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Random subset of: brightness, contrast, Gaussian noise, speckle, additive shade, motion blur."""
    out: np.ndarray = img.astype(np.float32)
    h, w = out.shape
    if rng.random() < 0.5:
        out = out + rng.uniform(-0.2, 0.2)
    if rng.random() < 0.5:
        out = (out - out.mean()) * rng.uniform(0.5, 1.5) + out.mean()
    if rng.random() < 0.5:
        out = out + rng.normal(0, rng.uniform(0, 0.04), out.shape)
    if rng.random() < 0.3:
        speckle = rng.random(out.shape)
        p = rng.uniform(0, 0.01)
        out = np.where(speckle < p, 0.0, np.where(speckle > 1 - p, 1.0, out))
    if rng.random() < 0.3:
        shade: np.ndarray = np.zeros((h, w), np.float32)
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.integers(10, w)), int(rng.integers(10, h)))
        cv2.ellipse(shade, c, axes, float(rng.uniform(0, 180)), 0, 360, 1.0, -1)
        shade = cv2.GaussianBlur(shade, (0, 0), rng.uniform(10, 30))
        out = out * (1 - rng.uniform(0.2, 0.6) * shade)
    if rng.random() < 0.2:
        k = int(rng.integers(1, 4)) * 2 + 1
        kernel = np.zeros((k, k), np.float32)
        if rng.random() < 0.5:
            kernel[k // 2, :] = 1.0
        else:
            kernel[:, k // 2] = 1.0
        out = cv2.filter2D(out, -1, kernel / k)
    return np.clip(out, 0, 1).astype(np.float32)


def generate(conf: ShapesConfig, rng: np.random.Generator) -> ShapeSample:
    """One Synthetic Shapes image with its junction points."""
    h, w = conf.height, conf.width
    primitive = str(rng.choice(conf.primitives))
    img = background(rng, h, w, conf.background_noise)
    pts = np.asarray(DRAWERS[primitive](img, rng), np.float64).reshape(-1, 2)
    if conf.blur:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 0.8))
    if conf.homographic:
        H = sample_homography(rng, w, h, conf.homography)
        img = cv2.warpPerspective(img, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        pts = warp_points(H, pts)
    if conf.photometric:
        img = photometric_augment(img, rng)
    if conf.noise_sigma > 0:
        img = np.clip(img + rng.normal(0, conf.noise_sigma, img.shape), 0, 1)
    pts = pts[inside(pts, w, h)] if len(pts) else pts
    return ShapeSample(np.ascontiguousarray(img, np.float32), pts.astype(np.float32), primitive)


def sample_at(conf: ShapesConfig, seed: int, index: int) -> ShapeSample:
    """The ``index``-th image of the data set ``seed`` (independent of every other index)."""
    return generate(conf, np.random.default_rng([seed, index]))


# -- labels ------------------------------------------------------------------------------------


def points_to_cells(points: np.ndarray, height: int, width: int, rng: np.random.Generator | None = None) -> np.ndarray:
    """Hc×Wc int64 cell labels: index (y%8)·8 + x%8 of one point in the cell, or 64 (dustbin).

    With several points in one cell a random one is kept (``rng``) or the first.
    """
    cell = 8
    hc, wc = height // cell, width // cell
    labels = np.full((hc, wc), cell * cell, np.int64)
    if len(points) == 0:
        return labels
    ij = np.round(points).astype(np.int64)
    ok = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < wc * cell) & (ij[:, 1] < hc * cell)
    ij = ij[ok]
    order = rng.permutation(len(ij)) if rng is not None else np.arange(len(ij))[::-1]
    for x, y in ij[order]:
        labels[y // cell, x // cell] = (y % cell) * cell + (x % cell)
    return labels


def points_to_map(points: np.ndarray, height: int, width: int) -> np.ndarray:
    """H×W binary map of the rounded points."""
    out = np.zeros((height, width), np.float32)
    if len(points):
        ij = np.round(points).astype(np.int64)
        ok = inside(ij, width, height)
        out[ij[ok, 1], ij[ok, 0]] = 1.0
    return out


__all__ = [
    "PRIMITIVES",
    "ShapesConfig",
    "ShapeSample",
    "generate",
    "sample_at",
    "photometric_augment",
    "points_to_cells",
    "points_to_map",
    "interior_angles",
    "warp_image",
]
