"""Camera paths: car-mounted forward-facing traversals (4Seasons-like) and hand-held views from the
sidewalk with varied heading, pitch and height (Aachen-like), plus the pinhole intrinsics."""

from __future__ import annotations

import numpy as np

from semloc.geometry import Camera, Pose
from semloc.synth.config import CameraConfig, SequenceConfig
from semloc.synth.world import SIDEWALK_HEIGHT, World


def intrinsics(conf: CameraConfig, rng: np.random.Generator) -> Camera:
    """PINHOLE camera in COLMAP params (principal point in the +0.5 pixel-centre convention)."""
    f = conf.width / 2.0 / np.tan(np.radians(conf.hfov) / 2.0)
    cx, cy = conf.width / 2.0, conf.height / 2.0
    if conf.principal_jitter > 0:
        cx += float(rng.normal(0, conf.principal_jitter))
        cy += float(rng.normal(0, conf.principal_jitter))
    return Camera.pinhole(f, f, cx, cy, conf.width, conf.height)


def rotation_from_angles(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """World→camera rotation of a camera heading ``yaw`` (from +x, counter-clockwise), tilted up by
    ``pitch`` and rolled by ``roll`` (radians); camera axes x right, y down, z forward."""
    f = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    c, s = np.cos(roll), np.sin(roll)
    r, d = c * r + s * d, -s * r + c * d
    return np.stack([r, d, f])


def _locate(world: World, s: float) -> tuple[int, float]:
    """Route arc length → (leg index, distance along that leg)."""
    total = world.route_length
    s = s % total
    for k, leg in enumerate(world.legs):
        if s <= leg.length:
            return k, s
        s -= leg.length
    return len(world.legs) - 1, world.legs[-1].length


def _clear_of(p: np.ndarray, direction: np.ndarray, points: list[np.ndarray], radius: float = 1.0) -> np.ndarray:
    """Shift a hand-held camera along the street until it is ``radius`` away from trunks and poles."""
    if not points:
        return p
    pts = np.asarray(points)
    for _ in range(8):
        if np.min(np.linalg.norm(pts - p, axis=1)) >= radius:
            break
        p = p + direction * radius
    return p


def sequence_poses(world: World, seq: SequenceConfig, rng: np.random.Generator) -> list[Pose]:
    """World→camera poses of a traversal, evenly spread over the route (with jitter)."""
    total = world.route_length
    R, sw = world.config.road_width, world.config.sidewalk_width
    poses = []
    for i in range(seq.frames):
        s = seq.start * total + (i + 0.5) * total / seq.frames
        if seq.along_jitter > 0:
            s += rng.normal(0, seq.along_jitter)
        k, a = _locate(world, s)
        leg = world.legs[k]
        a = float(np.clip(a, 2.0, leg.length - 2.0))
        heading = np.arctan2(leg.direction[1], leg.direction[0])
        height = rng.uniform(seq.height[0], seq.height[1])
        if seq.path == "car":
            p = leg.start + leg.direction * a + leg.left * seq.lateral_offset
            yaw = heading + np.radians(rng.normal(0, seq.yaw_jitter))
            z = height
        else:
            side = rng.choice([-1.0, 1.0])  # +1: the sidewalk on the left of the leg direction
            off = R / 2 + rng.uniform(1.1, sw - 0.6)
            p = leg.start + leg.direction * a + leg.left * side * off
            p = _clear_of(p, leg.direction, world.static_points)
            base = heading if rng.random() < 0.7 else heading + np.pi
            # turn towards the street and the facades across it; only slightly towards the wall nearby
            inward = -side * (1.0 if base == heading else -1.0)
            if rng.random() < 0.8:
                yaw = base + inward * min(np.radians(abs(rng.normal(0, seq.yaw_jitter))), np.radians(80))
            else:
                yaw = base - inward * np.radians(rng.uniform(0, 12))
            z = height + SIDEWALK_HEIGHT
        pitch = np.radians(rng.normal(0, seq.pitch_jitter))
        roll = np.radians(rng.normal(0, seq.roll_jitter))
        Rm = rotation_from_angles(yaw, pitch, roll)
        poses.append(Pose.from_center(Rm, np.array([p[0], p[1], z])))
    return poses
