"""The static city: a grid of blocks with roads, sidewalks, buildings, street furniture, trees and a park.

Layout (world frame x east, y north, z up, metres): street centre lines at ``x_i = i·(bx + S)``
(``i = 0..blocks_x``) and ``y_j = j·(by + S)``, with ``S = road + 2·sidewalk``; block ``(i, j)`` fills
the square between them. Buildings stand on the inner sidewalk edge facing the street; gaps hold
walls, fences or hedges. Outside the grid lies a park with trees, hedges and a row of backdrop
buildings, all under a sky dome. Every object carries a Cityscapes class name.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from semloc.synth import textures as tx
from semloc.synth.config import WorldConfig
from semloc.synth.geometry import Part, SceneObject, blob, box, cylinder, merge_parts, quad, upright_quad

logger = logging.getLogger(__name__)

SIDEWALK_HEIGHT = 0.12
TERRAIN_Z = -0.03
SKY_RADIUS = 480.0
SIDE_TEXTURES = 6  # size of the pool of side-wall textures


@dataclass
class Leg:
    """A straight street traversal: centre line from ``start`` to ``end`` (2D)."""

    start: np.ndarray
    end: np.ndarray

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.end - self.start))

    @property
    def direction(self) -> np.ndarray:
        d = self.end - self.start
        return d / np.linalg.norm(d)

    @property
    def left(self) -> np.ndarray:
        d = self.direction
        return np.array([-d[1], d[0]])


@dataclass
class StreetSegment:
    """A road segment between two intersections; ``axis`` 0 = along x, 1 = along y."""

    axis: int
    coord: float  # the fixed coordinate (y of an x-street)
    lo: float  # extent along the axis (between the intersection squares)
    hi: float


@dataclass
class World:
    config: WorldConfig
    seed: int
    bank: tx.TextureBank
    objects: list[SceneObject]
    segments: list[StreetSegment]
    legs: list[Leg]
    lamps: list[np.ndarray]  # light positions (3D)
    center: np.ndarray
    static_points: list[np.ndarray] = field(default_factory=list)  # 2D trunks/poles dynamic objects must avoid

    @property
    def route_length(self) -> float:
        return sum(leg.length for leg in self.legs)


class _Builder:
    def __init__(self, conf: WorldConfig, seed: int):
        self.conf = conf
        self.seed = seed
        self.rng = np.random.default_rng([seed, tx.stable_seed("world")])
        self.bank = tx.TextureBank(seed)
        self.objects: list[SceneObject] = []
        self.lamps: list[np.ndarray] = []
        self.static_points: list[np.ndarray] = []
        self.d = conf.texture_density
        R, sw = conf.road_width, conf.sidewalk_width
        self.R, self.sw, self.S = R, sw, R + 2 * sw
        bx, by = conf.block_size
        self.xs = np.arange(conf.blocks_x + 1) * (bx + self.S)
        self.ys = np.arange(conf.blocks_y + 1) * (by + self.S)
        self._shared_textures()

    # -- helpers ------------------------------------------------------------------------------

    def add(self, label: str, parts: list[Part], kind: str) -> SceneObject:
        obj = SceneObject(label=label, parts=merge_parts(parts), instance=len(self.objects) + 1, kind=kind)
        self.objects.append(obj)
        return obj

    def _shared_textures(self) -> None:
        b, r = self.bank, lambda k: self.bank.rng(k)
        g = int(4 * self.d)
        b.add_seasonal("grass", lambda s: tx.grass(r(("grass", s)), g, s))
        b.add_seasonal("foliage", lambda s: tx.foliage(r(("foliage", s)), 128, s))
        b.add_seasonal("hedge", lambda s: tx.foliage(r(("hedge", s)), 128, s if s != "winter" else "winter", 0.8))
        b.add("bark", tx.bark(r("bark")))
        b.add("metal", tx.metal(r("metal")))
        b.add("pole_green", tx.metal(r("pole_green"), colour=(0.18, 0.26, 0.22)))
        b.add("concrete", tx.concrete(r("concrete"), 128, joints=0.5))
        b.add("stone_wall", tx.concrete(r("stone_wall"), 128, colour=(0.55, 0.5, 0.45), joints=0.2))
        b.add("planks", tx.planks(r("planks")))
        b.add("curb", tx.concrete(r("curb"), 64, colour=(0.55, 0.55, 0.55), joints=0.5))
        b.add(
            "asphalt",
            tx.to_uint8(tx.asphalt(r("asphalt"), int(self.R * self.d * 0.5), int(self.R * self.d * 0.5), self.d * 0.5)),
        )
        b.add_seasonal(
            "roof",
            lambda s: tx.snow_cover(r(("roof", s)), tx.roof(r("roof")), 0.95) if s == "winter" else tx.roof(r("roof")),
        )
        b.add("lamp_head", tx.metal(r("lamp_head"), 32, colour=(0.9, 0.88, 0.8)))
        light, emit = tx.traffic_light()
        b.add("traffic_light", light)
        b.add("traffic_light#emit", emit)
        b.add("lamp_head#emit", np.full((8, 8, 3), 255, np.uint8))
        b.add("railing", tx.metal(r("railing"), 64, colour=(0.2, 0.2, 0.22)))
        for kind in ("speed", "arrow", "stop", "warning"):
            b.add(f"sign_{kind}", tx.traffic_sign(r(("sign", kind)), kind))

    def _seasonal_ground(self, key: str, img: np.ndarray, snow: float, leaves: float, road: bool = False) -> str:
        """Register a ground texture whose autumn/winter looks are derived from the summer one.

        ``road``: snow piles up along both edges and stays off the wheel tracks of each lane.
        """
        bank = self.bank

        def variant(season: str) -> np.ndarray:
            if season == "winter":
                weight = None
                if road:
                    across = np.linspace(0.0, self.R, img.shape[0])
                    edge = np.exp(-np.minimum(across, self.R - across) / 1.0)
                    tracks = sum(
                        np.exp(-(((across - c) / 0.35) ** 2))
                        for c in (self.R * 0.3, self.R * 0.42, self.R * 0.58, self.R * 0.7)
                    )
                    weight = np.clip(1.6 * edge - 0.9 * tracks, -1, 1)
                return tx.snow_cover(bank.rng((key, season)), img, snow, cell=self.d * 1.2, row_weight=weight)
            if season == "autumn" and leaves > 0:
                return tx.leaf_litter(bank.rng((key, season)), img, leaves)
            return img

        return bank.add_seasonal(key, variant)

    # -- ground -------------------------------------------------------------------------------

    def build_ground(self) -> list[StreetSegment]:
        R, sw = self.R, self.sw
        xs, ys = self.xs, self.ys
        segs: list[StreetSegment] = []
        for axis, lines, cross in ((0, ys, xs), (1, xs, ys)):
            for c in lines:
                for a0, a1 in zip(cross[:-1], cross[1:]):
                    segs.append(StreetSegment(axis, float(c), float(a0 + R / 2), float(a1 - R / 2)))
        for k, s in enumerate(segs):
            length = s.hi - s.lo
            key = self._seasonal_ground(
                f"road{k}", tx.road(self.bank.rng(("road", k)), length, R, self.d * 0.8), 0.4, 0.08, road=True
            )
            if s.axis == 0:
                part = quad((s.lo, s.coord - R / 2, 0), (length, 0, 0), (0, R, 0), key, uv_rect=(0, 0, 1, 1))
            else:
                part = quad((s.coord + R / 2, s.lo, 0), (0, length, 0), (-R, 0, 0), key, uv_rect=(0, 0, 1, 1))
            self.add("road", [part], "road")
        key = self._seasonal_ground("asphalt_plain", self.bank.get("asphalt"), 0.3, 0.0, road=True)
        for x in xs:
            for y in ys:
                self.add(
                    "road",
                    [quad((x - R / 2, y - R / 2, 0), (R, 0, 0), (0, R, 0), key, uv_scale=(R / 2, R / 2))],
                    "intersection",
                )
        # sidewalk strips: along both sides of every segment, plus the corners around the intersections
        for k, s in enumerate(segs):
            for side in (-1, 1):
                self._sidewalk(s, side, f"sw{k}_{side}")
        for x in xs:
            for y in ys:
                for cx in (-1, 1):
                    for cy in (-1, 1):
                        x0, y0 = x + cx * R / 2, y + cy * R / 2
                        lo = (min(x0, x0 + cx * sw), min(y0, y0 + cy * sw), TERRAIN_Z)
                        hi = (max(x0, x0 + cx * sw), max(y0, y0 + cy * sw), SIDEWALK_HEIGHT)
                        self.add("sidewalk", box(lo, hi, {"+z": "sw_corner", "*": "curb"}, uv_scale=2.0), "sidewalk")
        self.bank.add("sw_corner", tx.sidewalk(self.bank.rng("sw_corner"), 4.0, 4.0, self.d * 0.8))
        # courtyards (block interiors) and the park around the city
        bx, by = self.conf.block_size
        for i in range(len(xs) - 1):
            for j in range(len(ys) - 1):
                x0, y0 = xs[i] + self.S / 2, ys[j] + self.S / 2
                self.add(
                    "terrain",
                    [quad((x0, y0, SIDEWALK_HEIGHT - 0.01), (bx, 0, 0), (0, by, 0), "grass", uv_scale=(4, 4))],
                    "courtyard",
                )
        c = self.center
        half = SKY_RADIUS * 1.05
        self.add(
            "terrain",
            [quad((c[0] - half, c[1] - half, TERRAIN_Z), (2 * half, 0, 0), (0, 2 * half, 0), "grass", uv_scale=(4, 4))],
            "park",
        )
        return segs

    @property
    def center(self) -> np.ndarray:
        return np.array([self.xs[-1] / 2, self.ys[-1] / 2])

    def _sidewalk(self, s: StreetSegment, side: int, key: str) -> None:
        """Sidewalk strip on one side (-1: lower coordinate) of a segment; the curb faces the road."""
        R, sw, length = self.R, self.sw, s.hi - s.lo
        img = tx.sidewalk(self.bank.rng(("sidewalk", key)), length, sw, self.d * 0.8)
        tex = self._seasonal_ground(key, img, 0.75, 0.25)
        z, e = SIDEWALK_HEIGHT, s.coord + side * R / 2  # top height, coordinate of the road edge
        along = np.array([1.0, 0, 0]) if s.axis == 0 else np.array([0, 1.0, 0])
        out = np.array([0, side, 0.0]) if s.axis == 0 else np.array([side, 0, 0.0])  # away from the road
        mid = (s.lo + s.hi) / 2
        edge = (np.array([mid, e, 0.0]) if s.axis == 0 else np.array([e, mid, 0.0])) + np.array([0, 0, TERRAIN_Z])
        # top: v runs away from the road (curb rows of the texture at v = 0), u along the street with u × v = +z
        u = along if np.cross(along, out)[2] > 0 else -along
        origin = edge - u * length / 2 + np.array([0, 0, z - TERRAIN_Z])
        top = quad(origin, u * length, out * sw, tex, uv_rect=(0, 0, 1, 1))
        curb = upright_quad(edge, length, z - TERRAIN_Z, -out, "curb")
        back = upright_quad(edge + out * sw, length, z - TERRAIN_Z, out, "curb")
        self.add("sidewalk", [top, curb, back], "sidewalk")

    # -- buildings ----------------------------------------------------------------------------

    def build_blocks(self) -> None:
        conf, rng = self.conf, self.rng
        bx, by = conf.block_size
        for i in range(len(self.xs) - 1):
            for j in range(len(self.ys) - 1):
                x0, y0 = self.xs[i] + self.S / 2, self.ys[j] + self.S / 2
                x1, y1 = x0 + bx, y0 + by
                depth = rng.uniform(conf.building_depth[0], conf.building_depth[1])
                depth = min(depth, by / 2 - 2, bx / 2 - 2)
                # facade frame per side: (origin of the run, run direction, outward normal, run length)
                self._row((x0, y0), (1, 0), (0, -1), bx, depth, f"b{i}_{j}s")
                self._row((x1, y1), (-1, 0), (0, 1), bx, depth, f"b{i}_{j}n")
                self._row((x1, y0 + depth), (0, 1), (1, 0), by - 2 * depth, depth, f"b{i}_{j}e")
                self._row((x0, y1 - depth), (0, -1), (-1, 0), by - 2 * depth, depth, f"b{i}_{j}w")

    def _row(self, origin, run, normal, length: float, depth: float, key: str) -> None:
        conf, rng = self.conf, self.rng
        o, r, n = np.array(origin, float), np.array(run, float), np.array(normal, float)
        pos, k = 0.0, 0
        while length - pos > 2.0:
            w = rng.uniform(conf.building_width[0], conf.building_width[1])
            if length - pos - w < conf.building_width[0]:
                w = length - pos
            if rng.random() < conf.gap_prob and 0 < pos and length - pos - w > 0:
                w = min(rng.uniform(4.0, 8.0), length - pos)
                self._gap(o + r * pos, r, n, w, f"{key}{k}")
            else:
                d = depth * rng.uniform(0.75, 1.0) if rng.random() < 0.3 else depth
                self._building(o + r * pos, r, n, w, d, f"{key}{k}")
            pos += w
            k += 1

    def _building(self, corner, r, n, width: float, depth: float, key: str, detail: float = 1.0) -> None:
        """A building whose street facade starts at ``corner`` and runs ``width`` along ``r``; ``n`` points out.

        ``detail`` scales the texture density (backdrop buildings far away need less).
        """
        conf, rng, d = self.conf, self.rng, self.d * detail
        floors = int(rng.integers(conf.floors[0], conf.floors[1] + 1))
        height = floors * conf.floor_height + rng.uniform(0.3, 1.2)
        img, win_ids, layout = tx.facade(self.bank.rng(("facade", key)), width, height, floors, conf.floor_height, d)
        fkey = self.bank.add(f"facade_{key}", img)
        self.bank.add(f"facade_{key}#win", win_ids)
        skey = self._side_texture(int(rng.integers(SIDE_TEXTURES)), detail)
        p0 = np.append(corner, 0.0)
        p1 = p0 + np.append(r, 0) * width - np.append(n, 0) * depth
        lo, hi = np.minimum(p0, p1), np.maximum(p0, p1)
        hi[2] = height
        front = {(0, -1): "-y", (0, 1): "+y", (1, 0): "+x", (-1, 0): "-x"}[(int(n[0]), int(n[1]))]
        textures = {f: skey for f in ("-y", "+x", "+y", "-x")}
        textures[front] = fkey
        textures["+z"] = "roof"
        rects = {f: (0, 0, 1, 1) for f in ("-y", "+x", "+y", "-x")}
        parts = box(
            lo,
            hi,
            textures,
            uv_rects=rects,
            uv_scale={"+z": (4.0, 4.0)},
            faces=("-y", "+x", "+y", "-x", "+z"),
            emissive="",
        )
        for p in parts:
            if p.texture == fkey:
                p.emissive = f"facade_{key}#win"
        parts += self._balconies(p0, np.append(r, 0), np.append(n, 0), layout)
        self.add("building", parts, "building")

    def _side_texture(self, k: int, detail: float) -> str:
        """One of a small pool of side/back wall textures (seen obliquely; sharing them saves draw calls)."""
        key = f"side{k}_{detail:.2f}"
        if key not in self.bank:
            self.bank.add(key, tx.side_wall(self.bank.rng(("side", k)), 12.0, 16.0, self.d * detail))
        return key

    def _balconies(self, origin, r, n, layout: tx.FacadeLayout) -> list[Part]:
        parts: list[Part] = []
        fh = self.conf.floor_height
        for x0, z0, x1, _ in layout.windows:
            k = int(round((z0 - 0.9) / fh))
            if k not in layout.balcony_rows:
                continue
            a0, a1, zb = x0 - 0.35, x1 + 0.35, k * fh
            c0 = origin + r * a0 + np.array([0, 0, zb - 0.02])
            c1 = origin + r * a1 + n * 0.9 + np.array([0, 0, zb + 0.14])
            parts += box(np.minimum(c0, c1), np.maximum(c0, c1), "concrete", uv_scale=1.0)
            c2 = origin + r * a0 + n * 0.84 + np.array([0, 0, zb + 0.14])
            c3 = origin + r * a1 + n * 0.9 + np.array([0, 0, zb + 1.05])
            parts += box(np.minimum(c2, c3), np.maximum(c2, c3), "railing", uv_scale=0.5)
        return parts

    def _gap(self, corner, r, n, width: float, key: str) -> None:
        """A courtyard entrance: a wall, a fence or a hedge along the facade line."""
        choice = self.rng.choice(["wall", "fence", "hedge"])
        p0 = np.append(corner, 0.0) - np.append(n, 0) * 0.1
        thick = {"wall": 0.3, "fence": 0.08, "hedge": 0.8}[choice]
        h = {
            "wall": self.rng.uniform(1.2, 2.2),
            "fence": self.rng.uniform(1.4, 1.9),
            "hedge": self.rng.uniform(1.1, 1.8),
        }[choice]
        p1 = p0 + np.append(r, 0) * width - np.append(n, 0) * thick
        lo, hi = np.minimum(p0, p1), np.maximum(p0, p1)
        hi[2] = h
        if choice == "wall":
            self.add("wall", box(lo, hi, "stone_wall", uv_scale=2.0), "wall")
        elif choice == "fence":
            self.add("fence", box(lo, hi, "planks", uv_scale=1.5), "fence")
        else:
            self.add("vegetation", box(lo, hi, "hedge", uv_scale=1.5), "hedge")

    # -- street furniture and trees -------------------------------------------------------------

    def build_furniture(self, segs: list[StreetSegment]) -> None:
        conf, rng = self.conf, self.rng
        R = self.R
        for s in segs:
            for side in (-1, 1):

                def along(a: float, off: float, s=s, side=side) -> np.ndarray:
                    """Point on this sidewalk: ``a`` along the street, ``off`` metres from the curb."""
                    c = s.coord + side * (R / 2 + off)
                    return np.array([a, c]) if s.axis == 0 else np.array([c, a])

                lamp_pos = np.arange(s.lo + 4 + (side > 0) * conf.lamp_spacing / 2, s.hi - 3, conf.lamp_spacing)
                for a in lamp_pos:
                    self._lamp(along(a, 0.45), s.axis, side)
                    if rng.random() < conf.sign_prob:
                        self._sign(along(a + 1.5, 0.35), s.axis, side)
                if conf.tree_spacing > 0:
                    a = s.lo + rng.uniform(3, conf.tree_spacing)
                    while a < s.hi - 3:
                        if np.min(np.abs(lamp_pos - a), initial=99) > 3.0:
                            self._tree(along(a, 0.7), scale=rng.uniform(0.8, 1.15))
                        a += conf.tree_spacing * rng.uniform(0.6, 1.4)
        for x in self.xs:
            for y in self.ys:
                for cx, cy in ((-1, -1), (1, 1)):
                    if rng.random() < 0.6:
                        self._traffic_light(np.array([x + cx * (R / 2 + 0.5), y + cy * (R / 2 + 0.5)]), cx, cy)

    def _lamp(self, p2, axis: int, side: int) -> None:
        """A street lamp: pole, arm over the road and a head that shines at night."""
        h = 6.0
        toward = -side * (np.array([0, 1.0]) if axis == 0 else np.array([1.0, 0]))
        base = np.append(p2, 0.0)
        parts = cylinder(base, 0.09, h, "pole_green", segments=8, radius_top=0.06)
        tip = base + np.append(toward, 0) * 1.4 + np.array([0, 0, h])
        lo = np.minimum(base + np.array([0, 0, h - 0.08]), tip + np.array([0, 0, 0.0]))
        hi = np.maximum(base + np.array([0, 0, h]), tip)
        lo[:2] -= 0.05
        hi[:2] += 0.05
        parts += box(lo, hi, "pole_green", uv_scale=1.0)
        head_lo = tip - np.array([0.3, 0.3, 0.22])
        head_hi = tip + np.array([0.3, 0.3, 0.0])
        parts += box(head_lo, head_hi, "lamp_head", uv_scale=0.6, emissive="lamp_head#emit")
        self.add("pole", parts, "lamp")
        self.lamps.append(tip - np.array([0, 0, 0.35]))
        self.static_points.append(p2)

    def _sign(self, p2, axis: int, side: int) -> None:
        """A traffic sign on its own pole, facing along the street (one way or the other)."""
        base = np.append(p2, 0.0)
        self.add("pole", cylinder(base, 0.04, 2.3, "metal", segments=6), "sign_pole")
        kind = str(self.rng.choice(["speed", "arrow", "stop", "warning"]))
        along = (np.array([1.0, 0, 0]) if axis == 0 else np.array([0, 1.0, 0])) * self.rng.choice([-1, 1])
        c = base + np.array([0, 0, 2.3])
        front = upright_quad(c + along * 0.03, 0.6, 0.6, along, f"sign_{kind}", uv_rect=(0, 0, 1, 1))
        back = upright_quad(c - along * 0.03, 0.6, 0.6, -along, "metal", uv_scale=(0.6, 0.6))
        self.add("traffic sign", [front, back], "sign")
        self.static_points.append(p2)

    def _traffic_light(self, p2, cx: int, cy: int) -> None:
        base = np.append(p2, 0.0)
        self.add("pole", cylinder(base, 0.07, 3.2, "metal", segments=8), "light_pole")
        c = base + np.array([0, 0, 3.2])
        lo, hi = c - np.array([0.16, 0.16, 0.0]), c + np.array([0.16, 0.16, 0.95])
        faces = {
            "-x": "traffic_light",
            "+x": "traffic_light",
            "-y": "traffic_light",
            "+y": "traffic_light",
            "+z": "metal",
        }
        parts = box(
            lo, hi, faces, uv_rects={f: (0, 0, 1, 1) for f in ("-x", "+x", "-y", "+y")}, emissive="traffic_light#emit"
        )
        self.add("traffic light", parts, "traffic_light")
        self.static_points.append(p2)

    def _tree(self, p2, scale: float = 1.0) -> None:
        rng = self.rng
        base = np.append(p2, 0.0)
        trunk_h = rng.uniform(2.6, 3.6) * scale
        parts = cylinder(base, 0.18 * scale, trunk_h, "bark", segments=8, radius_top=0.12 * scale)
        r = np.array([rng.uniform(1.8, 2.6), rng.uniform(1.8, 2.6), rng.uniform(1.6, 2.3)]) * scale
        centre = base + np.array([0, 0, trunk_h + r[2] * 0.7])
        parts.append(blob(centre, r, "foliage", rng, seasons=("summer", "autumn")))
        if rng.random() < 0.5:
            off = rng.uniform(-1, 1, 3) * r * 0.5
            parts.append(blob(centre + off, r * 0.7, "foliage", rng, seasons=("summer", "autumn")))
        for k in range(int(rng.integers(5, 9))):  # bare branches (winter)
            length = rng.uniform(1.2, 2.4) * scale
            branch = cylinder(
                (0, 0, 0), 0.06 * scale, length, "bark", segments=5, radius_top=0.02, caps=False, seasons=("winter",)
            )
            tilt, yaw = rng.uniform(0.4, 1.0), k * 2 * np.pi / 7 + rng.uniform(-0.3, 0.3)
            ct, st, cy_, sy = np.cos(tilt), np.sin(tilt), np.cos(yaw), np.sin(yaw)
            Ry = np.array([[ct, 0, st], [0, 1, 0], [-st, 0, ct]])
            Rz = np.array([[cy_, -sy, 0], [sy, cy_, 0], [0, 0, 1]])
            T = np.eye(4)
            T[:3, :3] = Rz @ Ry
            T[:3, 3] = base + np.array([0, 0, trunk_h * rng.uniform(0.7, 1.0)])
            parts += [b.transformed(T) for b in branch]
        self.add("vegetation", parts, "tree")
        self.static_points.append(p2)

    # -- outskirts ----------------------------------------------------------------------------

    def build_park(self) -> None:
        rng = self.rng
        x0, x1 = self.xs[0] - self.S / 2, self.xs[-1] + self.S / 2
        y0, y1 = self.ys[0] - self.S / 2, self.ys[-1] + self.S / 2
        perim = 2 * (x1 - x0 + y1 - y0)
        for _ in range(int(perim / 9)):
            side = rng.integers(4)
            dist = rng.uniform(4, 30)
            if side == 0:
                p = np.array([rng.uniform(x0 - 30, x1 + 30), y0 - dist])
            elif side == 1:
                p = np.array([rng.uniform(x0 - 30, x1 + 30), y1 + dist])
            elif side == 2:
                p = np.array([x0 - dist, rng.uniform(y0, y1)])
            else:
                p = np.array([x1 + dist, rng.uniform(y0, y1)])
            if rng.random() < 0.75:
                self._tree(p, scale=rng.uniform(0.9, 1.5))
            else:
                length, yaw_axis = rng.uniform(3, 9), rng.integers(2)
                size = np.array([length, 1.0]) if yaw_axis == 0 else np.array([1.0, length])
                lo = np.append(p - size / 2, TERRAIN_Z)
                hi = np.append(p + size / 2, rng.uniform(0.9, 1.6))
                self.add("vegetation", box(lo, hi, "hedge", uv_scale=1.5), "hedge")
        # backdrop buildings facing the city
        for k, (o, r, n, length) in enumerate(
            (
                ((x1 + 45, y0 - 40), (-1, 0), (0, 1), x1 - x0 + 90),
                ((x0 - 45, y1 + 40), (1, 0), (0, -1), x1 - x0 + 90),
                ((x0 - 45, y0 - 40), (0, 1), (1, 0), y1 - y0 + 80),
                ((x1 + 45, y1 + 40), (0, -1), (-1, 0), y1 - y0 + 80),
            )
        ):
            pos = 0.0
            while pos < length - 6:
                w = min(rng.uniform(12, 25), length - pos)
                self._building(
                    np.array(o, float) + np.array(r, float) * pos,
                    np.array(r, float),
                    np.array(n, float),
                    w,
                    12.0,
                    f"far{k}_{int(pos)}",
                    detail=0.35,
                )
                pos += w

    def build_sky(self) -> None:
        """A dome (to 12° below the horizon) whose texture is chosen per condition (key ``sky``)."""
        n_az, n_el = 48, 16
        az = np.linspace(0, 2 * np.pi, n_az + 1)
        el = np.linspace(np.radians(-12), np.pi / 2, n_el + 1)
        A, E = np.meshgrid(az, el)
        c = np.append(self.center, 0.0)
        dirs = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1)
        pos = c + dirs * SKY_RADIUS
        uvs = np.stack([A / (2 * np.pi), (E - el[0]) / (el[-1] - el[0])], -1)
        idx = np.arange((n_el + 1) * (n_az + 1)).reshape(n_el + 1, n_az + 1)
        faces = []
        for i in range(n_el):
            for j in range(n_az):
                a, b, cc, dd = idx[i, j], idx[i, j + 1], idx[i + 1, j + 1], idx[i + 1, j]
                faces += [[a, cc, b], [a, dd, cc]]  # counter-clockwise seen from inside
        part = Part(
            pos.reshape(-1, 3).astype(np.float32),
            (-dirs).reshape(-1, 3).astype(np.float32),
            uvs.reshape(-1, 2).astype(np.float32),
            np.array(faces, np.uint32),
            "sky",
            emissive="sky",
        )
        self.objects.append(SceneObject("sky", [part], instance=len(self.objects) + 1, kind="sky"))


def build_world(conf: WorldConfig, seed: int) -> World:
    """Generate the static city (deterministic in ``conf`` and ``seed``)."""
    b = _Builder(conf, seed)
    segs = b.build_ground()
    b.build_blocks()
    b.build_furniture(segs)
    b.build_park()
    b.build_sky()
    legs = route_legs(b.xs, b.ys)
    logger.info("world: %d objects, %d lamps, route %.0f m", len(b.objects), len(b.lamps), sum(l.length for l in legs))
    return World(conf, seed, b.bank, b.objects, segs, legs, b.lamps, np.append(b.center, 0.0), b.static_points)


def route_legs(xs: np.ndarray, ys: np.ndarray) -> list[Leg]:
    """Traversals of the interior streets (border streets when there is no interior one), alternating direction."""
    legs: list[Leg] = []
    inner_y = ys[1:-1] if len(ys) > 2 else ys[:1]
    inner_x = xs[1:-1] if len(xs) > 2 else xs[:1]
    for k, y in enumerate(inner_y):
        a, b = np.array([xs[0], y]), np.array([xs[-1], y])
        legs.append(Leg(a, b) if k % 2 == 0 else Leg(b, a))
    for k, x in enumerate(inner_x):
        a, b = np.array([x, ys[0]]), np.array([x, ys[-1]])
        legs.append(Leg(a, b) if k % 2 == 0 else Leg(b, a))
    return legs
