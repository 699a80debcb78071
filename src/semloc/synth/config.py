"""Configuration of the rendered benchmark: world, dynamic objects, camera, conditions, sequences.

Three presets (:data:`PRESETS`): ``tiny`` (tests, < 60 s), ``small`` (demo, a few minutes) and
``full`` (benchmarks: ≥ 600 reference + ≥ 400 query images at 640×480 over ≥ 4 conditions).
Every field can be overridden with ``--set key=value``; the complete config (with the seed) is
written to the dataset as ``config.yaml``.
"""

from __future__ import annotations

from dataclasses import dataclass

from semloc.config import ConfigError, field, from_dict, to_dict

SEASONS = ("summer", "autumn", "winter")
TIMES = ("day", "dusk", "night")
PATH_KINDS = ("car", "walk")
ROLES = ("reference", "query")


@dataclass
class WorldConfig:
    blocks_x: int = field(3, help="number of city blocks along x (east)")
    blocks_y: int = field(2, help="number of city blocks along y (north)")
    block_size: list[float] = field([48.0, 36.0], help="block extent (x, y) in metres, without streets")
    road_width: float = field(9.0, help="carriageway width in metres (two lanes + parking strips)")
    sidewalk_width: float = field(3.5, help="sidewalk width in metres")
    floor_height: float = field(3.2, help="storey height in metres")
    floors: list[int] = field([2, 6], help="min and max number of storeys per building")
    building_width: list[float] = field([9.0, 20.0], help="min and max facade width in metres")
    building_depth: list[float] = field([9.0, 14.0], help="min and max building depth in metres")
    gap_prob: float = field(0.18, help="probability that a facade slot is a gap (courtyard with wall/fence/hedge)")
    tree_spacing: float = field(14.0, help="mean distance between street trees in metres (0 = no trees)")
    lamp_spacing: float = field(22.0, help="distance between street lamps in metres")
    sign_prob: float = field(0.35, help="probability of a traffic sign next to a lamp post")
    poster_prob: float = field(0.5, help="probability that a ground-floor bay carries a shop sign or poster")
    texture_density: float = field(
        40.0, help="facade/ground texture resolution in pixels per metre (detail at street distance)"
    )

    def __post_init__(self) -> None:
        if self.blocks_x < 1 or self.blocks_y < 1:
            raise ValueError("world.blocks_x and world.blocks_y must be >= 1")
        if len(self.block_size) != 2 or min(self.block_size) < 16:
            raise ValueError("world.block_size needs two values >= 16 m")
        if self.floors[0] < 1 or self.floors[1] < self.floors[0]:
            raise ValueError("world.floors must be [min, max] with 1 <= min <= max")


@dataclass
class DynamicConfig:
    density: float = field(1.0, help="global multiplier on the number of dynamic objects (the dynamic-share knob)")
    parked_cars: float = field(10.0, help="parked vehicles per 100 m of curb (both sides counted separately)")
    moving_cars: float = field(4.0, help="vehicles in the lanes per 100 m of street")
    pedestrians: float = field(14.0, help="pedestrians per 100 m of sidewalk")
    cyclists: float = field(2.5, help="bicycles/motorcycles with riders per 100 m of street")
    large_share: float = field(0.18, help="share of vehicles that are vans/trucks/buses")
    car_models: int = field(4, help="number of distinct car models (instances repeat them: identical cars)")
    person_models: int = field(6, help="number of distinct pedestrian appearances")
    clearance: float = field(0.6, help="minimum gap in metres between a dynamic object (its footprint) and any camera")


@dataclass
class CameraConfig:
    width: int = field(640, help="image width in pixels")
    height: int = field(480, help="image height in pixels")
    hfov: float = field(70.0, help="horizontal field of view in degrees")
    principal_jitter: float = field(
        0.0, help="std of a per-image principal-point offset in pixels (0 = centred: cx = W/2, cy = H/2)"
    )
    znear: float = field(0.1, help="near clipping plane in metres")
    zfar: float = field(900.0, help="far clipping plane in metres")

    def __post_init__(self) -> None:
        if self.width < 32 or self.height < 32:
            raise ValueError("camera.width and camera.height must be >= 32")
        if not 10 < self.hfov < 150:
            raise ValueError("camera.hfov must be in (10, 150) degrees")


@dataclass
class ConditionConfig:
    """Appearance of one condition: season, time of day, weather and camera effects."""

    season: str = field("summer", help="summer | autumn | winter (foliage, snow)")
    time: str = field("day", help="day | dusk | night (sun, street lights, lit windows)")
    sun_elevation: float = field(50.0, help="sun elevation in degrees")
    sun_azimuth: float = field(135.0, help="sun azimuth in degrees (0 = +x, counter-clockwise)")
    sun_intensity: float = field(3.2, help="directional light intensity (0 = overcast)")
    sun_color: list[float] = field([1.0, 0.97, 0.9], help="sun colour (linear RGB)")
    ambient: list[float] = field([0.42, 0.44, 0.48], help="ambient light (linear RGB)")
    sky_top: list[int] = field([70, 130, 215], help="sky colour at the zenith (sRGB)")
    sky_horizon: list[int] = field([185, 210, 235], help="sky colour at the horizon (sRGB)")
    clouds: float = field(0.35, help="cloud cover 0..1")
    fog_distance: float = field(0.0, help="fog: distance in metres at which 63% of the light is scattered (0 = none)")
    fog_color: list[int] = field([200, 205, 210], help="fog colour (sRGB)")
    lit_windows: float = field(0.0, help="share of windows lit from inside")
    street_lights: bool = field(False, help="street lamps on (point lights)")
    lights_per_frame: int = field(6, help="number of nearest street lamps rendered as point lights")
    exposure: list[float] = field([0.9, 1.1], help="per-image exposure multiplier range")
    gamma: list[float] = field([0.95, 1.05], help="per-image gamma range")
    noise: float = field(0.004, help="sensor noise std (fraction of full scale) at exposure 1")
    blur: float = field(0.0, help="max motion blur length in pixels")

    def __post_init__(self) -> None:
        if self.season not in SEASONS:
            raise ValueError(f"season must be one of {SEASONS}, got {self.season!r}")
        if self.time not in TIMES:
            raise ValueError(f"time must be one of {TIMES}, got {self.time!r}")


def default_conditions() -> dict[str, ConditionConfig]:
    """The built-in conditions: reference day/summer and the query conditions."""
    c = ConditionConfig
    return {
        "day": c(),
        "day_exposure": c(sun_azimuth=200.0, sun_elevation=35.0, exposure=[0.55, 1.6], gamma=[0.8, 1.25]),
        "dusk": c(
            time="dusk",
            sun_elevation=6.0,
            sun_azimuth=250.0,
            sun_intensity=1.6,
            sun_color=[1.0, 0.6, 0.35],
            ambient=[0.2, 0.17, 0.2],
            sky_top=[60, 70, 130],
            sky_horizon=[235, 140, 90],
            clouds=0.3,
            lit_windows=0.25,
            street_lights=True,
            exposure=[0.8, 1.0],
            noise=0.01,
            blur=1.5,
        ),
        "night": c(
            time="night",
            sun_intensity=0.0,
            ambient=[0.012, 0.014, 0.022],
            sky_top=[6, 8, 20],
            sky_horizon=[25, 28, 45],
            clouds=0.15,
            lit_windows=0.35,
            street_lights=True,
            exposure=[0.9, 1.3],
            gamma=[0.9, 1.0],
            noise=0.03,
            blur=3.0,
        ),
        "autumn": c(
            season="autumn",
            sun_elevation=30.0,
            sun_azimuth=160.0,
            sun_intensity=2.4,
            ambient=[0.4, 0.38, 0.36],
            sky_horizon=[205, 205, 205],
            clouds=0.6,
        ),
        "winter": c(
            season="winter",
            sun_elevation=18.0,
            sun_azimuth=170.0,
            sun_intensity=1.2,
            sun_color=[0.95, 0.95, 1.0],
            ambient=[0.55, 0.57, 0.62],
            sky_top=[150, 160, 175],
            sky_horizon=[210, 214, 220],
            clouds=0.8,
            exposure=[0.8, 1.05],
        ),
        "overcast": c(
            sun_intensity=0.0,
            ambient=[0.8, 0.8, 0.82],
            sky_top=[150, 152, 158],
            sky_horizon=[200, 201, 204],
            clouds=0.95,
            exposure=[0.85, 1.05],
        ),
        "fog": c(
            sun_intensity=0.4,
            ambient=[0.7, 0.7, 0.72],
            sky_top=[190, 192, 196],
            sky_horizon=[205, 207, 210],
            clouds=1.0,
            fog_distance=45.0,
        ),
    }


@dataclass
class SequenceConfig:
    name: str = field("ref_car", help="sequence name (folder under images/)")
    role: str = field("reference", help="reference | query")
    path: str = field("car", help="car (forward-facing, in a lane) | walk (hand-held on the sidewalk)")
    condition: str = field("day", help="a key of `conditions`")
    frames: int = field(100, help="number of images")
    lateral_offset: float = field(-1.6, help="car: offset from the street centre line in metres (+ = left)")
    height: list[float] = field([1.5, 1.7], help="camera height range in metres")
    yaw_jitter: float = field(2.0, help="heading jitter in degrees (walk: spread around the facing direction)")
    pitch_jitter: float = field(1.0, help="pitch jitter in degrees")
    roll_jitter: float = field(0.5, help="roll jitter in degrees")
    along_jitter: float = field(0.0, help="random shift along the route in metres")
    start: float = field(0.0, help="start of the traversal as a fraction of the route length")

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ValueError(f"sequence {self.name!r}: role must be one of {ROLES}, got {self.role!r}")
        if self.path not in PATH_KINDS:
            raise ValueError(f"sequence {self.name!r}: path must be one of {PATH_KINDS}, got {self.path!r}")
        if self.frames < 1:
            raise ValueError(f"sequence {self.name!r}: frames must be >= 1")
        if not self.name or "/" in self.name or self.name.startswith("."):
            raise ValueError(f"sequence name {self.name!r} must be a plain folder name")


@dataclass
class OutputConfig:
    image_format: str = field("png", help="png (lossless) | jpg")
    jpeg_quality: int = field(95, help="JPEG quality for image_format=jpg")
    png_compression: int = field(3, help="PNG compression level 0..9 (fixed for byte-identical output)")
    depth: bool = field(True, help="write depth maps (uint16 PNG, millimetres, 0 = sky / beyond 65.5 m)")
    instances: bool = field(True, help="write instance-id maps (uint16 PNG, 0 = none)")

    def __post_init__(self) -> None:
        if self.image_format not in ("png", "jpg"):
            raise ValueError(f"output.image_format must be png or jpg, got {self.image_format!r}")


@dataclass
class SynthConfig:
    name: str = field("synth", help="dataset name")
    seed: int = field(0, help="seed of every random choice (city layout, textures, objects, paths, noise)")
    world: WorldConfig = field(WorldConfig(), help="the static city")
    dynamic: DynamicConfig = field(DynamicConfig(), help="cars, people, bikes (re-placed per sequence)")
    camera: CameraConfig = field(CameraConfig(), help="intrinsics")
    conditions: dict[str, ConditionConfig] = field({}, help="condition definitions (default: built-ins)")
    sequences: list[SequenceConfig] = field([], help="traversals to render")
    output: OutputConfig = field(OutputConfig(), help="file formats")

    def __post_init__(self) -> None:
        if not self.conditions:
            self.conditions = default_conditions()
        if not self.sequences:
            raise ValueError("synth config needs at least one sequence")
        names = [s.name for s in self.sequences]
        if len(set(names)) != len(names):
            raise ValueError(f"sequence names must be unique, got {names}")
        for seq in self.sequences:
            if seq.condition not in self.conditions:
                raise ValueError(
                    f"sequence {seq.name!r}: unknown condition {seq.condition!r}; known: {sorted(self.conditions)}"
                )
        if not any(s.role == "reference" for s in self.sequences):
            raise ValueError("synth config needs at least one reference sequence")


def _seq(name: str, role: str, path: str, condition: str, frames: int, **kw) -> dict:
    return {"name": name, "role": role, "path": path, "condition": condition, "frames": frames, **kw}


def _walk(**kw) -> dict:
    return {"height": [1.35, 1.85], "yaw_jitter": 40.0, "pitch_jitter": 6.0, "roll_jitter": 3.0, **kw}


def _car_query(offset: float, **kw) -> dict:
    return {"lateral_offset": offset, "yaw_jitter": 3.0, "along_jitter": 1.5, **kw}


def _preset_sequences(ref_car: int, ref_walk: int, per_condition: dict[str, tuple[int, int]]) -> list[dict]:
    seqs = [
        _seq("ref_car", "reference", "car", "day", ref_car),
        _seq("ref_walk", "reference", "walk", "day", ref_walk, **_walk()),
    ]
    for i, (cond, (n_car, n_walk)) in enumerate(per_condition.items()):
        if n_car:
            offset = 1.6 if i % 2 == 0 else -0.6
            seqs.append(_seq(f"q_{cond}_car", "query", "car", cond, n_car, **_car_query(offset, start=0.01 * i)))
        if n_walk:
            seqs.append(
                _seq(f"q_{cond}_walk", "query", "walk", cond, n_walk, **_walk(along_jitter=2.0, start=0.02 * i))
            )
    return seqs


#: preset name -> partial config dict (merged over the defaults)
PRESETS: dict[str, dict] = {
    "tiny": {
        "name": "synth-tiny",
        "world": {"blocks_x": 2, "blocks_y": 2, "block_size": [32.0, 24.0], "texture_density": 24.0},
        "dynamic": {"car_models": 3, "person_models": 4},
        "camera": {"width": 320, "height": 240},
        "sequences": _preset_sequences(20, 10, {"day": (3, 2), "night": (3, 2), "autumn": (2, 3), "winter": (3, 2)}),
    },
    "small": {
        "name": "synth-small",
        "world": {"blocks_x": 3, "blocks_y": 2},
        "camera": {"width": 640, "height": 480},
        "sequences": _preset_sequences(
            100,
            60,
            {"day": (10, 8), "dusk": (8, 6), "night": (10, 8), "autumn": (8, 6), "winter": (10, 8), "fog": (8, 6)},
        ),
    },
    "full": {
        "name": "synth-full",
        "world": {"blocks_x": 4, "blocks_y": 3},
        "camera": {"width": 640, "height": 480},
        "sequences": _preset_sequences(
            400,
            240,
            {
                "day": (40, 30),
                "day_exposure": (20, 20),
                "dusk": (30, 25),
                "night": (40, 35),
                "autumn": (30, 25),
                "winter": (40, 35),
                "overcast": (15, 10),
                "fog": (15, 15),
            },
        ),
    },
}


def preset_config(name: str) -> SynthConfig:
    """The :class:`SynthConfig` of a preset (``tiny``, ``small``, ``full``)."""
    if name not in PRESETS:
        raise ConfigError(f"unknown synth preset {name!r}; choose from {', '.join(PRESETS)}")
    return from_dict(SynthConfig, PRESETS[name])


def preset_dict(name: str) -> dict:
    """Full nested dict of a preset (for merging a user YAML over it)."""
    return to_dict(preset_config(name))
