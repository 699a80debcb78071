"""Dynamic objects: vehicle, cyclist and pedestrian models, re-placed in every sequence.

Models are shared between instances (a city holds only ``car_models`` distinct cars: identical
cars are what produces wrong matches on real streets). Placement is seeded per sequence and keeps
clear of the sequence's own camera positions and of trees, poles and signs.
Local model frame: x forward, y left, z up, origin on the ground at the object's centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from semloc.synth import textures as tx
from semloc.synth.config import DynamicConfig
from semloc.synth.geometry import Part, SceneObject, box, cylinder, merge_parts
from semloc.synth.world import SIDEWALK_HEIGHT, World


def _rect(region: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    """Atlas region given with v from the image top → UV rect (v from the bottom)."""
    u0, t0, u1, t1 = region
    return (u0, 1.0 - t1, u1, 1.0 - t0)


def _sub(region, a0: float, a1: float) -> tuple[float, float, float, float]:
    """Rows a0..a1 (fractions from the top) of an atlas region."""
    u0, t0, u1, t1 = region
    return (u0, t0 + (t1 - t0) * a0, u1, t0 + (t1 - t0) * a1)


def _wheel(x: float, y: float, radius: float, width: float, texture: str) -> list[Part]:
    """A wheel with its axle along y, centred at (x, y, radius)."""
    T = np.eye(4)
    T[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]  # rotate +90° about x: the cylinder's z axis → -y
    T[:3, 3] = [x, y + width / 2, radius]
    return [p.transformed(T) for p in cylinder((0, 0, 0), radius, width, texture, segments=12, uv_scale=(0.5, 0.5))]


@dataclass
class Model:
    key: str
    label: str
    parts: list[Part]
    length: float
    width: float


def vehicle_model(key: str, kind: str, rng: np.random.Generator, bank: tx.TextureBank) -> Model:
    """A car, van/truck or bus: textured boxes (body, cabin) and wheels."""
    atlas, emit = tx.vehicle_atlas(bank.rng(("vehicle", key)), "car" if kind == "car" else kind)
    tex, etex = bank.add(f"veh_{key}", atlas), bank.add(f"veh_{key}#emit", emit)
    R = tx.VEHICLE_REGIONS
    if kind == "car":
        L, W = rng.uniform(3.9, 4.8), rng.uniform(1.72, 1.88)
        hb, hc, z0 = rng.uniform(0.6, 0.75), rng.uniform(0.5, 0.62), 0.28
        body = dict(lo=(-L / 2, -W / 2, z0), hi=(L / 2, W / 2, z0 + hb))
        cab = dict(
            lo=(-L * rng.uniform(0.3, 0.38), -W * 0.44, z0 + hb), hi=(L * rng.uniform(0.1, 0.2), W * 0.44, z0 + hb + hc)
        )
        rects = {
            "-y": _rect(_sub(R["side"], 0.5, 1.0)),
            "+y": _rect(_sub(R["side"], 0.5, 1.0)),
            "+x": _rect(_sub(R["front"], 0.25, 1.0)),
            "-x": _rect(_sub(R["back"], 0.25, 1.0)),
            "+z": _rect(R["roof"]),
        }
        crects = {
            "-y": _rect(_sub(R["side"], 0.1, 0.45)),
            "+y": _rect(_sub(R["side"], 0.1, 0.45)),
            "+x": _rect(_sub(R["front"], 0.0, 0.25)),
            "-x": _rect(_sub(R["back"], 0.0, 0.25)),
            "+z": _rect(R["roof"]),
        }
        parts = box(body["lo"], body["hi"], tex, uv_rects=rects, faces=("-y", "+x", "+y", "-x", "+z"), emissive=etex)
        parts += box(cab["lo"], cab["hi"], tex, uv_rects=crects, faces=("-y", "+x", "+y", "-x", "+z"), emissive=etex)
        wr, ww = 0.32, 0.22
        label = "car"
    else:
        bus = kind == "bus"
        L = rng.uniform(10.5, 12.0) if bus else rng.uniform(5.0, 7.0)
        W = 2.5 if bus else rng.uniform(2.0, 2.3)
        H = 3.0 if bus else rng.uniform(2.3, 3.0)
        z0 = 0.35
        side = _rect(R["side"])
        rects = {"-y": side, "+y": side, "+x": _rect(R["front"]), "-x": _rect(R["back"]), "+z": _rect(R["roof"])}
        parts = box(
            (-L / 2, -W / 2, z0),
            (L / 2, W / 2, H),
            tex,
            uv_rects=rects,
            faces=("-y", "+x", "+y", "-x", "+z"),
            emissive=etex,
        )
        wr, ww = (0.48, 0.3) if bus else (0.4, 0.26)
        label = "bus" if bus else "truck"
    # wheels sample the atlas' tyre area, so the whole vehicle is one primitive (one draw call)
    u0, t0, _, _ = R["wheel"]
    for sx in (-1, 1):
        for sy in (-1, 1):
            for w in _wheel(sx * L * 0.33, sy * (W / 2 - ww / 2), wr, ww, tex):
                w.uvs[:] = (u0 + 0.01, 1.0 - t0 - 0.01)
                w.emissive = etex
                parts.append(w)
    return Model(key, label, merge_parts(parts), L, W)


def _person_parts(tex: str, seated: float = 0.0) -> list[Part]:
    """A pedestrian (or, with ``seated`` = saddle height, a rider) from boxes; ~1.75 m tall standing."""
    P = tx.PERSON_REGIONS
    shirt, trousers, head = _rect(P["shirt"]), _rect(P["trousers"]), P["head"]
    head_rects = {f: _rect((q / 4, head[1], (q + 1) / 4, head[3])) for q, f in enumerate(("+x", "+y", "-x", "-y"))}
    head_rects["+z"] = _rect((0.3, head[1], 0.4, head[1] + 0.05))
    parts: list[Part] = []
    hip = 0.88 if not seated else seated
    if not seated:
        for y in (-0.1, 0.1):
            parts += box(
                (-0.08, y - 0.075, 0.0),
                (0.08, y + 0.075, hip),
                tex,
                uv_rects={f: trousers for f in "-y +x +y -x +z -z".split()},
            )
    else:
        for y in (-0.12, 0.12):
            parts += box(
                (-0.05, y - 0.075, hip - 0.05),
                (0.4, y + 0.075, hip + 0.1),
                tex,
                uv_rects={f: trousers for f in "-y +x +y -x +z -z".split()},
            )
            parts += box(
                (0.3, y - 0.06, hip - 0.58),
                (0.42, y + 0.06, hip - 0.05),
                tex,
                uv_rects={f: trousers for f in "-y +x +y -x +z -z".split()},
            )
    top = hip + 0.6
    parts += box((-0.11, -0.2, hip), (0.11, 0.2, top), tex, uv_rects={f: shirt for f in "-y +x +y -x +z -z".split()})
    arm_x = (-0.05, 0.05) if not seated else (0.0, 0.45)
    for y in (-0.26, 0.26):
        lo_z = hip + 0.02 if not seated else top - 0.2
        parts += box(
            (arm_x[0], y - 0.05, lo_z),
            (arm_x[1], y + 0.05, top - 0.02),
            tex,
            uv_rects={f: shirt for f in "-y +x +y -x +z -z".split()},
        )
    parts += box(
        (-0.1, -0.09, top + 0.02),
        (0.1, 0.09, top + 0.27),
        tex,
        uv_rects=head_rects,
        faces=("-y", "+x", "+y", "-x", "+z"),
    )
    return parts


def person_model(key: str, bank: tx.TextureBank, seated: float = 0.0) -> Model:
    tex_key = f"person_{key.split('_')[-1]}"
    if tex_key not in bank:
        bank.add(tex_key, tx.person_atlas(bank.rng(("person", tex_key))))
    return Model(key, "rider" if seated else "person", merge_parts(_person_parts(tex_key, seated)), 0.4, 0.5)


def two_wheeler_model(key: str, motor: bool, bank: tx.TextureBank, rng: np.random.Generator) -> Model:
    colour = tuple(rng.uniform(0.1, 0.9, 3))
    tex = bank.add(f"frame_{key}", tx.metal(bank.rng(("frame", key)), 32, colour=colour))
    r, w = (0.32, 0.12) if motor else (0.34, 0.04)
    parts = _wheel(-0.55, 0.0, r, w, "tyre") + _wheel(0.55, 0.0, r, w, "tyre")
    if motor:
        parts += box((-0.6, -0.2, 0.35), (0.5, 0.2, 0.8), tex, uv_scale=0.5)
        parts += box((-0.5, -0.14, 0.8), (0.1, 0.14, 0.9), "tyre", uv_scale=0.5)  # seat
        parts += box((0.45, -0.35, 0.95), (0.55, 0.35, 1.0), tex, uv_scale=0.5)  # handlebar
        parts += box((0.45, -0.04, 0.3), (0.55, 0.04, 1.0), tex, uv_scale=0.5)
    else:
        parts += box((-0.45, -0.02, 0.68), (0.45, 0.02, 0.72), tex, uv_scale=0.5)  # top tube
        parts += box((-0.58, -0.02, 0.3), (-0.1, 0.02, 0.34), tex, uv_scale=0.5)  # chain stay
        parts += box((-0.2, -0.02, 0.3), (-0.16, 0.02, 0.88), tex, uv_scale=0.5)  # seat tube
        parts += box((-0.3, -0.08, 0.88), (-0.06, 0.08, 0.92), "tyre", uv_scale=0.5)  # saddle
        parts += box((0.5, -0.02, 0.3), (0.54, 0.02, 1.0), tex, uv_scale=0.5)  # fork
        parts += box((0.48, -0.3, 1.0), (0.56, 0.3, 1.04), tex, uv_scale=0.5)  # handlebar
    return Model(key, "motorcycle" if motor else "bicycle", merge_parts(parts), 1.8, 0.7)


class ModelLibrary:
    """The city's vehicle and people models (built once per world)."""

    def __init__(self, conf: DynamicConfig, bank: tx.TextureBank, seed: int):
        rng = np.random.default_rng([seed, tx.stable_seed("models")])
        if "tyre" not in bank:
            bank.add("tyre", tx.metal(bank.rng("tyre"), 32, colour=(0.07, 0.07, 0.075)))
        self.cars = [vehicle_model(f"car{i}", "car", rng, bank) for i in range(max(conf.car_models, 1))]
        self.large = [
            vehicle_model("van0", "truck", rng, bank),
            vehicle_model("truck1", "truck", rng, bank),
            vehicle_model("bus0", "bus", rng, bank),
        ]
        self.people = [person_model(f"walk_{i}", bank) for i in range(max(conf.person_models, 1))]
        self.riders = [person_model(f"ride_{i}", bank, seated=0.9) for i in range(max(conf.person_models, 1))]
        self.bikes = [
            two_wheeler_model("bike0", False, bank, rng),
            two_wheeler_model("bike1", False, bank, rng),
            two_wheeler_model("moto0", True, bank, rng),
        ]


def _pose(p2: np.ndarray, yaw: float, z: float = 0.0, scale: float = 1.0) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) * scale
    T[:3, 3] = [p2[0], p2[1], z]
    return T


class Placer:
    """Places dynamic objects on the streets of a world, avoiding cameras, street furniture and each other."""

    def __init__(
        self,
        world: World,
        conf: DynamicConfig,
        lib: ModelLibrary,
        rng: np.random.Generator,
        cameras: np.ndarray,
        forwards: np.ndarray,
        first_instance: int,
    ):
        self.world, self.conf, self.lib, self.rng = world, conf, lib, rng
        self.cameras, self.forwards = cameras[:, :2], forwards[:, :2]
        self.occupied: list[tuple[np.ndarray, float]] = [(p, 0.5) for p in world.static_points]
        self.objects: list[SceneObject] = []
        self.next_instance = first_instance

    def _free(self, p: np.ndarray, yaw: float, half_length: float, half_width: float) -> bool:
        """Whether an object (oriented rectangle) keeps clear of every camera and of placed things."""
        if len(self.cameras):
            rel = self.cameras - p[None]
            c, s = np.cos(yaw), np.sin(yaw)
            local = np.stack([rel[:, 0] * c + rel[:, 1] * s, -rel[:, 0] * s + rel[:, 1] * c], 1)
            gap = np.hypot(
                np.maximum(np.abs(local[:, 0]) - half_length, 0), np.maximum(np.abs(local[:, 1]) - half_width, 0)
            )
            if np.any(gap < self.conf.clearance):
                return False
            ahead = -np.einsum("ij,ij->i", rel, self.forwards)
            lateral = np.abs(rel[:, 0] * self.forwards[:, 1] - rel[:, 1] * self.forwards[:, 0])
            if np.any((ahead > 0) & (ahead < 4.0 + half_length) & (lateral < half_width + 0.6)):
                return False  # would fill the view of a camera
        return all(np.linalg.norm(p - q) >= half_length + r for q, r in self.occupied)

    def _add(self, model: Model, p2: np.ndarray, yaw: float, radius: float, z: float = 0.0, scale: float = 1.0) -> bool:
        """Place ``model`` unless it collides or blocks a camera (``radius``: half its length)."""
        if not self._free(p2, yaw, radius, model.width / 2 * scale):
            return False
        self.occupied.append((p2, radius))
        self.objects.append(
            SceneObject(
                model.label, model.parts, _pose(p2, yaw, z, scale), self.next_instance, model=model.key, kind=model.key
            )
        )
        self.next_instance += 1
        return True

    def _vehicle(self) -> Model:
        if self.rng.random() < self.conf.large_share:
            return self.lib.large[int(self.rng.integers(len(self.lib.large)))]
        return self.lib.cars[int(self.rng.integers(len(self.lib.cars)))]

    def _count(self, per_100m: float, length: float) -> int:
        return int(self.rng.poisson(max(per_100m * self.conf.density * length / 100.0, 0.0)))

    def place(self) -> list[SceneObject]:
        R, sw = self.world.config.road_width, self.world.config.sidewalk_width
        for s in self.world.segments:
            length = s.hi - s.lo
            across = np.array([0, 1.0]) if s.axis == 0 else np.array([1.0, 0])

            def at(a: float, off: float) -> np.ndarray:
                return (np.array([a, s.coord]) if s.axis == 0 else np.array([s.coord, a])) + across * off

            yaw_axis = 0.0 if s.axis == 0 else np.pi / 2
            for side in (-1, 1):  # parked vehicles along both curbs
                for _ in range(self._count(self.conf.parked_cars, length)):
                    m = self._vehicle()
                    a = self.rng.uniform(s.lo + m.length / 2 + 1, s.hi - m.length / 2 - 1)
                    off = side * (R / 2 - m.width / 2 - 0.15)
                    yaw = yaw_axis + (0.0 if side < 0 else np.pi) + self.rng.normal(0, 0.03)
                    self._add(m, at(a, off), yaw, m.length / 2)
            for _ in range(self._count(self.conf.moving_cars, length)):  # traffic in the lanes (right-hand)
                m = self._vehicle()
                side = self.rng.choice([-1, 1])
                a = self.rng.uniform(s.lo + m.length / 2, s.hi - m.length / 2)
                yaw = yaw_axis + (0.0 if side < 0 else np.pi) + self.rng.normal(0, 0.02)
                self._add(m, at(a, side * R * 0.15), yaw, m.length / 2)
            for _ in range(self._count(self.conf.cyclists, length)):
                bike = self.lib.bikes[int(self.rng.integers(len(self.lib.bikes)))]
                rider = self.lib.riders[int(self.rng.integers(len(self.lib.riders)))]
                side = self.rng.choice([-1, 1])
                a = self.rng.uniform(s.lo + 2, s.hi - 2)
                yaw = yaw_axis + (0.0 if side < 0 else np.pi)
                p = at(a, side * (R / 2 - 2.1))
                if self._add(bike, p, yaw, 1.0):
                    seat = -0.2 if bike.label == "bicycle" else -0.25
                    self.objects.append(
                        SceneObject(
                            rider.label,
                            rider.parts,
                            _pose(p + np.array([np.cos(yaw), np.sin(yaw)]) * seat, yaw, 0.0),
                            self.next_instance,
                            model=rider.key,
                            kind=rider.key,
                        )
                    )
                    self.next_instance += 1
            for side in (-1, 1):  # pedestrians on the sidewalks, some crossing at the zebras
                for _ in range(self._count(self.conf.pedestrians, length)):
                    m = self.lib.people[int(self.rng.integers(len(self.lib.people)))]
                    if self.rng.random() < 0.12:
                        a = self.rng.choice([s.lo + 3.0, s.hi - 3.0]) + self.rng.uniform(-1, 1)
                        p, z = at(a, self.rng.uniform(-R / 2 + 0.5, R / 2 - 0.5)), 0.0
                        yaw = yaw_axis + np.pi / 2 * self.rng.choice([-1, 1])
                    else:
                        a = self.rng.uniform(s.lo + 1, s.hi - 1)
                        p, z = at(a, side * (R / 2 + self.rng.uniform(1.2, sw - 0.35))), SIDEWALK_HEIGHT
                        yaw = yaw_axis + (self.rng.choice([0.0, np.pi]) + self.rng.normal(0, 0.5))
                    self._add(m, p, yaw, 0.4, z=z, scale=self.rng.uniform(0.9, 1.1))
        return self.objects
