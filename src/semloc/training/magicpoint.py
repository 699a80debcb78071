"""MagicPoint: the SuperPoint encoder + detector head trained on Synthetic Shapes (thesis §4.7.2).

The detector loss is the cross-entropy of the 65-way cell classification (64 pixel positions of
the 8×8 cell + a dustbin for "no point"). Training is resumable: the state is saved to
``<output>/checkpoint.pt`` every ``checkpoint_every`` steps and the batch of step ``k`` is a pure
function of ``(seed, k)``, so an interrupted run continues exactly where it stopped. The best
model on the held-out validation shapes (mAP) is exported in the public state-dict format.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from semloc.config import field, to_dict
from semloc.features.superpoint import (
    SuperPointNet,
    fold_batchnorm,
    heatmap_keypoints,
    logits_to_heatmap,
    pad_to_cells,
    save_state_dict,
)
from semloc.training.common import (
    RunLog,
    autocast,
    check_same_config,
    load_training_state,
    save_training_state,
    set_threads,
    write_run_record,
)
from semloc.training.metrics import APAccumulator
from semloc.training.shapes import ShapesConfig, points_to_cells, sample_at

logger = logging.getLogger(__name__)

#: seed offset of the held-out Synthetic Shapes (never used for training)
VALIDATION_SEED_OFFSET = 10_000


@dataclass
class MagicPointConfig:
    output: str = field("outputs/magicpoint", help="run folder (checkpoint, log, exported weights)")
    shapes: ShapesConfig = field(ShapesConfig(), help="Synthetic Shapes generator")
    steps: int = field(20000, help="training steps")
    batch_size: int = field(16, help="images per step")
    crop: int = field(0, help="train on crop×crop patches (multiple of 8) centred near a junction; 0 = whole images")
    lr: float = field(1e-3, help="Adam learning rate")
    seed: int = field(0, help="seed of the training data and initialisation")
    batchnorm: bool = field(True, help="train with batch norm (folded into the convolutions on export)")
    val_size: int = field(200, help="held-out shapes for model selection")
    val_every: int = field(500, help="evaluate validation mAP every this many steps")
    checkpoint_every: int = field(100, help="save the resumable state every this many steps")
    nms_radius: int = field(4, help="NMS radius for the validation mAP")
    num_threads: int = field(1, help="torch threads (0 = torch default)")
    precision: str = field("bf16", help="bf16 (mixed precision, faster on CPUs with AMX) or fp32")
    max_minutes: float = field(0.0, help="stop after this many minutes of training in this call (0 = no limit)")


def junction_crop(
    image: np.ndarray, points: np.ndarray, size: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """A size×size patch that contains a random junction (80 %) or lies anywhere (20 %, or when
    there is none); points shifted into the patch. Patches spend the compute where the labels are."""
    h, w = image.shape
    if len(points) and rng.random() < 0.8:
        cx, cy = points[rng.integers(len(points))] + rng.uniform(-size / 3, size / 3, 2)
        x0 = int(np.clip(round(cx - size / 2), 0, w - size))
        y0 = int(np.clip(round(cy - size / 2), 0, h - size))
    else:
        x0, y0 = int(rng.integers(0, w - size + 1)), int(rng.integers(0, h - size + 1))
    pts = points - np.array([x0, y0], np.float32)
    keep = (pts[:, 0] > -0.5) & (pts[:, 1] > -0.5) & (pts[:, 0] < size - 0.5) & (pts[:, 1] < size - 0.5)
    return image[y0 : y0 + size, x0 : x0 + size], pts[keep]


def shapes_batch(
    conf: ShapesConfig, seed: int, indices: range | list[int], crop: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Images B×1×H×W and cell labels B×Hc×Wc for the given data-set indices (optionally
    ``crop``-sized junction patches)."""
    images, labels = [], []
    for i in indices:
        s = sample_at(conf, seed, i)
        rng = np.random.default_rng([seed, i, 1])
        img, pts = (s.image, s.points) if crop <= 0 else junction_crop(s.image, s.points, crop, rng)
        images.append(np.ascontiguousarray(img))
        labels.append(points_to_cells(pts, img.shape[0], img.shape[1], rng))
    return torch.from_numpy(np.stack(images))[:, None], torch.from_numpy(np.stack(labels))


def detector_loss(logits: torch.Tensor, labels: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Cross-entropy of the cell classification; ``valid`` (B×Hc×Wc bool) masks cells out."""
    loss = F.cross_entropy(logits, labels, reduction="none")
    if valid is None:
        return loss.mean()
    valid = valid.to(loss.dtype)
    return (loss * valid).sum() / valid.sum().clamp(min=1.0)


@torch.inference_mode()
def heatmaps(net: SuperPointNet, images: torch.Tensor, chunk: int = 16, precision: str = "fp32") -> torch.Tensor:
    """B×H×W detector heatmaps of B×1×H×W images (any size; padded to cells internally)."""
    net.eval()
    out = []
    for i in range(0, len(images), chunk):
        padded, (h, w) = pad_to_cells(images[i : i + chunk])
        with autocast(precision):
            logits = net.detector_logits(net.encode(padded))
        out.append(logits_to_heatmap(logits.float())[:, :h, :w])
    return torch.cat(out)


def validation_set(conf: ShapesConfig, seed: int, size: int) -> tuple[torch.Tensor, list[np.ndarray]]:
    """Held-out shapes: images and ground-truth points."""
    samples = [sample_at(conf, seed + VALIDATION_SEED_OFFSET, i) for i in range(size)]
    return torch.from_numpy(np.stack([s.image for s in samples]))[:, None], [s.points for s in samples]


def heatmap_map(
    heat: torch.Tensor, gts: list[np.ndarray], nms_radius: int = 4, dist: float = 2.0, max_keypoints: int = 300
) -> float:
    """mAP of NMS'd heatmap detections against ground-truth points."""
    acc = APAccumulator(dist=dist)
    for h, gt in zip(heat, gts):
        xy, scores = heatmap_keypoints(h, threshold=1e-4, nms_radius=nms_radius, max_keypoints=max_keypoints)
        acc.add(xy.numpy(), scores.numpy(), gt)
    return acc.value()


def _magicpoint_resume(conf: MagicPointConfig, ckpt_path: Path, net: SuperPointNet, opt) -> tuple[int, float, int]:
    """(step, best val mAP, its step) from the checkpoint (which must be of the same run), or a fresh start."""
    state = load_training_state(ckpt_path)
    if state is None:
        return 0, -1.0, -1
    check_same_config(
        state["config"],
        conf,
        ckpt_path,
        ignore=(
            "steps",
            "max_minutes",
            "num_threads",
            "val_every",
            "checkpoint_every",
            "precision",
            "batch_size",
            "crop",
        ),
    )
    net.load_state_dict(state["model"])
    opt.load_state_dict(state["optimizer"])
    step, best, best_step = state["step"], state["best_map"], state["best_step"]
    logger.info("resuming MagicPoint from step %d (best val mAP %.3f at %d)", step, best, best_step)
    return step, best, best_step


def _magicpoint_loss(net: SuperPointNet, conf: MagicPointConfig, step: int) -> torch.Tensor:
    """The detector loss of training step ``step``'s batch (data-set index = step·batch + b:
    resumable, distinct images while the batch size is fixed)."""
    images, labels = shapes_batch(
        conf.shapes, conf.seed, range(step * conf.batch_size, (step + 1) * conf.batch_size), conf.crop
    )
    with autocast(conf.precision):
        logits = net.detector_logits(net.encode(images))
    return detector_loss(logits.float(), labels)


def train_magicpoint(conf: MagicPointConfig) -> Path:
    """Train (or resume) MagicPoint; returns the exported best weights (public format, float16)."""
    set_threads(conf.num_threads)
    out = Path(conf.output)
    ckpt_path = out / "checkpoint.pt"
    log = RunLog(out / "log.jsonl")
    torch.manual_seed(conf.seed)
    net = SuperPointNet(descriptor=False, batchnorm=conf.batchnorm)
    opt = torch.optim.Adam(net.parameters(), lr=conf.lr)
    step, best, best_step = _magicpoint_resume(conf, ckpt_path, net, opt)
    val_images, val_gt = validation_set(conf.shapes, conf.seed, conf.val_size)
    start = time.time()
    bar = tqdm(total=conf.steps, initial=step, desc="magicpoint", unit="step")
    losses: list[float] = []

    def save() -> None:
        save_training_state(
            ckpt_path,
            {
                "model": net.state_dict(),
                "optimizer": opt.state_dict(),
                "step": step,
                "best_map": best,
                "best_step": best_step,
                "config": to_dict(conf),
            },
        )

    while step < conf.steps:
        if conf.max_minutes > 0 and (time.time() - start) > conf.max_minutes * 60:
            logger.info("time budget of %.1f min reached at step %d", conf.max_minutes, step)
            break
        net.train()
        loss = _magicpoint_loss(net, conf, step)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        losses.append(float(loss.detach()))
        bar.update(1)
        bar.set_postfix(loss=f"{np.mean(losses[-50:]):.3f}", best=f"{best:.3f}")
        if step % conf.val_every == 0 or step == conf.steps:
            val = heatmap_map(heatmaps(net, val_images), val_gt, conf.nms_radius)
            log.write(
                step=step, loss=float(np.mean(losses[-conf.val_every :])), val_map=val, elapsed_s=time.time() - start
            )
            logger.info("step %d: loss %.4f, val mAP %.4f", step, np.mean(losses[-conf.val_every :]), val)
            if val > best:
                best, best_step = val, step
                export = fold_batchnorm(net.eval()) if conf.batchnorm else net
                save_state_dict(export, out / "magicpoint_best.pth", half=True)
        if step % conf.checkpoint_every == 0:
            save()
    bar.close()
    save()
    write_run_record(out / "config.json", conf, {"step": step, "best_val_map": best, "best_step": best_step})
    return out / "magicpoint_best.pth"
