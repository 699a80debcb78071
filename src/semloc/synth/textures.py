"""Procedural textures (numpy + OpenCV) and scikit-image's bundled photos as posters and adverts.

Every generator takes a ``numpy.random.Generator`` and returns an sRGB ``uint8`` H×W×3 image;
sizes follow a texture density in pixels per metre so that detail survives at street distance.
:class:`TextureBank` holds the city's textures and derives the autumn and winter variants lazily.
"""

from __future__ import annotations

import functools
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

#: scikit-image photos used as posters, shop-window displays and bus adverts (all ship with the package)
PHOTO_NAMES = (
    "astronaut",
    "coffee",
    "chelsea",
    "rocket",
    "hubble_deep_field",
    "immunohistochemistry",
    "colorwheel",
    "camera",
    "coins",
    "moon",
    "clock",
    "page",
    "text",
    "brick",
    "stereo_motorcycle",
    "retina",
)
SHOP_WORDS = (
    "CAFE",
    "BAKERY",
    "APOTHEKE",
    "BOOKS",
    "PIZZA",
    "HOTEL",
    "BANK",
    "SHOES",
    "MARKET",
    "KEBAB",
    "FLOWERS",
    "OPTIK",
    "BAR",
    "DELI",
    "SALON",
    "SUSHI",
    "KIOSK",
    "TABAK",
    "BIKES",
    "PHOTO",
    "MODE",
    "GELATO",
    "BISTRO",
)
WALL_COLOURS = (
    (0.86, 0.80, 0.68),
    (0.78, 0.66, 0.50),
    (0.70, 0.70, 0.68),
    (0.62, 0.36, 0.28),
    (0.92, 0.90, 0.85),
    (0.74, 0.80, 0.78),
    (0.85, 0.72, 0.62),
    (0.55, 0.52, 0.50),
    (0.80, 0.75, 0.55),
    (0.66, 0.58, 0.66),
    (0.50, 0.42, 0.36),
    (0.88, 0.84, 0.76),
)


def stable_seed(*parts: object) -> int:
    """A platform-independent 32-bit seed from strings/ints (``hash()`` is salted per process)."""
    return zlib.crc32("/".join(str(p) for p in parts).encode())


def fbm(rng: np.random.Generator, h: int, w: int, cell: float = 32, octaves: int = 4, gain: float = 0.5) -> np.ndarray:
    """Fractal value noise in [0, 1] (float32): ``octaves`` layers of bicubically upsampled random grids."""
    out = np.zeros((max(h, 0), max(w, 0)), np.float32)
    if out.size == 0:
        return out
    amp, total = 1.0, 0.0
    for _ in range(octaves):
        gh, gw = int(h / cell) + 3, int(w / cell) + 3
        grid = rng.random((gh, gw), dtype=np.float32)
        big = cv2.resize(grid, (max(int(gw * cell), w), max(int(gh * cell), h)), interpolation=cv2.INTER_CUBIC)
        out += amp * big[:h, :w]
        total += amp
        amp *= gain
        cell = max(cell / 2, 1.0)
    out /= total
    lo, hi = float(out.min()), float(out.max())
    return (out - lo) / max(hi - lo, 1e-6)


def to_uint8(img: np.ndarray) -> np.ndarray:
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


def grain(rng: np.random.Generator, h: int, w: int, amount: float, blur: float = 0.7) -> np.ndarray:
    g: np.ndarray = rng.standard_normal((h, w)).astype(np.float32)
    if blur > 0:
        g = cv2.GaussianBlur(g, (0, 0), blur)
    return g * amount / max(float(g.std()), 1e-6)


def colour_field(base, h: int, w: int, variation: np.ndarray, amount: float) -> np.ndarray:
    """A base colour modulated by a [0,1] field (brightness) → H×W×3 float."""
    base = np.asarray(base, np.float32)
    return base[None, None, :] * (1.0 + amount * (variation[..., None] - 0.5) * 2.0)


@functools.cache
def photo(name: str) -> np.ndarray:
    """A bundled scikit-image photo as float32 RGB in [0, 1], at most 512 px wide (cached; do not modify)."""
    from skimage import data

    img = getattr(data, name)()
    if isinstance(img, tuple):  # stereo pairs
        img = img[0]
    img = np.asarray(img)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    img = img[..., :3]
    img = img.astype(np.float32) / 255.0 if img.dtype == np.uint8 else img.astype(np.float32)
    if img.shape[1] > 512:
        img = cv2.resize(img, (512, int(img.shape[0] * 512 / img.shape[1])), interpolation=cv2.INTER_AREA)
    img.setflags(write=False)
    return img


def paste(dst: np.ndarray, src: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> None:
    """Resize ``src`` into the rectangle [x0, x1) × [y0, y1) of ``dst`` (clipped to the image)."""
    h, w = dst.shape[:2]
    x0c, y0c, x1c, y1c = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x1c - x0c < 2 or y1c - y0c < 2 or x1 - x0 < 2 or y1 - y0 < 2:
        return
    img = cv2.resize(src, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
    dst[y0c:y1c, x0c:x1c] = img[y0c - y0 : y1c - y0, x0c - x0 : x1c - x0]


def put_text(img: np.ndarray, text: str, org: tuple[int, int], scale: float, colour, thickness: int) -> None:
    """Anti-aliased text on a float image (OpenCV draws text on 8-bit images only: draw a mask, blend)."""
    mask = np.zeros(img.shape[:2], np.uint8)
    cv2.putText(mask, text, org, cv2.FONT_HERSHEY_DUPLEX, scale, 255, thickness, cv2.LINE_AA)
    a = (mask.astype(np.float32) / 255.0)[..., None]
    img[:] = img * (1 - a) + np.asarray(colour, np.float32) * a


def text_block(text: str, w: int, h: int, fg, bg, thickness: int | None = None) -> np.ndarray:
    """A sign: ``text`` centred on a coloured panel, scaled to fit w×h."""
    img = np.empty((h, w, 3), np.float32)
    img[:] = bg
    font = cv2.FONT_HERSHEY_DUPLEX
    th = thickness or max(1, h // 12)
    (tw, tht), _ = cv2.getTextSize(text, font, 1.0, th)
    scale = min(0.85 * w / max(tw, 1), 0.7 * h / max(tht, 1))
    th = max(1, int(th * scale * 0.8))
    (tw, tht), _ = cv2.getTextSize(text, font, scale, th)
    org = ((w - tw) // 2, (h + tht) // 2)
    put_text(img, text, org, scale, fg, th)
    return img


# -- facades --------------------------------------------------------------------------------------


@dataclass
class FacadeLayout:
    """Where a facade's windows are (metres from the bottom-left), for balconies and lit windows."""

    windows: list[tuple[float, float, float, float]] = field(default_factory=list)  # x0, z0, x1, z1
    balcony_rows: list[int] = field(default_factory=list)


def _wall(rng: np.random.Generator, h: int, w: int, density: float, colour) -> np.ndarray:
    style = rng.choice(["plaster", "plaster", "brick", "stone", "panel"])
    base = colour_field(colour, h, w, fbm(rng, h, w, cell=density * 1.5, octaves=4), 0.12)
    if style == "brick":
        bh, bw = max(int(0.075 * density * 1.6), 3), max(int(0.25 * density * 1.6), 6)
        ys, xs = np.ogrid[0:h, 0:w]
        row = ys // bh
        shift = (row % 2) * (bw // 2)
        mortar = ((ys % bh) == 0) | (((xs + shift) % bw) == 0)
        brick_id = row * 10007 + (xs + shift) // bw
        tint = (np.sin(brick_id * 12.9898) * 43758.5453) % 1.0
        base = base * (0.85 + 0.3 * tint[..., None].astype(np.float32))
        base[mortar] = base[mortar] * 0.55 + 0.35
    elif style == "stone":
        bh, bw = max(int(0.45 * density), 4), max(int(0.9 * density), 8)
        ys, xs = np.ogrid[0:h, 0:w]
        row = ys // bh
        shift = (row % 2) * (bw // 3)
        joint = ((ys % bh) < 2) | (((xs + shift) % bw) < 2)
        sid = row * 7919 + (xs + shift) // bw
        tint = (np.sin(sid * 78.233) * 12543.77) % 1.0
        base = base * (0.88 + 0.22 * tint[..., None].astype(np.float32))
        base[joint] *= 0.65
    elif style == "panel":
        ph, pw = int(rng.uniform(1.0, 1.6) * density), int(rng.uniform(1.2, 2.4) * density)
        base[(np.arange(h) % ph) < 2, :] *= 0.6
        base[:, (np.arange(w) % pw) < 2] *= 0.6
    base += grain(rng, h, w, 0.035)[..., None]
    # weathering: darker towards the ground, vertical streaks
    streaks = cv2.resize(rng.random((1, max(w // 6, 2)), dtype=np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    grad = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None]
    base *= (1.0 - 0.12 * grad * streaks)[..., None]
    return base


def _window(rng: np.random.Generator, ww: int, wh: int, frame_col, mullions: int) -> np.ndarray:
    glass = np.empty((wh, ww, 3), np.float32)
    top = np.array(rng.choice([[0.25, 0.32, 0.40], [0.18, 0.22, 0.28], [0.35, 0.42, 0.50]]), np.float32)
    grad = np.linspace(1.15, 0.7, wh, dtype=np.float32)[:, None, None]
    glass[:] = top * grad
    glass += grain(rng, wh, ww, 0.03, blur=2.0)[..., None]
    if rng.random() < 0.55:  # curtains / blinds
        col = np.array(rng.choice([[0.85, 0.82, 0.75], [0.7, 0.25, 0.2], [0.9, 0.9, 0.9], [0.35, 0.45, 0.6]]))
        if rng.random() < 0.5:
            cut = int(wh * rng.uniform(0.2, 0.6))
            glass[:cut] = col * (0.8 + 0.2 * fbm(rng, cut, ww, cell=max(ww / 6, 2), octaves=2)[..., None])
        else:
            side = int(ww * rng.uniform(0.15, 0.35))
            glass[:, :side] = col
            glass[:, ww - side :] = col
    f = max(2, ww // 14)
    out = glass
    out[:f], out[-f:], out[:, :f], out[:, -f:] = frame_col, frame_col, frame_col, frame_col
    if mullions:
        out[:, ww // 2 - f // 2 : ww // 2 + (f + 1) // 2] = frame_col
        if mullions > 1:
            out[wh // 3 - f // 2 : wh // 3 + (f + 1) // 2] = frame_col
    return out


def facade(
    rng: np.random.Generator,
    width_m: float,
    height_m: float,
    floors: int,
    floor_h: float,
    density: float,
) -> tuple[np.ndarray, np.ndarray, FacadeLayout]:
    """A street facade: wall, window grid, ground floor with shops, signs and posters, door.

    Returns (sRGB uint8 image, window-id map int32 with -1 outside windows, layout in metres).
    Image row 0 is the top of the facade.
    """
    w, h = max(int(width_m * density), 16), max(int(height_m * density), 16)
    colour = np.array(WALL_COLOURS[rng.integers(len(WALL_COLOURS))], np.float32) * rng.uniform(0.9, 1.08)
    img = _wall(rng, h, w, density, colour)
    win_ids = np.full((h, w), -1, np.int32)
    layout = FacadeLayout()

    def row_of(z: float) -> int:  # metres above ground -> image row (clamped to the image)
        return int(np.clip(round((height_m - z) * density), 0, h))

    def col_of(x: float) -> int:
        return int(np.clip(round(x * density), 0, w))

    # floor bands and cornice
    band_col = colour * rng.uniform(0.7, 1.2)
    for k in range(1, floors):
        r = row_of(k * floor_h)
        img[max(r - int(0.12 * density), 0) : r + 1] = band_col
    img[: max(int(0.35 * density), 2)] = colour * 0.75
    img[row_of(0.6) :] = img[row_of(0.6) :] * 0.7 + 0.08  # plinth

    spacing = rng.uniform(2.4, 3.6)
    n_win = max(int(width_m / spacing), 1)
    margin = (width_m - n_win * spacing) / 2
    win_w, win_h = rng.uniform(0.9, 1.5), rng.uniform(1.3, 1.8)
    frame_col = np.array(rng.choice([[0.95, 0.95, 0.93], [0.2, 0.18, 0.17], [0.45, 0.3, 0.2], [0.55, 0.6, 0.62]]))
    mullions = int(rng.integers(0, 3))
    shutters = rng.random() < 0.25
    shutter_col = np.array(rng.choice([[0.2, 0.4, 0.25], [0.5, 0.2, 0.15], [0.3, 0.35, 0.5]]))
    wid = 0
    for k in range(1, floors):
        z0 = k * floor_h + 0.9
        for i in range(n_win):
            x0 = margin + i * spacing + (spacing - win_w) / 2
            c0, c1, r1, r0 = col_of(x0), col_of(x0 + win_w), row_of(z0), row_of(z0 + win_h)
            if c1 - c0 < 4 or r1 - r0 < 4:
                continue
            img[r0:r1, c0:c1] = _window(rng, c1 - c0, r1 - r0, frame_col, mullions)
            win_ids[r0:r1, c0:c1] = wid
            wid += 1
            layout.windows.append((x0, z0, x0 + win_w, z0 + win_h))
            sill = max(int(0.08 * density), 1)
            img[r1 : r1 + sill, max(c0 - sill, 0) : c1 + sill] = frame_col * 0.9
            if shutters:
                sw = max((c1 - c0) // 2, 2)
                img[r0:r1, max(c0 - sw, 0) : c0] = shutter_col
                img[r0:r1, c1 : c1 + sw] = shutter_col
                img[r0:r1:3, max(c0 - sw, 0) : c0] *= 0.7
                img[r0:r1:3, c1 : c1 + sw] *= 0.7
    layout.balcony_rows = [k for k in range(2, floors) if rng.random() < 0.35]
    _ground_floor(rng, img, win_ids, layout, width_m, floor_h, density, wid, row_of, col_of)
    return to_uint8(img), win_ids, layout


def _ground_floor(rng, img, win_ids, layout, width_m, floor_h, density, wid, row_of, col_of) -> None:
    shop = rng.random() < 0.65
    door_w = rng.uniform(1.0, 1.6)
    door_x = rng.uniform(0.5, max(width_m - door_w - 0.5, 0.6))
    door_col = np.array(rng.choice([[0.35, 0.22, 0.12], [0.15, 0.15, 0.18], [0.55, 0.1, 0.1], [0.2, 0.35, 0.3]]))
    if shop:
        sign_h = rng.uniform(0.5, 0.8)
        z_sign = floor_h - sign_h - 0.15
        sign_col = np.array(rng.uniform(0.05, 0.95, 3), np.float32)
        text_col = np.ones(3, np.float32) if sign_col.mean() < 0.5 else np.array([0.05, 0.05, 0.08], np.float32)
        x0, x1 = 0.3, width_m - 0.3
        word = str(rng.choice(SHOP_WORDS))
        if rng.random() < 0.4:
            word += f" {int(rng.integers(1, 99))}"
        sign = text_block(
            word, max(col_of(x1) - col_of(x0), 8), max(row_of(z_sign) - row_of(z_sign + sign_h), 6), text_col, sign_col
        )
        img[
            row_of(z_sign + sign_h) : row_of(z_sign + sign_h) + sign.shape[0], col_of(x0) : col_of(x0) + sign.shape[1]
        ] = sign
        # display windows with posters behind the glass
        n = max(int((width_m - 1.0) / rng.uniform(2.5, 4.5)), 1)
        bay = (width_m - 0.6) / n
        for i in range(n):
            bx0, bx1 = 0.3 + i * bay + 0.15, 0.3 + (i + 1) * bay - 0.15
            if bx1 > door_x - 0.1 and bx0 < door_x + door_w + 0.1:
                continue
            c0, c1, r0, r1 = col_of(bx0), col_of(bx1), row_of(z_sign - 0.1), row_of(0.5)
            if c1 - c0 < 6 or r1 - r0 < 6:
                continue
            img[r0:r1, c0:c1] = _window(rng, c1 - c0, r1 - r0, np.array([0.15, 0.15, 0.16]), 0)
            win_ids[r0:r1, c0:c1] = wid
            wid += 1
            layout.windows.append((bx0, 0.5, bx1, z_sign - 0.1))
            if rng.random() < 0.75:
                p = photo(str(rng.choice(PHOTO_NAMES)))
                pw = int((c1 - c0) * rng.uniform(0.4, 0.75))
                ph = min(int(pw * p.shape[0] / p.shape[1]), r1 - r0 - 4)
                px = c0 + int(rng.integers(2, max(c1 - c0 - pw - 1, 3)))
                py = r0 + int(rng.integers(2, max(r1 - r0 - ph - 1, 3)))
                paste(img, p * 0.9, px, py, px + pw, py + ph)
    else:
        n = max(int(width_m / 3.0), 1)
        for i in range(n):
            x0 = i * width_m / n + 0.8
            if abs(x0 - door_x) < 1.6:
                continue
            c0, c1, r0, r1 = col_of(x0), col_of(x0 + 1.0), row_of(2.3), row_of(0.9)
            if c1 - c0 >= 4 and r1 - r0 >= 4:
                img[r0:r1, c0:c1] = _window(rng, c1 - c0, r1 - r0, np.array([0.9, 0.9, 0.88]), 1)
                win_ids[r0:r1, c0:c1] = wid
                wid += 1
    # door with panels
    c0, c1, r0, r1 = col_of(door_x), col_of(door_x + door_w), row_of(2.3), row_of(0.0)
    img[r0:r1, c0:c1] = door_col * (0.85 + 0.3 * fbm(rng, r1 - r0, c1 - c0, cell=4, octaves=2)[..., None])
    pw = max((c1 - c0) // 8, 1)
    img[r0 + pw * 2 : r1 - pw * 2 : max((r1 - r0) // 3, 2), c0 + pw : c1 - pw] *= 0.6
    img[r0 : r0 + pw, c0 - pw : c1 + pw] = 0.25
    # posters on the wall between bays
    if rng.random() < 0.5:
        p = photo(str(rng.choice(PHOTO_NAMES)))
        pw = int(rng.uniform(0.6, 1.1) * density)
        ph = int(pw * 1.4)
        px = int(rng.integers(0, max(img.shape[1] - pw, 1)))
        py = row_of(2.0)
        paste(img, p, px, py, px + pw, py + ph)
        img[py - 2 : py, px : px + pw] = 0.9


def side_wall(rng: np.random.Generator, width_m: float, height_m: float, density: float) -> np.ndarray:
    """A plain side/back wall (lower resolution, few windows)."""
    d = density * 0.5
    w, h = max(int(width_m * d), 8), max(int(height_m * d), 8)
    colour = np.array(WALL_COLOURS[rng.integers(len(WALL_COLOURS))], np.float32) * 0.9
    img = _wall(rng, h, w, d, colour)
    for _ in range(int(width_m * height_m / 30)):
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        img[y : y + int(1.4 * d), x : x + int(1.0 * d)] = (0.25, 0.28, 0.32)
    return to_uint8(img)


# -- ground ---------------------------------------------------------------------------------------


def asphalt(rng: np.random.Generator, h: int, w: int, density: float) -> np.ndarray:
    base = 0.30 + 0.06 * (fbm(rng, h, w, cell=density * 2.0, octaves=4) - 0.5)
    img = np.repeat(base[..., None], 3, axis=2) * np.array([1.0, 1.0, 1.04], np.float32)
    img += grain(rng, h, w, 0.05, blur=0.6)[..., None]
    for _ in range(int(h * w / (density * density * 25)) + 1):  # repair patches
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        pw, ph = int(rng.uniform(0.5, 3.0) * density), int(rng.uniform(0.5, 2.0) * density)
        img[y : y + ph, x : x + pw] *= rng.uniform(0.75, 1.2)
    for _ in range(int(h * w / (density * density * 15)) + 1):  # cracks
        pts = [(int(rng.integers(0, w)), int(rng.integers(0, h)))]
        for _ in range(int(rng.integers(3, 9))):
            x, y = pts[-1]
            pts.append((x + int(rng.normal(0, density * 0.4)), y + int(rng.normal(0, density * 0.4))))
        cv2.polylines(img, [np.array(pts, np.int32)], False, (0.16, 0.16, 0.17), 1, cv2.LINE_AA)
    return img


def road(
    rng: np.random.Generator, length_m: float, width_m: float, density: float, crossings: bool = True
) -> np.ndarray:
    """A road segment: u (columns) along the road, v (rows) across; markings, zebra crossings at both ends."""
    w, h = max(int(length_m * density), 8), max(int(width_m * density), 8)
    img = asphalt(rng, h, w, density)
    paint = np.array([0.88, 0.88, 0.84], np.float32)
    lw = max(int(0.12 * density), 1)
    wear = 0.75 + 0.25 * fbm(rng, h, w, cell=density, octaves=2)[..., None]

    def stripe(r0: int, r1: int, c0: int, c1: int) -> None:
        img[r0:r1, c0:c1] = paint * wear[r0:r1, c0:c1] + img[r0:r1, c0:c1] * 0.1

    mid = h // 2
    zebra_len = 4.0 if crossings else 0.0
    dash, period = 3.0 * density, 9.0 * density
    start = int((zebra_len + 1.5) * density)
    for c in np.arange(start, w - start, period):
        stripe(mid - lw // 2, mid + lw - lw // 2, int(c), int(c + dash))
    for v in (1.8, width_m - 1.8):  # parking-strip lines
        r = int(v * density)
        stripe(r, r + lw, start, w - start)
    if crossings:
        zw = int(0.5 * density)
        for c0 in (int(1.0 * density), w - int((1.0 + zebra_len) * density)):
            for r in range(int(0.5 * density), h - int(0.5 * density), 2 * zw):
                stripe(r, r + zw, c0, c0 + int(zebra_len * density))
        for c in (int((zebra_len + 1.4) * density), w - int((zebra_len + 1.4) * density)):
            stripe(0, mid, c, c + 3 * lw)  # stop line across the incoming lane
    if rng.random() < 0.5:  # a turn arrow
        c = int(rng.uniform(0.3, 0.7) * w)
        r = int(h * 0.25)
        pts = np.array(
            [
                [c, r - lw * 3],
                [c + int(2.5 * density), r - lw * 3],
                [c + int(2.5 * density), r - lw * 8],
                [c + int(3.5 * density), r],
                [c + int(2.5 * density), r + lw * 8],
                [c + int(2.5 * density), r + lw * 3],
                [c, r + lw * 3],
            ],
            np.int32,
        )
        cv2.fillPoly(img, [pts], tuple(float(x) for x in paint * 0.9))
    return to_uint8(img)


def sidewalk(rng: np.random.Generator, length_m: float, width_m: float, density: float) -> np.ndarray:
    """Paving slabs with per-slab tint, grout, stains; u along the street."""
    w, h = max(int(length_m * density), 8), max(int(width_m * density), 8)
    slab = rng.uniform(0.3, 0.6)
    sp = max(int(slab * density), 4)
    base = np.array(rng.choice([[0.62, 0.60, 0.57], [0.55, 0.52, 0.50], [0.66, 0.58, 0.52]]), np.float32)
    ys, xs = np.ogrid[0:h, 0:w]
    sid = (ys // sp) * 7919 + (xs + (ys // sp % 2) * sp // 2) // sp
    tint = ((np.sin(sid * 12.9898 + rng.uniform(0, 100)) * 43758.5453) % 1.0).astype(np.float32)
    img = base * (0.82 + 0.3 * tint[..., None])
    grout = ((ys % sp) < 1) | (((xs + (ys // sp % 2) * sp // 2) % sp) < 1)
    img[grout] *= 0.62
    img *= (0.85 + 0.3 * fbm(rng, h, w, cell=density * 1.5, octaves=3))[..., None]
    img += grain(rng, h, w, 0.03)[..., None]
    for _ in range(int(length_m / 3)):  # stains, gum, drains
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        cv2.circle(
            img, (x, y), int(rng.uniform(0.05, 0.4) * density), tuple(float(v) for v in base * 0.6), -1, cv2.LINE_AA
        )
    img[-max(int(0.25 * density), 2) :] = base * 0.75  # curb stones along the road edge (last rows)
    return to_uint8(img)


def grass(rng: np.random.Generator, size: int, season: str = "summer") -> np.ndarray:
    v = fbm(rng, size, size, cell=size / 6, octaves=5)
    col = {"summer": (0.28, 0.45, 0.16), "autumn": (0.42, 0.42, 0.2), "winter": (0.9, 0.92, 0.96)}[season]
    img = colour_field(col, size, size, v, 0.3 if season != "winter" else 0.06)
    img += grain(rng, size, size, 0.06 if season != "winter" else 0.02, blur=0.5)[..., None]
    if season == "autumn":
        _leaves(rng, img, size * size // 300, (2, 5))
    return to_uint8(img)


def _leaves(rng: np.random.Generator, img: np.ndarray, n: int, radius: tuple[int, int]) -> None:
    cols = [(0.75, 0.35, 0.08), (0.85, 0.6, 0.1), (0.55, 0.2, 0.08), (0.6, 0.45, 0.15)]
    h, w = img.shape[:2]
    for _ in range(n):
        c = cols[int(rng.integers(len(cols)))]
        cv2.ellipse(
            img,
            (int(rng.integers(0, w)), int(rng.integers(0, h))),
            (int(rng.integers(*radius)), int(rng.integers(1, radius[0] + 1))),
            float(rng.uniform(0, 180)),
            0,
            360,
            c,
            -1,
            cv2.LINE_AA,
        )


def foliage(rng: np.random.Generator, size: int, season: str = "summer", dark: float = 1.0) -> np.ndarray:
    """Leafy crown/hedge texture: many small leaf ellipses over a dark base."""
    palette = {
        "summer": [(0.2, 0.38, 0.1), (0.28, 0.5, 0.14), (0.15, 0.3, 0.08), (0.35, 0.55, 0.2)],
        "autumn": [(0.8, 0.4, 0.08), (0.9, 0.65, 0.12), (0.6, 0.2, 0.06), (0.5, 0.45, 0.12)],
        "winter": [(0.35, 0.3, 0.22), (0.45, 0.4, 0.3), (0.9, 0.92, 0.95), (0.3, 0.26, 0.2)],
    }[season]
    img = np.empty((size, size, 3), np.float32)
    img[:] = np.array(palette[2]) * 0.5
    for _ in range(size * size // 20):
        c = palette[int(rng.integers(len(palette)))]
        shade = rng.uniform(0.6, 1.2) * dark
        cv2.ellipse(
            img,
            (int(rng.integers(0, size)), int(rng.integers(0, size))),
            (int(rng.integers(2, 6)), int(rng.integers(1, 4))),
            float(rng.uniform(0, 180)),
            0,
            360,
            tuple(float(v * shade) for v in c),
            -1,
            cv2.LINE_AA,
        )
    return to_uint8(img)


def bark(rng: np.random.Generator, size: int = 96) -> np.ndarray:
    v = fbm(rng, size, size // 4, cell=3, octaves=3)
    v = cv2.resize(v, (size, size), interpolation=cv2.INTER_LINEAR)
    img = colour_field((0.32, 0.24, 0.17), size, size, v, 0.35)
    return to_uint8(img + grain(rng, size, size, 0.04)[..., None])


def concrete(rng: np.random.Generator, size: int, colour=(0.6, 0.6, 0.58), joints: float = 0.0) -> np.ndarray:
    img = colour_field(colour, size, size, fbm(rng, size, size, cell=size / 5, octaves=5), 0.18)
    img += grain(rng, size, size, 0.04)[..., None]
    if joints > 0:
        step = max(int(size * joints), 4)
        img[(np.arange(size) % step) < 2] *= 0.6
        img[:, (np.arange(size) % (step * 2)) < 2] *= 0.6
    return to_uint8(img)


def planks(rng: np.random.Generator, size: int = 128) -> np.ndarray:
    img = np.empty((size, size, 3), np.float32)
    col = np.array(rng.choice([[0.5, 0.35, 0.2], [0.35, 0.4, 0.3], [0.6, 0.55, 0.45]]), np.float32)
    pw = size // 8
    for i in range(8):
        img[:, i * pw : (i + 1) * pw] = col * rng.uniform(0.8, 1.15)
        img[:, i * pw] *= 0.4
    img *= (0.85 + 0.3 * fbm(rng, size, size, cell=6, octaves=3))[..., None]
    return to_uint8(img)


def metal(rng: np.random.Generator, size: int = 64, colour=(0.35, 0.37, 0.38)) -> np.ndarray:
    img = colour_field(colour, size, size, fbm(rng, size, size, cell=8, octaves=3), 0.15)
    return to_uint8(img + grain(rng, size, size, 0.03)[..., None])


def roof(rng: np.random.Generator, size: int = 128) -> np.ndarray:
    return concrete(rng, size, colour=(0.3, 0.28, 0.27), joints=0.25)


def sky(rng: np.random.Generator, top, horizon, clouds: float, night: bool, w: int = 2048, h: int = 512) -> np.ndarray:
    """Sky dome texture: columns = azimuth (0..360°), rows = elevation from the zenith (row 0) to below the horizon."""
    t = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None, None] ** 0.6
    img = (
        np.asarray(top, np.float32)[None, None] / 255 * (1 - t) + np.asarray(horizon, np.float32)[None, None] / 255 * t
    )
    img = np.repeat(img, w, axis=1)
    if clouds > 0:
        c = fbm(rng, h, w, cell=h / 3, octaves=6)
        # hide the azimuth seam: cross-fade the last columns into the first ones
        edge = w // 16
        c[:, -edge:] = (
            c[:, -edge:] * np.linspace(1, 0, edge)[None] + c[:, :edge][:, ::-1] * np.linspace(0, 1, edge)[None]
        )
        cover = np.clip((c - (1.0 - clouds)) / 0.25, 0, 1) * np.clip(1.2 - t[..., 0] * 0.5, 0, 1)
        cloud_col = np.full(3, 0.95 if not night else 0.12, np.float32) * (0.8 + 0.25 * c[..., None])
        img = img * (1 - cover[..., None]) + cloud_col * cover[..., None]
    if night:
        n = int(w * h / 900)
        ys, xs = rng.integers(0, h // 2, n), rng.integers(0, w, n)
        img[ys, xs] = rng.uniform(0.4, 1.0, (n, 1))
    return to_uint8(img)


# -- street furniture -----------------------------------------------------------------------------


def traffic_sign(rng: np.random.Generator, kind: str, size: int = 128) -> np.ndarray:
    img = np.full((size, size, 3), 0.55, np.float32)
    c = size // 2
    if kind == "speed":
        cv2.circle(img, (c, c), c - 2, (0.8, 0.05, 0.05), -1, cv2.LINE_AA)
        cv2.circle(img, (c, c), int(c * 0.75), (0.97, 0.97, 0.97), -1, cv2.LINE_AA)
        num = str(int(rng.choice([20, 30, 50, 60, 70])))
        (tw, th), _ = cv2.getTextSize(num, cv2.FONT_HERSHEY_DUPLEX, size / 60, max(size // 20, 1))
        put_text(img, num, (c - tw // 2, c + th // 2), size / 60, (0.05, 0.05, 0.05), max(size // 20, 1))
    elif kind == "arrow":
        img[:] = (0.1, 0.3, 0.75)
        cv2.arrowedLine(
            img,
            (int(size * 0.2), c),
            (int(size * 0.8), c),
            (0.97, 0.97, 0.97),
            max(size // 10, 2),
            cv2.LINE_AA,
            tipLength=0.4,
        )
    elif kind == "stop":
        pts = np.array(
            [[c + (c - 2) * np.cos(a), c + (c - 2) * np.sin(a)] for a in np.arange(8) * np.pi / 4 + np.pi / 8], np.int32
        )
        cv2.fillPoly(img, [pts], (0.85, 0.05, 0.05), cv2.LINE_AA)
        put_text(img, "STOP", (int(size * 0.13), int(size * 0.6)), size / 90, (0.97, 0.97, 0.97), max(size // 25, 1))
    else:  # warning triangle
        img[:] = 0.55
        pts = np.array([[c, 4], [size - 4, size - 8], [4, size - 8]], np.int32)
        cv2.fillPoly(img, [pts], (0.85, 0.05, 0.05), cv2.LINE_AA)
        cv2.fillPoly(img, [((pts - c) * 0.7 + c).astype(np.int32)], (0.97, 0.97, 0.97), cv2.LINE_AA)
        put_text(img, "!", (c - size // 16, int(size * 0.75)), size / 60, (0.05,) * 3, max(size // 16, 1))
    return to_uint8(img)


def traffic_light(size: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Housing with three lamps (one lit) and its emission map."""
    img = np.full((size * 3, size, 3), 0.08, np.float32)
    emit = np.zeros_like(img)
    cols = [(0.9, 0.1, 0.05), (0.9, 0.7, 0.1), (0.1, 0.85, 0.3)]
    for i, col in enumerate(cols):
        lit = i == 0
        cv2.circle(
            img,
            (size // 2, size // 2 + i * size),
            int(size * 0.36),
            tuple(v * (1.0 if lit else 0.3) for v in col),
            -1,
            cv2.LINE_AA,
        )
        if lit:
            cv2.circle(emit, (size // 2, size // 2 + i * size), int(size * 0.36), col, -1, cv2.LINE_AA)
    return to_uint8(img), to_uint8(emit)


# -- dynamic objects ------------------------------------------------------------------------------


def _vehicle_paint(rng: np.random.Generator, kind: str) -> np.ndarray:
    paint = np.array(
        rng.choice(
            [
                [0.75, 0.05, 0.05],
                [0.1, 0.2, 0.55],
                [0.85, 0.85, 0.85],
                [0.1, 0.1, 0.1],
                [0.55, 0.55, 0.58],
                [0.95, 0.8, 0.1],
                [0.15, 0.4, 0.2],
                [0.9, 0.5, 0.1],
            ]
        ),
        np.float32,
    )
    if kind == "bus":
        paint = np.array(rng.choice([[0.9, 0.75, 0.1], [0.2, 0.35, 0.7], [0.85, 0.15, 0.1]]), np.float32)
    return paint


def _vehicle_side(rng: np.random.Generator, kind: str, paint: np.ndarray, size: int) -> np.ndarray:
    """The side region (rows 0..size/2): lower body, the window band above, arches, trim, adverts."""
    s2 = size // 2
    side = colour_field(paint, s2, size, fbm(rng, s2, size, cell=32, octaves=3), 0.06)
    win_top, win_bot = int(s2 * 0.08), int(s2 * (0.45 if kind != "bus" else 0.5))
    side[win_top:win_bot] = np.array([0.12, 0.15, 0.2]) * (
        0.8 + 0.4 * np.linspace(1, 0, win_bot - win_top)[:, None, None]
    )
    pillars = 3 if kind == "car" else (8 if kind == "bus" else 2)
    for i in range(1, pillars):
        c = int(size * i / pillars)
        side[win_top:win_bot, c - 4 : c + 4] = paint * 0.8
    for c in (int(size * 0.18), int(size * 0.82)):  # wheel arches
        cv2.circle(side, (c, s2), int(s2 * 0.22), (0.05, 0.05, 0.05), -1, cv2.LINE_AA)
    side[int(s2 * 0.62) : int(s2 * 0.64)] *= 0.6  # trim line
    if kind == "car":
        for c in (int(size * 0.4), int(size * 0.62)):
            side[win_bot : int(s2 * 0.9), c : c + 2] *= 0.5  # door gaps
    if kind in ("bus", "truck") or rng.random() < 0.3:  # adverts / logos
        p = photo(str(rng.choice(PHOTO_NAMES[:7])))
        y0 = win_bot + 6 if kind != "truck" else win_top
        paste(side, p, int(size * 0.28), y0, int(size * 0.72), int(s2 * 0.86))
    if kind == "truck":
        word = str(rng.choice(SHOP_WORDS))
        side[int(s2 * 0.1) : int(s2 * 0.3), int(size * 0.05) : int(size * 0.95)] = text_block(
            word, int(size * 0.95) - int(size * 0.05), int(s2 * 0.3) - int(s2 * 0.1), (0.05, 0.05, 0.05), paint * 1.1
        )
    return side


def _vehicle_ends(
    rng: np.random.Generator, paint: np.ndarray, size: int, emit: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Front and back (rows size/2..3/4): grille, lamps (their light into ``emit``), plates, windows."""
    s2, q = size // 2, size // 4
    front = colour_field(paint, q, s2, fbm(rng, q, s2, cell=16, octaves=2), 0.06)
    back = front.copy()
    front[int(q * 0.45) : int(q * 0.7), int(s2 * 0.3) : int(s2 * 0.7)] = 0.1  # grille
    for x0 in (int(s2 * 0.05), int(s2 * 0.77)):
        front[int(q * 0.3) : int(q * 0.48), x0 : x0 + int(s2 * 0.18)] = 0.95
        emit[s2 + int(q * 0.3) : s2 + int(q * 0.48), x0 : x0 + int(s2 * 0.18)] = (1.0, 0.95, 0.8)
        back[int(q * 0.3) : int(q * 0.48), x0 : x0 + int(s2 * 0.18)] = (0.8, 0.05, 0.05)
        emit[s2 + int(q * 0.3) : s2 + int(q * 0.48), s2 + x0 : s2 + x0 + int(s2 * 0.18)] = (0.9, 0.05, 0.02)
    plate = text_block(
        f"{chr(65 + int(rng.integers(26)))}{chr(65 + int(rng.integers(26)))} {int(rng.integers(100, 9999))}",
        int(s2 * 0.36),
        int(q * 0.16),
        (0.05, 0.05, 0.05),
        (0.95, 0.95, 0.92),
        thickness=2,
    )
    for reg in (front, back):
        reg[int(q * 0.74) : int(q * 0.74) + plate.shape[0], int(s2 * 0.32) : int(s2 * 0.32) + plate.shape[1]] = plate
    back[int(q * 0.05) : int(q * 0.28), int(s2 * 0.1) : int(s2 * 0.9)] = 0.12  # rear window
    front[int(q * 0.0) : int(q * 0.25), int(s2 * 0.1) : int(s2 * 0.9)] = 0.15  # windscreen
    return front, back


def _draw_wheel(tyre: np.ndarray, q: int) -> None:
    tyre[:] = 0.06
    cv2.circle(tyre, (q // 2, q // 2), int(q * 0.3), (0.55, 0.55, 0.57), -1, cv2.LINE_AA)
    for a in range(5):
        ang = a * 2 * np.pi / 5
        cv2.line(
            tyre,
            (q // 2, q // 2),
            (int(q / 2 + q * 0.28 * np.cos(ang)), int(q / 2 + q * 0.28 * np.sin(ang))),
            (0.25, 0.25, 0.25),
            3,
            cv2.LINE_AA,
        )


def vehicle_atlas(rng: np.random.Generator, kind: str, size: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """Texture atlas of a vehicle model and its night emission (lamps).

    Regions (u0, v0, u1, v1 in [0,1], v = 0 at the image top): see :data:`VEHICLE_REGIONS`.
    """
    img = np.zeros((size, size, 3), np.float32)
    emit = np.zeros_like(img)
    paint = _vehicle_paint(rng, kind)
    s2, q = size // 2, size // 4
    img[:s2] = _vehicle_side(rng, kind, paint, size)
    img[s2 : s2 + q, :s2], img[s2 : s2 + q, s2:] = _vehicle_ends(rng, paint, size, emit)
    # roof (rows 3/4..1) and wheels (last 64 columns of that band)
    img[s2 + q :] = colour_field(paint * 0.9, q, size, fbm(rng, q, size, cell=16, octaves=2), 0.05)
    _draw_wheel(img[s2 + q :, -q:], q)
    img += grain(rng, size, size, 0.015)[..., None]
    return to_uint8(img), to_uint8(emit)


#: atlas regions of :func:`vehicle_atlas` (u0, v0, u1, v1), v measured from the top of the image
VEHICLE_REGIONS = {
    "side": (0.0, 0.0, 1.0, 0.5),
    "side_windows": (0.0, 0.0, 1.0, 0.47),
    "side_body": (0.0, 0.45, 1.0, 0.5),
    "front": (0.0, 0.5, 0.5, 0.75),
    "back": (0.5, 0.5, 1.0, 0.75),
    "roof": (0.0, 0.75, 0.5, 1.0),
    "wheel": (0.75, 0.75, 1.0, 1.0),
}


def person_atlas(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Clothes and skin: rows 0..1/2 shirt (pattern/print), 1/2..3/4 trousers, 3/4..1 head (skin, hair)."""
    img = np.zeros((size, size, 3), np.float32)
    h2, q = size // 2, size // 4
    shirt = np.array(rng.uniform(0.05, 0.95, 3), np.float32)
    pattern = rng.choice(["solid", "stripes", "checks", "print"])
    top = np.empty((h2, size, 3), np.float32)
    top[:] = shirt
    if pattern == "stripes":
        top[(np.arange(h2) // 10) % 2 == 0] *= 0.45
    elif pattern == "checks":
        ys, xs = np.ogrid[0:h2, 0:size]
        top[((ys // 16 + xs // 16) % 2) == 0] = shirt[::-1]
    elif pattern == "print":
        paste(top, photo(str(rng.choice(PHOTO_NAMES[:6]))), size // 4, h2 // 5, size * 3 // 4, h2 * 4 // 5)
    top *= (0.8 + 0.35 * fbm(rng, h2, size, cell=12, octaves=3))[..., None]
    img[:h2] = top
    trousers = np.array(rng.choice([[0.1, 0.15, 0.35], [0.15, 0.15, 0.15], [0.45, 0.4, 0.3], [0.3, 0.3, 0.32]]))
    img[h2 : h2 + q] = trousers * (0.8 + 0.3 * fbm(rng, q, size, cell=8, octaves=2))[..., None]
    skin = np.array(rng.choice([[0.92, 0.75, 0.62], [0.75, 0.55, 0.4], [0.45, 0.3, 0.2], [0.85, 0.66, 0.5]]))
    hair = np.array(rng.choice([[0.1, 0.07, 0.05], [0.45, 0.3, 0.12], [0.8, 0.7, 0.4], [0.3, 0.3, 0.3]]))
    head = np.empty((q, size, 3), np.float32)
    head[:] = skin
    head[: q // 3] = hair
    for k in range(4):  # eyes on the front quarter of the head band
        cx = int(size * (k + 0.5) / 4)
        if k == 0:
            cv2.circle(head, (cx - 8, q // 2), 3, (0.1, 0.1, 0.1), -1)
            cv2.circle(head, (cx + 8, q // 2), 3, (0.1, 0.1, 0.1), -1)
            cv2.line(head, (cx - 8, int(q * 0.75)), (cx + 8, int(q * 0.75)), (0.5, 0.2, 0.2), 2)
        else:
            head[: int(q * 0.6), cx - size // 8 : cx + size // 8] = hair
    img[h2 + q :] = head
    img += grain(rng, size, size, 0.02)[..., None]
    return to_uint8(img)


PERSON_REGIONS = {"shirt": (0.0, 0.0, 1.0, 0.5), "trousers": (0.0, 0.5, 1.0, 0.75), "head": (0.0, 0.75, 1.0, 1.0)}


# -- seasonal variants ----------------------------------------------------------------------------


def snow_cover(
    rng: np.random.Generator, img: np.ndarray, coverage: float, cell: float = 24.0, row_weight: np.ndarray | None = None
) -> np.ndarray:
    """Blend snow over a texture where a noise field exceeds ``1 - coverage``.

    ``row_weight`` (one value in [-1, 1] per image row) biases the cover, e.g. snow banks along the road
    edges and clear wheel tracks.
    """
    h, w = img.shape[:2]
    n = fbm(rng, h, w, cell=cell, octaves=4)
    if row_weight is not None:
        n = np.clip(0.55 * n + 0.45 + 0.5 * row_weight[:, None].astype(np.float32) - 0.25, 0, 1)
    m = np.clip((n - (1.0 - coverage)) / 0.12, 0, 1)[..., None]
    snow = np.array([0.93, 0.95, 0.98], np.float32) + grain(rng, h, w, 0.025)[..., None]
    out = img.astype(np.float32) / 255 * (1 - m) + snow * m
    return to_uint8(out)


def leaf_litter(rng: np.random.Generator, img: np.ndarray, amount: float) -> np.ndarray:
    out = img.astype(np.float32) / 255
    h, w = out.shape[:2]
    _leaves(rng, out, int(h * w * amount / 400), (2, 6))
    return to_uint8(out)


Generator = Callable[[str], np.ndarray]


class TextureBank:
    """Named textures plus lazily generated seasonal variants; deterministic given the seed."""

    def __init__(self, seed: int):
        self.seed = seed
        self.images: dict[str, np.ndarray] = {}
        self.seasonal: dict[str, Generator] = {}  # key -> f(season) for keys whose look depends on the season
        self._cache: dict[tuple[str, str], np.ndarray] = {}

    def rng(self, *key: object) -> np.random.Generator:
        return np.random.default_rng([self.seed, stable_seed(*key)])

    def add(self, key: str, img: np.ndarray) -> str:
        self.images[key] = img
        return key

    def add_seasonal(self, key: str, fn: Generator) -> str:
        self.seasonal[key] = fn
        return key

    def get(self, key: str, season: str = "summer") -> np.ndarray:
        if key in self.seasonal:
            if (key, season) not in self._cache:
                self._cache[(key, season)] = self.seasonal[key](season)
            return self._cache[(key, season)]
        if key not in self.images:
            raise KeyError(f"texture {key!r} is not in the bank")
        return self.images[key]

    def __contains__(self, key: str) -> bool:
        return key in self.images or key in self.seasonal
