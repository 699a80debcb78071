"""Generate a benchmark dataset on disk (resumable, crash-safe, byte-identical for config + seed).

Layout under the output folder (see docs/benchmark.md)::

    config.yaml                 the full config (seed included)
    dataset.json                name, seed, counts, conventions (label ids, depth scale)
    images/<seq>/<NNNNN>.png    RGB (or .jpg)
    labels/<seq>/<NNNNN>.png    uint8 Cityscapes labelIds
    instances/<seq>/<NNNNN>.png uint16 instance ids (0 = none)
    depth/<seq>/<NNNNN>.png     uint16 depth in millimetres along the optical axis (0 = sky / > 65.535 m)
    meta/<seq>/<NNNNN>.json     per-image camera, pose and statistics (written last: the done marker)
    poses.txt                   name qw qx qy qz tx ty tz  (world→camera, metres)
    cameras.txt                 name PINHOLE width height fx fy cx cy  (COLMAP params)
    sequences.txt               name sequence condition role
    references.txt, queries.txt image names
    queries_with_intrinsics.txt name PINHOLE width height fx fy cx cy
    stats.csv                   per-image pixel shares of the human/vehicle/sky/nature groups
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from semloc.config import ConfigError, to_dict
from semloc.io.atomic import atomic_write_bytes, atomic_write_text
from semloc.semantics.cityscapes import THESIS_GROUPS, group_label_ids, label_by_name
from semloc.synth import textures as tx
from semloc.synth.config import SequenceConfig, SynthConfig
from semloc.synth.dynamic import ModelLibrary, Placer
from semloc.synth.paths import intrinsics, sequence_poses
from semloc.synth.render import SceneRenderer, postprocess
from semloc.synth.world import World, build_world

logger = logging.getLogger(__name__)

FORMAT_VERSION = 1
DEPTH_SCALE = 1000.0  # depth PNG units per metre
GROUPS = ("human", "vehicle", "sky", "nature")


@dataclass
class GenerationReport:
    output: Path
    frames_rendered: int = 0
    frames_skipped: int = 0
    seconds_world: float = 0.0
    seconds_frames: float = 0.0
    per_sequence: dict[str, float] = field(default_factory=dict)  # seconds per frame

    @property
    def seconds_per_frame(self) -> float:
        return self.seconds_frames / max(self.frames_rendered, 1)


def frame_name(seq: SequenceConfig, index: int, ext: str = "png") -> str:
    return f"{seq.name}/{index:05d}.{ext}"


def _encode_png(img: np.ndarray, level: int) -> bytes:
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, int(level)])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def _write_image(path: Path, rgb: np.ndarray, conf: SynthConfig) -> None:
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    if conf.output.image_format == "png":
        data = _encode_png(bgr, conf.output.png_compression)
    else:
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(conf.output.jpeg_quality)])
        if not ok:
            raise RuntimeError(f"JPEG encoding failed for {path}")
        data = buf.tobytes()
    atomic_write_bytes(path, data)


def pixel_stats(labels: np.ndarray, instances: np.ndarray) -> dict:
    """Share of pixels per thesis group, the dynamic (human + vehicle) share and visible dynamic instances."""
    n = labels.size
    out = {}
    for g in GROUPS:
        out[g] = float(np.isin(labels, group_label_ids(g)).sum()) / n
    dyn = np.isin(labels, group_label_ids("human") + group_label_ids("vehicle"))
    out["dynamic"] = float(dyn.sum()) / n
    out["dynamic_instances"] = int(len(np.unique(instances[dyn]))) if dyn.any() else 0
    return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in out.items()}


def _check_config(out: Path, conf: SynthConfig, overwrite: bool) -> None:
    text = yaml.safe_dump(to_dict(conf), sort_keys=False)
    path = out / "config.yaml"
    if path.exists() and not overwrite and path.read_text() != text:
        raise ConfigError(f"{path} holds a different config; use another --output or --overwrite to regenerate")
    atomic_write_text(path, text)


def _sequence_seed(conf: SynthConfig, seq: SequenceConfig, what: str) -> np.random.Generator:
    return np.random.default_rng([conf.seed, tx.stable_seed(what, seq.name)])


def _render_sequence(
    conf: SynthConfig,
    world: World,
    lib: ModelLibrary,
    renderer: SceneRenderer,
    seq: SequenceConfig,
    out: Path,
    report: GenerationReport,
) -> None:
    from tqdm import tqdm

    rng = _sequence_seed(conf, seq, "path")
    poses = sequence_poses(world, seq, rng)
    cam_rng = _sequence_seed(conf, seq, "camera")
    cameras = [intrinsics(conf.camera, cam_rng) for _ in poses]
    ext = conf.output.image_format
    names = [frame_name(seq, i, ext) for i in range(len(poses))]
    todo = [i for i, n in enumerate(names) if not (out / "meta" / Path(n).with_suffix(".json")).exists()]
    report.frames_skipped += len(poses) - len(todo)
    if not todo:
        logger.info("sequence %s: all %d frames present, skipped", seq.name, len(poses))
        return
    centers = np.array([p.center for p in poses])
    forwards = np.array([p.R[2] for p in poses])
    placer = Placer(
        world,
        conf.dynamic,
        lib,
        _sequence_seed(conf, seq, "dynamic"),
        centers,
        forwards,
        first_instance=len(world.objects) + 1,
    )
    dynamic = placer.place()
    cond = conf.conditions[seq.condition]
    t0 = time.perf_counter()
    renderer.build(world.objects + dynamic, world.bank, cond, seq.condition, conf.seed, world.lamps)
    sky = label_by_name("sky").id
    for i in tqdm(todo, desc=f"render {seq.name}", unit="img", leave=False):
        name, cam, pose = names[i], cameras[i], poses[i]
        frame = renderer.render(cam, pose)
        rgb = postprocess(frame, cond, np.random.default_rng([conf.seed, tx.stable_seed("frame", name)]))
        stem = Path(name).with_suffix("")
        level = conf.output.png_compression
        atomic_write_bytes(out / "labels" / f"{stem}.png", _encode_png(frame.labels, level))
        if conf.output.instances:
            atomic_write_bytes(out / "instances" / f"{stem}.png", _encode_png(frame.instances, level))
        if conf.output.depth:
            depth = np.where(frame.labels == sky, 0.0, frame.depth)
            mm = np.round(depth * DEPTH_SCALE)
            mm[(mm > 65535) | (mm < 0)] = 0
            atomic_write_bytes(out / "depth" / f"{stem}.png", _encode_png(mm.astype(np.uint16), level))
        _write_image(out / "images" / name, rgb, conf)
        meta = {
            "name": name,
            "sequence": seq.name,
            "condition": seq.condition,
            "role": seq.role,
            "camera": {
                "model": cam.model,
                "width": cam.width,
                "height": cam.height,
                "params": [round(float(v), 9) for v in cam.params],
            },
            "qvec": [round(float(v), 12) for v in pose.qvec],
            "tvec": [round(float(v), 12) for v in pose.t],
            "stats": pixel_stats(frame.labels, frame.instances),
        }
        atomic_write_text(out / "meta" / f"{stem}.json", json.dumps(meta, indent=1) + "\n")
    dt = time.perf_counter() - t0
    report.frames_rendered += len(todo)
    report.seconds_frames += dt
    report.per_sequence[seq.name] = dt / len(todo)
    logger.info(
        "sequence %s (%s, %s): %d frames, %.2f s/frame", seq.name, seq.condition, seq.path, len(todo), dt / len(todo)
    )


def read_meta(out: Path, conf: SynthConfig) -> list[dict]:
    """Per-image metadata of every frame of ``conf``'s sequences, in config order."""
    metas = []
    for seq in conf.sequences:
        for i in range(seq.frames):
            path = out / "meta" / Path(frame_name(seq, i, conf.output.image_format)).with_suffix(".json")
            if not path.exists():
                raise FileNotFoundError(f"missing frame metadata {path}: generation did not finish")
            metas.append(json.loads(path.read_text()))
    return metas


def write_index(out: Path, conf: SynthConfig) -> None:
    """The dataset-level files assembled from the per-frame metadata."""
    metas = read_meta(out, conf)
    fmt = lambda vals: " ".join(repr(float(v)) for v in vals)  # noqa: E731 (shortest exact float text)
    poses = [f"{m['name']} {fmt(m['qvec'])} {fmt(m['tvec'])}" for m in metas]
    cams = [
        f"{m['name']} {m['camera']['model']} {m['camera']['width']} {m['camera']['height']} {fmt(m['camera']['params'])}"
        for m in metas
    ]
    seqs = [f"{m['name']} {m['sequence']} {m['condition']} {m['role']}" for m in metas]
    header = "# name qw qx qy qz tx ty tz (world-to-camera, metres)\n"
    atomic_write_text(out / "poses.txt", header + "\n".join(poses) + "\n")
    atomic_write_text(
        out / "cameras.txt", "# name MODEL width height params (COLMAP convention)\n" + "\n".join(cams) + "\n"
    )
    atomic_write_text(out / "sequences.txt", "# name sequence condition role\n" + "\n".join(seqs) + "\n")
    refs = [m["name"] for m in metas if m["role"] == "reference"]
    queries = [m for m in metas if m["role"] == "query"]
    atomic_write_text(out / "references.txt", "\n".join(refs) + "\n")
    atomic_write_text(out / "queries.txt", "\n".join(m["name"] for m in queries) + ("\n" if queries else ""))
    qcams = [c for c, m in zip(cams, metas) if m["role"] == "query"]
    atomic_write_text(out / "queries_with_intrinsics.txt", "\n".join(qcams) + ("\n" if qcams else ""))
    cols = list(metas[0]["stats"]) if metas else []
    rows = ["name," + ",".join(cols)] + [m["name"] + "," + ",".join(str(m["stats"][c]) for c in cols) for m in metas]
    atomic_write_text(out / "stats.csv", "\n".join(rows) + "\n")
    info = {
        "format": "semloc-synth",
        "version": FORMAT_VERSION,
        "name": conf.name,
        "seed": conf.seed,
        "references": len(refs),
        "queries": len(queries),
        "conditions": sorted({m["condition"] for m in queries}),
        "sequences": {
            s.name: {"role": s.role, "path": s.path, "condition": s.condition, "frames": s.frames}
            for s in conf.sequences
        },
        "labels": "Cityscapes labelIds (uint8); license plates are part of their vehicle (car/truck/bus = 26/27/28)",
        "groups": {g: list(THESIS_GROUPS[g]) for g in GROUPS},
        "depth_scale": DEPTH_SCALE,
        "depth": "uint16 PNG, millimetres along the optical axis, 0 = sky or beyond 65.535 m",
        "instances": "uint16 PNG, one id per object within a sequence, 0 = none",
        "image_format": conf.output.image_format,
    }
    atomic_write_text(out / "dataset.json", json.dumps(info, indent=1, sort_keys=True) + "\n")


def generate(conf: SynthConfig, output: str | Path, overwrite: bool = False) -> GenerationReport:
    """Render the dataset described by ``conf`` into ``output`` (resumes an interrupted run)."""
    out = Path(output)
    out.mkdir(parents=True, exist_ok=True)
    _check_config(out, conf, overwrite)
    report = GenerationReport(out)
    if overwrite:
        for sub in ("meta",):
            for p in sorted((out / sub).glob("**/*.json")):
                p.unlink()
    t0 = time.perf_counter()
    world = build_world(conf.world, conf.seed)
    lib = ModelLibrary(conf.dynamic, world.bank, conf.seed)
    report.seconds_world = time.perf_counter() - t0
    logger.info("world built in %.1f s", report.seconds_world)
    renderer = SceneRenderer(conf.camera.width, conf.camera.height, conf.camera.znear, conf.camera.zfar)
    try:
        for seq in conf.sequences:
            _render_sequence(conf, world, lib, renderer, seq, out, report)
    finally:
        renderer.close()
    write_index(out, conf)
    logger.info(
        "dataset %s: %d frames rendered (%.2f s/frame), %d already present",
        out,
        report.frames_rendered,
        report.seconds_per_frame,
        report.frames_skipped,
    )
    return report
