"""Textured mesh pieces with explicit UVs (metres-based), built with numpy.

A :class:`Part` is one triangle list with one texture; an object is a list of parts. Builders:
:func:`quad`, :func:`box`, :func:`cylinder`, :func:`blob` (a noisy sphere for tree crowns).
World frame: x east, y north, z up, metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Part:
    positions: np.ndarray  # (N, 3) float32
    normals: np.ndarray  # (N, 3) float32
    uvs: np.ndarray  # (N, 2) float32
    faces: np.ndarray  # (M, 3) uint32
    texture: str  # key in the texture bank
    seasons: tuple[str, ...] = ()  # seasons in which the part exists (empty = all)
    emissive: str = ""  # key of a night emission texture ("" = none)

    def transformed(self, T: np.ndarray) -> Part:
        R, t = T[:3, :3], T[:3, 3]
        return Part(
            (self.positions @ R.T + t).astype(np.float32),
            (self.normals @ R.T).astype(np.float32),
            self.uvs,
            self.faces,
            self.texture,
            self.seasons,
            self.emissive,
        )


@dataclass
class SceneObject:
    """One renderable object: a Cityscapes class, parts, a pose (local → world) and an instance id."""

    label: str
    parts: list[Part]
    pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    instance: int = 0
    model: str = ""  # objects with the same model share geometry and textures (identical cars)
    kind: str = ""  # fine-grained type (e.g. "tree", "lamp", "car"), informational

    @property
    def position(self) -> np.ndarray:
        return self.pose[:3, 3]


def merge_parts(parts: list[Part]) -> list[Part]:
    """Concatenate parts that share texture, emission and seasons (fewer draw calls)."""
    groups: dict[tuple, list[Part]] = {}
    for p in parts:
        groups.setdefault((p.texture, p.emissive, p.seasons), []).append(p)
    out = []
    for (tex, emis, seasons), items in groups.items():
        offset, faces = 0, []
        for p in items:
            faces.append(p.faces + offset)
            offset += len(p.positions)
        out.append(
            Part(
                np.concatenate([p.positions for p in items]).astype(np.float32),
                np.concatenate([p.normals for p in items]).astype(np.float32),
                np.concatenate([p.uvs for p in items]).astype(np.float32),
                np.concatenate(faces).astype(np.uint32),
                tex,
                seasons,
                emis,
            )
        )
    return out


def quad(origin, u_vec, v_vec, texture: str, uv_scale=(1.0, 1.0), uv_offset=(0.0, 0.0), uv_rect=None, **kw) -> Part:
    """A rectangle origin + a·u + b·v (a, b in [0, 1]); its normal is u × v (counter-clockwise front).

    UVs: ``uv_rect = (u0, v0, u1, v1)`` maps the rectangle onto that texture region; otherwise
    ``u = |u_vec| / uv_scale[0]`` repeats (texture repeats per metre given by the scale in metres).
    """
    o, u, v = (np.asarray(a, np.float64) for a in (origin, u_vec, v_vec))
    pos = np.stack([o, o + u, o + u + v, o + v])
    n = np.cross(u, v)
    n = n / max(float(np.linalg.norm(n)), 1e-12)
    if uv_rect is not None:
        u0, v0, u1, v1 = uv_rect
    else:
        u0, v0 = uv_offset
        u1 = u0 + np.linalg.norm(u) / uv_scale[0]
        v1 = v0 + np.linalg.norm(v) / uv_scale[1]
    uvs = np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    return Part(
        pos.astype(np.float32),
        np.repeat(n[None], 4, 0).astype(np.float32),
        uvs.astype(np.float32),
        faces.astype(np.uint32),
        texture,
        **kw,
    )


def upright_quad(
    center_bottom, width: float, height: float, normal, texture: str, uv_rect=None, uv_scale=(1.0, 1.0), **kw
) -> Part:
    """A vertical rectangle centred (horizontally) on ``center_bottom`` whose front faces ``normal``.

    The texture reads left to right and bottom to top for a viewer in front of it (not mirrored).
    """
    n = np.asarray(normal, np.float64)
    n = n / np.linalg.norm(n)
    up = np.array([0.0, 0.0, 1.0])
    u = np.cross(up, n)
    o = np.asarray(center_bottom, np.float64) - u * width / 2
    return quad(o, u * width, up * height, texture, uv_rect=uv_rect, uv_scale=uv_scale, **kw)


#: box faces: name -> (origin corner (unit cube), u edge, v edge); normal = u × v points outwards
_BOX_FACES = {
    "-y": ((0, 0, 0), (1, 0, 0), (0, 0, 1)),
    "+x": ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    "+y": ((1, 1, 0), (-1, 0, 0), (0, 0, 1)),
    "-x": ((0, 1, 0), (0, -1, 0), (0, 0, 1)),
    "+z": ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
    "-z": ((0, 1, 0), (1, 0, 0), (0, -1, 0)),
}


def box(
    lo,
    hi,
    textures: dict[str, str] | str,
    uv_rects: dict[str, tuple] | None = None,
    uv_scale: float | dict[str, tuple] = 2.0,
    faces: tuple[str, ...] = ("-y", "+x", "+y", "-x", "+z", "-z"),
    **kw,
) -> list[Part]:
    """An axis-aligned box [lo, hi] as one quad per face; side faces' v runs upwards.

    ``textures``: one key for all faces or per face ("-y", "+x", "+y", "-x", "+z", "-z").
    ``uv_rects``: optional texture region per face (atlas); other faces tile with ``uv_scale`` metres.
    """
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    size = hi - lo
    parts = []
    for name in faces:
        o, u, v = (np.asarray(a, np.float64) for a in _BOX_FACES[name])
        tex = textures if isinstance(textures, str) else textures.get(name, textures.get("*", ""))
        if not tex:
            continue
        rect = (uv_rects or {}).get(name)
        scale = uv_scale.get(name, (2.0, 2.0)) if isinstance(uv_scale, dict) else (uv_scale, uv_scale)
        parts.append(quad(lo + o * size, u * size, v * size, tex, uv_scale=scale, uv_rect=rect, **kw))
    return parts


def cylinder(
    center_bottom,
    radius: float,
    height: float,
    texture: str,
    segments: int = 10,
    uv_scale=(1.0, 2.0),
    caps: bool = True,
    radius_top: float | None = None,
    **kw,
) -> list[Part]:
    """A vertical cylinder (or cone frustum with ``radius_top``) with smooth normals."""
    c = np.asarray(center_bottom, np.float64)
    rt = radius if radius_top is None else radius_top
    ang = np.linspace(0, 2 * np.pi, segments + 1)
    ring = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], 1)
    bottom = c + ring * radius
    top = c + ring * rt + np.array([0, 0, height])
    pos = np.concatenate([bottom, top])
    slope = (radius - rt) / max(height, 1e-9)
    nrm = ring + np.array([0, 0, slope])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm = np.concatenate([nrm, nrm])
    circ = 2 * np.pi * max(radius, rt)
    u = ang / (2 * np.pi) * circ / uv_scale[0]
    uvs = np.concatenate([np.stack([u, np.zeros_like(u)], 1), np.stack([u, np.full_like(u, height / uv_scale[1])], 1)])
    n = segments + 1
    faces = []
    for i in range(segments):
        faces += [[i, i + 1, n + i + 1], [i, n + i + 1, n + i]]
    parts = [
        Part(
            pos.astype(np.float32),
            nrm.astype(np.float32),
            uvs.astype(np.float32),
            np.array(faces, np.uint32),
            texture,
            **kw,
        )
    ]
    if caps:
        for z, r, up in ((height, rt, 1.0), (0.0, radius, -1.0)):
            cp = c + np.array([0, 0, z])
            rim = cp + ring[:-1] * r
            p = np.concatenate([cp[None], rim])
            tri = [[0, 1 + i, 1 + (i + 1) % segments] for i in range(segments)]
            f = np.array(tri if up > 0 else [[a, c_, b] for a, b, c_ in tri], np.uint32)
            uv = (p[:, :2] - cp[:2]) / uv_scale[0] + 0.5
            parts.append(
                Part(
                    p.astype(np.float32),
                    np.tile([0, 0, up], (len(p), 1)).astype(np.float32),
                    uv.astype(np.float32),
                    f,
                    texture,
                    **kw,
                )
            )
    return parts


def blob(
    center,
    radii,
    texture: str,
    rng: np.random.Generator,
    subdivisions: int = 2,
    roughness: float = 0.18,
    uv_scale: float = 1.5,
    **kw,
) -> Part:
    """A noisy ellipsoid (tree crown, bush) with spherical UVs and flat-ish normals."""
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = np.asarray(ico.vertices, np.float64)
    bump = 1.0 + roughness * rng.uniform(-1, 1, size=(len(v), 1))
    pos = v * bump * np.asarray(radii) + np.asarray(center)
    faces = np.asarray(ico.faces, np.uint32)
    # unshare vertices so each face gets its own normal (leafy, faceted look) and seam-free UVs
    tri = pos[faces.reshape(-1)].reshape(-1, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    unit = v[faces.reshape(-1)]
    az = np.arctan2(unit[:, 1], unit[:, 0])
    el = np.arcsin(np.clip(unit[:, 2], -1, 1))
    r = float(np.mean(radii))
    uvs = np.stack([az * r / uv_scale, el * r / uv_scale], 1).reshape(-1, 3, 2)
    # keep a triangle's u contiguous across the ±pi seam
    span = uvs[:, :, 0].max(1) - uvs[:, :, 0].min(1)
    wrap = span > np.pi * r / uv_scale
    uvs[wrap, :, 0] = np.where(uvs[wrap, :, 0] < 0, uvs[wrap, :, 0] + 2 * np.pi * r / uv_scale, uvs[wrap, :, 0])
    return Part(
        tri.reshape(-1, 3).astype(np.float32),
        np.repeat(n, 3, 0).astype(np.float32),
        uvs.reshape(-1, 2).astype(np.float32),
        np.arange(len(faces) * 3, dtype=np.uint32).reshape(-1, 3),
        texture,
        **kw,
    )


def translation(x: float, y: float, z: float, yaw: float = 0.0) -> np.ndarray:
    """4×4 local → world transform: rotation ``yaw`` (radians, about z) then translation."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [x, y, z]
    return T
