"""Segmentation providers: each turns an image into a Cityscapes labelIds map at full resolution.

    seg = build_segmenter(conf, label_dir=dataset.label_dir)
    label_map = seg("seq/000123.png", image)     # H×W uint8 labelIds

Providers (``SEGMENTERS`` registry, ``SegmentationConfig.provider``):

* ``labels``    — read labelIds PNGs from a folder (a benchmark's ground truth or any Cityscapes-format
  ``*_labelIds.png`` / ``*_gtFine_labelIds.png``; colour-palette PNGs are converted).
* ``noisy``     — the ``labels`` ground truth degraded in a seeded, parameterised way.
* ``segformer`` — a Cityscapes SegFormer (``transformers``) loaded from a local checkpoint folder.
* ``onnx``      — any ONNX semantic-segmentation model plus a class-mapping file.
* ``people``    — person boxes from a detector shipped inside a wheel (``ssdlite`` or ``hog``,
  :mod:`semloc.semantics.people`) as ``person`` pixels; every other pixel is 0 (unlabeled).

No provider ever downloads anything: model files must already be on disk (see docs/semantics.md).
"""

from __future__ import annotations

import abc
import json
import logging
import zlib
from pathlib import Path
from typing import Any, ClassVar

import cv2
import numpy as np
import yaml
from PIL import Image

from semloc.errors import SemlocError
from semloc.registry import Registry
from semloc.semantics.cityscapes import (
    LABELS,
    NUM_TRAIN_IDS,
    label_by_name,
    label_by_train_id,
    lookup_label,
    palette_to_label_ids,
    validate_label_map,
)
from semloc.semantics.config import SegmentationConfig

logger = logging.getLogger(__name__)

SEGMENTERS: Registry = Registry("segmenter")  # every provider is defined in this module


class SegmentationError(SemlocError, RuntimeError):
    """A segmentation input (label file, checkpoint, class mapping) is missing or invalid."""


class Segmenter(abc.ABC):
    """Callable ``(name, image) -> labelIds``; ``image`` is float32 [0, 1] H×W×3 RGB."""

    name: ClassVar[str] = ""

    def __init__(self, conf: SegmentationConfig, label_dir: str | Path | None = None):
        self.conf = conf
        source = conf.labels_dir or label_dir
        self.label_dir = Path(source) if source else None

    def __call__(self, name: str, image: np.ndarray) -> np.ndarray:
        label_map = validate_label_map(self._segment(name, image), f"{self.name} segmentation of {name}")
        if label_map.shape != image.shape[:2]:
            raise SegmentationError(
                f"{self.name}: label map of {name} has shape {label_map.shape}, image has {image.shape[:2]}"
            )
        return label_map

    def info(self) -> dict[str, Any]:
        """Recorded in the masks file so a result can be traced to its segmentation."""
        from semloc.config import to_dict

        conf = to_dict(self.conf)
        conf["labels_dir"] = str(self.label_dir.resolve()) if self.label_dir else ""
        return {"provider": self.name, "conf": conf}

    @abc.abstractmethod
    def _segment(self, name: str, image: np.ndarray) -> np.ndarray:
        """labelIds map of the image (H×W)."""


def build_segmenter(conf: SegmentationConfig, label_dir: str | Path | None = None) -> Segmenter:
    if conf.provider == "none":
        raise SegmentationError(
            "semantics.segmentation.provider is 'none': choose labels, noisy, segformer, onnx or people"
        )
    return SEGMENTERS.get(conf.provider)(conf, label_dir)


# -- labels from files -------------------------------------------------------------------------------


def label_candidates(label_dir: Path, name: str) -> list[Path]:
    """Files that may hold the labels of image ``name`` (relative to the image folder), in order."""
    rel = Path(name)
    stem = rel.with_suffix("")
    base = stem.name
    short = base[: -len("_leftImg8bit")] if base.endswith("_leftImg8bit") else base
    parent = label_dir / rel.parent
    return [
        label_dir / stem.with_suffix(".png"),
        parent / f"{base}_labelIds.png",
        parent / f"{short}_gtFine_labelIds.png",
        parent / f"{short}_gtCoarse_labelIds.png",
        label_dir / rel,
    ]


def read_label_file(path: str | Path) -> np.ndarray:
    """Read a labelIds PNG (single channel) or a Cityscapes colour-palette PNG as labelIds."""
    path = Path(path)
    try:
        with Image.open(path) as img:
            img.load()
            arr = np.asarray(img.convert("RGB") if img.mode == "P" else img)
    except OSError as err:
        raise SegmentationError(f"cannot read label image {path}: {err}") from err
    if arr.ndim == 3:
        if arr.shape[2] >= 3 and np.array_equal(arr[..., 0], arr[..., 1]) and np.array_equal(arr[..., 1], arr[..., 2]):
            arr = arr[..., 0]  # a grey labelIds image saved as RGB
        else:
            try:
                return palette_to_label_ids(arr[..., :3], strict=True)
            except ValueError as err:
                raise SegmentationError(f"{path}: not a labelIds or Cityscapes palette image: {err}") from err
    try:
        return validate_label_map(arr, str(path))
    except ValueError as err:
        raise SegmentationError(str(err)) from err


def find_label_file(label_dir: Path, name: str) -> Path:
    for cand in label_candidates(label_dir, name):
        if cand.is_file():
            return cand
    tried = ", ".join(str(c) for c in label_candidates(label_dir, name)[:3])
    raise SegmentationError(f"no label image for {name!r} in {label_dir} (tried {tried}, ...)")


@SEGMENTERS.register("labels")
class LabelFiles(Segmenter):
    """Ground-truth (or precomputed) labelIds PNGs named like the images."""

    name = "labels"

    def __init__(self, conf: SegmentationConfig, label_dir: str | Path | None = None):
        super().__init__(conf, label_dir)
        if self.label_dir is None:
            raise SegmentationError(
                "labels provider: no label folder (set semantics.segmentation.labels_dir; the dataset has none)"
            )
        if not self.label_dir.is_dir():
            raise SegmentationError(f"labels provider: label folder not found: {self.label_dir}")
        self.label_root: Path = self.label_dir  # ``label_dir``, known to be set

    def _segment(self, name: str, image: np.ndarray) -> np.ndarray:
        return read_label_file(find_label_file(self.label_root, name))


# -- noisy ground truth ----------------------------------------------------------------------------


def image_rng(seed: int, name: str) -> np.random.Generator:
    """Random generator for one image: depends on the seed and the name, not on processing order."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(name.encode())])


def _connected(mask: np.ndarray) -> list[np.ndarray]:
    n, comp = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    return [comp == k for k in range(1, n)]


def _components(
    label_map: np.ndarray, class_ids: list[int], instances: np.ndarray | None = None
) -> list[tuple[int, np.ndarray]]:
    """(labelId, boolean mask) of every instance of the given classes: one per instance id when an
    instance map is given (pixels with id 0 fall back to 8-connected components), else one per
    8-connected component."""
    out: list[tuple[int, np.ndarray]] = []
    for cid in class_ids:
        mask = label_map == cid
        if not mask.any():
            continue
        if instances is None:
            out.extend((cid, comp) for comp in _connected(mask))
            continue
        for value in np.unique(instances[mask]):
            part = mask & (instances == value)
            out.extend((cid, comp) for comp in (_connected(part) if value == 0 else [part]))
    return out


def degrade_labels(
    label_map: np.ndarray,
    rng: np.random.Generator,
    class_ids: list[int],
    dilate: int = 0,
    drop_prob: float = 0.0,
    confuse_prob: float = 0.0,
    instances: np.ndarray | None = None,
) -> np.ndarray:
    """Simulate segmentation errors on the pixels of ``class_ids``.

    In this order: each instance (from ``instances`` if given, else each connected component) is dropped with probability ``drop_prob``
    (its pixels become 0 = unlabeled); each remaining one is relabelled with probability
    ``confuse_prob`` to another of ``class_ids``; then every class region grows by ``dilate`` px
    (``dilate > 0``, overwriting its neighbours) or shrinks by ``-dilate`` px (freed pixels become 0).
    """
    out = label_map.copy()
    if instances is not None and instances.shape != label_map.shape:
        raise ValueError(f"instance map shape {instances.shape} differs from the label map's {label_map.shape}")
    for cid, comp in _components(label_map, class_ids, instances):
        if drop_prob > 0 and rng.random() < drop_prob:
            out[comp] = 0
        elif confuse_prob > 0 and len(class_ids) > 1 and rng.random() < confuse_prob:
            others = [c for c in class_ids if c != cid]
            out[comp] = others[int(rng.integers(len(others)))]
    if dilate != 0:
        k = abs(int(dilate))
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1))
        src = out.copy()
        for cid in class_ids:
            mask = (src == cid).astype(np.uint8)
            if not mask.any():
                continue
            if dilate > 0:
                out[cv2.dilate(mask, kernel).astype(bool) & (src != cid)] = cid
            else:
                out[mask.astype(bool) & ~cv2.erode(mask, kernel, borderValue=1).astype(bool)] = 0
    return out


@SEGMENTERS.register("noisy")
class NoisyLabels(LabelFiles):
    """Ground-truth labels with seeded errors (``noise_*`` fields of the config); same seed, same maps."""

    name = "noisy"

    def __init__(self, conf: SegmentationConfig, label_dir: str | Path | None = None):
        super().__init__(conf, label_dir)
        names = conf.noise_classes or [lab.name for lab in LABELS if lab.has_instances]
        try:
            self.class_ids = sorted({label_by_name(n).id for n in names if label_by_name(n).id >= 0})
        except KeyError as err:
            raise SegmentationError(f"semantics.segmentation.noise_classes: {err}") from err
        default = self.label_root.parent / "instances"
        self.instance_dir = Path(conf.instances_dir) if conf.instances_dir else (default if default.is_dir() else None)
        if self.instance_dir is not None and not self.instance_dir.is_dir():
            raise SegmentationError(f"noisy provider: instance folder not found: {self.instance_dir}")

    def _instances(self, name: str, label_file: Path) -> np.ndarray | None:
        """Instance ids of an image: ``<instance_dir>/<name>.png`` or Cityscapes ``*_instanceIds.png``."""
        candidates = (
            [label_file.with_name(label_file.name.replace("labelIds", "instanceIds"))]
            if ("labelIds" in label_file.name)
            else []
        )
        if self.instance_dir is not None:
            candidates.insert(0, self.instance_dir / Path(name).with_suffix(".png"))
        for cand in candidates:
            if cand.is_file():
                with Image.open(cand) as img:
                    return np.asarray(img).astype(np.int64)
        return None

    def _segment(self, name: str, image: np.ndarray) -> np.ndarray:
        label_file = find_label_file(self.label_root, name)
        clean = read_label_file(label_file)
        c = self.conf
        return degrade_labels(
            clean,
            image_rng(c.noise_seed, name),
            self.class_ids,
            c.noise_dilate,
            c.noise_drop_prob,
            c.noise_confuse_prob,
            self._instances(name, label_file),
        )


# -- learned models ----------------------------------------------------------------------------------


def read_class_mapping(path: str | Path, num_outputs: int | None = None) -> np.ndarray:
    """Lookup table model output index -> Cityscapes labelId from a YAML/JSON file.

    Accepted forms: a mapping ``{index: class}`` or a list ``[class_of_0, class_of_1, ...]``, where a
    class is a Cityscapes name (``car``), a labelId (``26``), or ``{train_id: 13}``. Every output
    index ``0..num_outputs-1`` must be mapped.
    """
    path = Path(path)
    if not path.is_file():
        raise SegmentationError(f"class mapping file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise SegmentationError(f"class mapping {path}: invalid YAML/JSON: {err}") from err
    if isinstance(data, dict) and "classes" in data:
        data = data["classes"]
    if isinstance(data, list):
        data = dict(enumerate(data))
    if not isinstance(data, dict) or not data:
        raise SegmentationError(f"class mapping {path}: expected a mapping index -> class or a list of classes")
    table: dict[int, int] = {}
    for key, value in data.items():
        try:
            index = int(key)
        except (TypeError, ValueError) as err:
            raise SegmentationError(f"class mapping {path}: key {key!r} is not an output index") from err
        try:
            if isinstance(value, dict) and set(value) == {"train_id"}:
                label = label_by_train_id(int(value["train_id"]))
            else:
                label = lookup_label(value)
        except (KeyError, ValueError) as err:
            raise SegmentationError(f"class mapping {path}: index {index}: {err}") from err
        if label.id < 0:
            raise SegmentationError(f"class mapping {path}: index {index}: {label.name!r} has no labelId")
        table[index] = label.id
    size = num_outputs if num_outputs is not None else max(table) + 1
    missing = sorted(set(range(size)) - set(table))
    extra = sorted(i for i in table if i >= size or i < 0)
    if missing or extra:
        raise SegmentationError(
            f"class mapping {path} does not fit a model with {size} outputs: "
            f"unmapped indices {missing[:10]}, out-of-range indices {extra[:10]}"
        )
    return np.array([table[i] for i in range(size)], np.uint8)


def train_id_mapping() -> np.ndarray:
    """Output index -> labelId for a model predicting the 19 Cityscapes trainIds."""
    return np.array([label_by_train_id(t).id for t in range(NUM_TRAIN_IDS)], np.uint8)


def _model_input(image: np.ndarray, conf: SegmentationConfig, size: tuple[int, int] | None = None) -> np.ndarray:
    """1×3×h×w float32 normalised network input; ``size`` (w, h) forces a fixed input size."""
    h, w = image.shape[:2]
    if size is None and conf.resize_max > 0 and max(h, w) > conf.resize_max:
        scale = conf.resize_max / max(h, w)
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
    if size is not None and size != (w, h):
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA if size[0] < w else cv2.INTER_LINEAR)
    x = (image - np.array(conf.mean, np.float32)) / np.array(conf.std, np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None], np.float32)


def logits_to_labels(logits: np.ndarray, height: int, width: int, mapping: np.ndarray) -> np.ndarray:
    """Upsample C×h×w logits to the image size (bilinear, pixel-centre aligned), argmax, map to labelIds."""
    c = logits.shape[0]
    if c != len(mapping):
        raise SegmentationError(f"model has {c} output classes but the class mapping has {len(mapping)}")
    if logits.shape[1:] != (height, width):
        logits = np.stack([cv2.resize(ch, (width, height), interpolation=cv2.INTER_LINEAR) for ch in logits])
    return mapping[np.argmax(logits, axis=0)]


@SEGMENTERS.register("segformer")
class SegFormer(Segmenter):
    """``transformers`` SegformerForSemanticSegmentation from a local checkpoint folder.

    The output classes are mapped to labelIds by ``class_mapping`` if given, else by the checkpoint's
    ``id2label`` names when they are Cityscapes names, else (19 outputs) as Cityscapes trainIds.
    """

    name = "segformer"

    def __init__(self, conf: SegmentationConfig, label_dir: str | Path | None = None):
        super().__init__(conf, label_dir)
        import torch

        try:
            from transformers import SegformerForSemanticSegmentation
        except ImportError as err:
            raise SegmentationError("segformer provider needs `pip install transformers`") from err
        path = Path(conf.checkpoint) if conf.checkpoint else None
        if path is None or not path.is_dir() or not (path / "config.json").is_file():
            raise SegmentationError(
                f"segformer checkpoint folder not found or has no config.json: {conf.checkpoint!r} "
                "(set semantics.segmentation.checkpoint to a folder saved with save_pretrained)"
            )
        try:
            self.model = SegformerForSemanticSegmentation.from_pretrained(str(path), local_files_only=True)
        except (OSError, ValueError) as err:
            raise SegmentationError(f"cannot load SegFormer checkpoint {path}: {err}") from err
        self.model = self.model.eval().to(conf.device)
        self.torch = torch
        num_labels = self.model.config.num_labels
        if num_labels is None:
            raise SegmentationError(f"SegFormer checkpoint {path} does not say its number of labels")
        n = int(num_labels)
        self.mapping = self._mapping(n, dict(self.model.config.id2label or {}))

    def _mapping(self, n: int, id2label: dict) -> np.ndarray:
        if self.conf.class_mapping:
            return read_class_mapping(self.conf.class_mapping, n)
        try:
            return np.array([label_by_name(str(id2label[i])).id for i in range(n)], np.uint8)
        except KeyError:
            pass
        if n == NUM_TRAIN_IDS:
            logger.warning("segformer: id2label holds no Cityscapes names; reading the %d outputs as trainIds", n)
            return train_id_mapping()
        raise SegmentationError(
            f"segformer checkpoint {self.conf.checkpoint} has {n} classes that are not Cityscapes classes; "
            "give semantics.segmentation.class_mapping"
        )

    def _segment(self, name: str, image: np.ndarray) -> np.ndarray:
        x = self.torch.from_numpy(_model_input(image, self.conf)).to(self.conf.device)
        with self.torch.inference_mode():
            logits = self.model(pixel_values=x).logits[0].float().cpu().numpy()
        return logits_to_labels(logits, image.shape[0], image.shape[1], self.mapping)


@SEGMENTERS.register("onnx")
class OnnxSegmenter(Segmenter):
    """Any ONNX segmentation model: input 1×3×H×W normalised RGB; output 1×C×h×w scores or 1×h×w indices.

    ``class_mapping`` (required) maps the model's output indices to Cityscapes classes. A model with a
    fixed input size gets the image resized to it; a dynamic one gets ``resize_max``.
    """

    name = "onnx"

    def __init__(self, conf: SegmentationConfig, label_dir: str | Path | None = None):
        super().__init__(conf, label_dir)
        try:
            import onnxruntime as ort
        except ImportError as err:
            raise SegmentationError("onnx provider needs `pip install onnxruntime`") from err
        path = Path(conf.checkpoint)
        if not conf.checkpoint or not path.is_file():
            raise SegmentationError(
                f"onnx model file not found: {conf.checkpoint!r} (semantics.segmentation.checkpoint)"
            )
        if not conf.class_mapping:
            raise SegmentationError("onnx provider needs semantics.segmentation.class_mapping (output index -> class)")
        try:
            self.session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        except Exception as err:  # onnxruntime raises its own exception types
            raise SegmentationError(f"cannot load ONNX model {path}: {err}") from err
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        shape = list(inp.shape)
        if len(shape) != 4:
            raise SegmentationError(f"ONNX model {path}: expected a 4-D image input, got shape {shape}")
        self.fixed_size = (shape[3], shape[2]) if all(isinstance(s, int) for s in shape[2:]) else None
        out_shape = self.session.get_outputs()[0].shape
        n_out = out_shape[1] if len(out_shape) == 4 and isinstance(out_shape[1], int) else None
        self.mapping = read_class_mapping(conf.class_mapping, n_out)

    def _segment(self, name: str, image: np.ndarray) -> np.ndarray:
        h, w = image.shape[:2]
        x = _model_input(image, self.conf, self.fixed_size)
        out = np.asarray(self.session.run(None, {self.input_name: x})[0])
        if out.ndim == 4 and out.shape[1] > 1:
            return logits_to_labels(out[0].astype(np.float32), h, w, self.mapping)
        indices = out.reshape(out.shape[-2:]).astype(np.int64)
        if indices.min(initial=0) < 0 or indices.max(initial=0) >= len(self.mapping):
            raise SegmentationError(
                f"ONNX model output has class indices outside the class mapping (0..{len(self.mapping) - 1})"
            )
        labels = self.mapping[indices]
        return cv2.resize(labels, (w, h), interpolation=cv2.INTER_NEAREST) if labels.shape != (h, w) else labels


@SEGMENTERS.register("people")
class PeopleBoxes(Segmenter):
    """Person boxes of a shipped detector as a labelIds map (``person`` inside a box, 0 elsewhere).

    Only the ``human`` group is ever set; a photo without detections gets an all-zero map.
    """

    name = "people"

    def __init__(self, conf: SegmentationConfig, label_dir: str | Path | None = None):
        super().__init__(conf, label_dir)
        from semloc.semantics.people import build_detector

        self.detector = build_detector(conf.people_detector, conf.people_threshold, conf.resize_max)

    def _segment(self, name: str, image: np.ndarray) -> np.ndarray:
        from semloc.semantics.people import boxes_to_label_map

        det = self.detector(image)
        logger.debug("people: %d person box(es) in %s", len(det.boxes), name)
        return boxes_to_label_map(det.boxes, image.shape[:2], self.conf.people_shrink)


def write_class_mapping(path: str | Path, classes: list[str]) -> Path:
    """Write a class mapping file (index -> class name) — e.g. for a model exported by the user."""
    from semloc.io.atomic import atomic_write_text

    return atomic_write_text(path, json.dumps({i: c for i, c in enumerate(classes)}, indent=1))
