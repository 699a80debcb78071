"""Pictures of images: keypoints, matches between two images, a localization result.

Keypoints are in the original image's pixels (pixel centres at integer coordinates, the frame of a
features file and of ``LocalizationResult.inliers``), whatever resolution the image is drawn at.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from semloc.viz.common import (
    DEFAULT_MAX_SIDE,
    DYNAMIC,
    INLIER,
    KEYPOINT,
    OUTLIER,
    UNKNOWN,
    VizError,
    bare_axes,
    extent,
    load_image,
    new_figure,
    rgb,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from semloc.io.features import Features

#: at most this many lines of each kind are drawn (evenly spaced, deterministic)
MAX_LINES = 300


def thin(idx: np.ndarray, limit: int) -> np.ndarray:
    """At most ``limit`` evenly spaced entries of ``idx`` (deterministic, keeps a picture readable)."""
    if len(idx) <= limit:
        return idx
    return idx[np.linspace(0, len(idx) - 1, limit).astype(int)]


def _keypoints(kp: Features | np.ndarray, what: str) -> tuple[np.ndarray, tuple[int, int] | None]:
    """(N×2 float keypoints, the image size they belong to or None) of Features or an array."""
    size = None
    if hasattr(kp, "keypoints") and hasattr(kp, "image_size"):
        size = (int(kp.image_size[0]), int(kp.image_size[1]))
        kp = kp.keypoints
    arr = np.asarray(kp, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, 2)), size
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise VizError(f"{what}: expected N×2 keypoints, got an array of shape {arr.shape}")
    return arr, size


def _show(ax: Axes, image: Any, size: tuple[int, int] | None, max_side: int | None, dx: float = 0.0) -> tuple[int, int]:
    """Draw ``image`` into ``ax`` in the pixel frame of ``size`` (default: the image's own)."""
    pixels, own = load_image(image, max_side)
    frame = size or own
    ax.imshow(pixels, extent=extent(frame, dx), interpolation="bilinear")
    return frame


def plot_keypoints(
    image: Any,
    keypoints: Features | np.ndarray,
    *,
    color: tuple[int, int, int] = KEYPOINT,
    title: str | None = None,
    max_side: int | None = DEFAULT_MAX_SIDE,
    ax: Axes | None = None,
) -> Figure:
    """Keypoints (Features or an N×2 array, original pixels) as dots on the image (path or array).

    Draws into ``ax`` when given (its figure is returned), else into a new figure.
    """
    kp, size = _keypoints(keypoints, "keypoints")
    fig, ax = _figure_for(ax, 1)
    frame = _show(ax, image, size, max_side)
    if len(kp):
        ax.scatter(kp[:, 0], kp[:, 1], s=9, c=[rgb(color)], edgecolors="none")
    _frame_axes(ax, [(0.0, frame)])
    ax.set_title(title if title is not None else f"{len(kp)} keypoints", fontsize=9)
    return fig


def _figure_for(ax: Axes | None, panels: int, height: float = 4.0) -> tuple[Figure, Axes]:
    if ax is not None:
        return ax.figure, ax  # type: ignore[return-value]
    fig = new_figure(4.0 * panels, height)
    ax = fig.add_axes((0.0, 0.0, 1.0, 0.93))
    return fig, ax


def _frame_axes(ax: Axes, frames: Sequence[tuple[float, tuple[int, int]]]) -> None:
    right = max(dx + f[0] for dx, f in frames)
    bottom = max(f[1] for _, f in frames)
    ax.set_xlim(-0.5, right - 0.5)
    ax.set_ylim(bottom - 0.5, -0.5)
    ax.set_aspect("equal")
    bare_axes(ax)


def match_pairs(
    keypoints0: Features | np.ndarray, keypoints1: Features | np.ndarray, matches: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """(M×2, M×2) matched keypoint coordinates from keypoints and matches.

    ``matches`` is an M×2 index array (a matches file's, :func:`semloc.read_matches`), or a matcher's
    ``matches0`` (one index into image 1 per keypoint of image 0, -1 for none), or None when the
    keypoints are already the matched pairs (equal lengths).
    """
    kp0, _ = _keypoints(keypoints0, "keypoints0")
    kp1, _ = _keypoints(keypoints1, "keypoints1")
    if matches is None:
        if len(kp0) != len(kp1):
            raise VizError(f"without matches the keypoints must pair up: {len(kp0)} vs {len(kp1)}")
        return kp0, kp1
    m = np.asarray(matches)
    if m.ndim == 1:
        if len(m) != len(kp0):
            raise VizError(f"matches0 has {len(m)} entries for {len(kp0)} keypoints of image 0")
        i0 = np.flatnonzero(m >= 0)
        m = np.stack([i0, m[i0]], axis=1)
    if m.size == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    if m.ndim != 2 or m.shape[1] != 2:
        raise VizError(f"matches: expected M×2 indices or N matches0, got an array of shape {m.shape}")
    m = m.astype(np.int64)
    if (m < 0).any() or m[:, 0].max() >= len(kp0) or m[:, 1].max() >= len(kp1):
        raise VizError(f"matches index past the keypoints ({len(kp0)} and {len(kp1)} keypoints)")
    return kp0[m[:, 0]], kp1[m[:, 1]]


def plot_matches(
    image0: Any,
    image1: Any,
    keypoints0: Features | np.ndarray,
    keypoints1: Features | np.ndarray,
    matches: np.ndarray | None = None,
    inliers: np.ndarray | None = None,
    *,
    highlight0: np.ndarray | None = None,
    title: str | None = None,
    max_lines: int = MAX_LINES,
    max_side: int | None = DEFAULT_MAX_SIDE,
    ax: Axes | None = None,
) -> Figure:
    """Two images side by side with their matches as lines: inliers green, outliers red.

    ``matches``: see :func:`match_pairs`. ``inliers``: one bool per match (e.g. RANSAC's inlier
    mask); None draws every match blue ("inlier status unknown"). ``highlight0``: image-0 keypoints
    (N×2) ringed in magenta (the report marks keypoints on dynamic objects with it). At most
    ``max_lines`` lines of each colour are drawn; every inlier gets its dots.
    """
    size0 = _keypoints(keypoints0, "keypoints0")[1]
    size1 = _keypoints(keypoints1, "keypoints1")[1]
    p0, p1 = match_pairs(keypoints0, keypoints1, matches)
    known = inliers is not None
    inl = np.zeros(len(p0), bool) if inliers is None else np.asarray(inliers, bool).reshape(-1)
    if len(inl) != len(p0):
        raise VizError(f"inliers has {len(inl)} entries for {len(p0)} matches")
    fig, ax = _figure_for(ax, 2)
    frame0 = _show(ax, image0, size0, max_side)
    dx = float(frame0[0])
    frame1 = _show(ax, image1, size1, max_side, dx)
    q1 = p1 + np.array([dx, 0.0])
    others = thin(np.flatnonzero(~inl), max_lines)
    if len(others):
        color = rgb(OUTLIER if known else UNKNOWN)
        segs = np.stack([p0[others], q1[others]], axis=1)
        ax.add_collection(LineCollection(list(segs), colors=[color], linewidths=0.8, alpha=0.8))
    good = np.flatnonzero(inl)
    if len(good):
        segs = np.stack([p0[thin(good, max_lines)], q1[thin(good, max_lines)]], axis=1)
        ax.add_collection(LineCollection(list(segs), colors=[rgb(INLIER)], linewidths=0.9))
        both = np.concatenate([p0[good], q1[good]])
        ax.scatter(both[:, 0], both[:, 1], s=6, c=[rgb(INLIER)], edgecolors="none")
    if highlight0 is not None and len(highlight0):
        h = np.asarray(highlight0, np.float64).reshape(-1, 2)
        ax.scatter(h[:, 0], h[:, 1], s=22, facecolors="none", edgecolors=[rgb(DYNAMIC)], linewidths=0.9)
    _frame_axes(ax, [(0.0, frame0), (dx, frame1)])
    if title is None:
        title = f"{len(p0)} matches" + (f", {int(inl.sum())} inliers" if known else "")
    ax.set_title(title, fontsize=9)
    return fig


# -- localization results -------------------------------------------------------------------------


def result_record(result: Any) -> dict[str, Any]:
    """A localization result as its JSON record: a ``LocalizationResult`` or a dict (results.jsonl)."""
    if hasattr(result, "to_dict"):
        result = result.to_dict()
    if not isinstance(result, Mapping) or "name" not in result or "success" not in result:
        raise VizError("expected a LocalizationResult or its JSON record (with 'name' and 'success')")
    return dict(result)


def read_results(path: str | Path) -> dict[str, dict[str, Any]]:
    """name → record of a results.jsonl written by ``semloc localize`` (one JSON record per line)."""
    path = Path(path)
    if not path.is_file():
        raise VizError(f"results file not found: {path}")
    out: dict[str, dict[str, Any]] = {}
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as err:
            raise VizError(f"{path}:{i}: not a JSON record ({err.msg})") from None
        if not isinstance(rec, dict) or "name" not in rec or "success" not in rec:
            raise VizError(f"{path}:{i}: not a localization record (no 'name' / 'success')")
        out[str(rec["name"])] = rec
    return out


def reference_image(references: Any, name: str) -> Any | None:
    """The picture of reference ``name``: a ``Map``'s thumbnail, a map folder's ``thumbnails/``, a
    folder of the reference photos, or a callable name → path / array. None when there is none."""
    if references is None:
        return None
    if callable(references) and not hasattr(references, "thumbnail"):
        return references(name)
    if hasattr(references, "thumbnail"):
        return references.thumbnail(name)
    root = Path(references)
    thumb = root / "thumbnails" / Path(name).with_suffix(".jpg")
    if thumb.is_file():
        return thumb
    photo = root / name
    return photo if photo.is_file() else None


def plot_localization(
    result: Any,
    query_image: Any,
    references: Any = None,
    *,
    max_references: int = 4,
    max_side: int | None = DEFAULT_MAX_SIDE,
) -> Figure:
    """A localization result: the query with its inlier keypoints (green) beside its retrieved
    references in rank order; the references that were matched are framed green, the others grey.

    ``result``: a ``LocalizationResult`` or its JSON record; ``query_image``: the photo (path or
    array, upright); ``references``: where reference pictures come from (see :func:`reference_image`;
    a reference without one is drawn as an empty panel with its name).
    """
    rec = result_record(result)
    retrieved = [str(r) for r in rec.get("retrieved") or []][:max_references]
    matched = {str(r) for r in rec.get("matched") or []}
    fig = new_figure(1.0 + 2.6 * (1.25 + len(retrieved)), 4.2)
    gs = fig.add_gridspec(1, 1 + len(retrieved), width_ratios=[1.25] + [1.0] * len(retrieved))
    ax = fig.add_subplot(gs[0, 0])
    size = rec.get("image_size") or None
    frame = _show(ax, query_image, tuple(size) if size and len(size) == 2 else None, max_side)
    inl = np.asarray(rec.get("inliers") or np.zeros((0, 2)), np.float64).reshape(-1, 2)
    if len(inl):
        ax.scatter(inl[:, 0], inl[:, 1], s=10, c=[rgb(INLIER)], edgecolors="none")
    _frame_axes(ax, [(0.0, frame)])
    if rec["success"]:
        centre = ", ".join(f"{c:.2f}" for c in rec.get("center") or [])
        head = f"{rec['name']}: localized, {rec.get('num_inliers', len(inl))} inliers\ncentre ({centre})"
    else:
        head = f"{rec['name']}: NOT localized\n{str(rec.get('reason', ''))[:60]}"
    ax.set_title(head, fontsize=9)
    for k, name in enumerate(retrieved):
        rax = fig.add_subplot(gs[0, k + 1])
        picture = reference_image(references, name)
        if picture is not None:
            pixels, _ = load_image(picture, max_side)
            rax.imshow(pixels)
        else:
            rax.text(0.5, 0.5, "no picture", ha="center", va="center", transform=rax.transAxes, fontsize=8)
        rax.set_xticks([])
        rax.set_yticks([])
        used = name in matched
        for spine in rax.spines.values():
            spine.set_visible(True)
            spine.set_color(rgb(INLIER) if used else (0.6, 0.6, 0.6))
            spine.set_linewidth(4 if used else 1.5)
            spine.set_linestyle("-" if used else "--")
        rax.set_title(f"#{k + 1} {name}\n{'matched' if used else 'not matched'}", fontsize=8)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.02, top=0.86, wspace=0.05)
    return fig
