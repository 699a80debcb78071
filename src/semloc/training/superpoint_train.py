"""Joint SuperPoint training (thesis §4.7.1): detector + descriptor on homography pairs.

Each sample is a training crop with its pseudo-label points (from homographic adaptation) and a
randomly warped copy. Loss = detector cross-entropy on both images (warped labels; cells outside
the warp masked) + ``descriptor_weight`` × the descriptor hinge loss over all cell pairs: a pair of
cells corresponds when the warped centre of one lies within ``positive_radius`` px of the other's
centre; positives are pushed above ``positive_margin`` cosine similarity (weighted by
``positive_weight``), the rest below ``negative_margin``.

Semantic variant (a) of thesis Ch. 9: ``mask_dynamic`` blacks out human/vehicle pixels in the
training images (variant (b) is done at pseudo-label export). The encoder and detector start from
a MagicPoint training checkpoint; the run resumes from ``<output>/checkpoint.pt``.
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
from semloc.features.superpoint import CELL, SuperPointNet, fold_batchnorm, save_state_dict
from semloc.io.h5 import iter_entries
from semloc.training.common import (
    CheckpointError,
    RunLog,
    autocast,
    check_same_config,
    load_training_state,
    save_training_state,
    set_threads,
    write_run_record,
)
from semloc.training.data import ImageSourceConfig, TrainingImage, dynamic_mask, training_images
from semloc.training.homographies import HomographyConfig, inside, sample_homography, warp_image, warp_points
from semloc.training.magicpoint import detector_loss
from semloc.training.shapes import photometric_augment, points_to_cells

logger = logging.getLogger(__name__)


@dataclass
class SuperPointTrainConfig:
    output: str = field("outputs/superpoint", help="run folder")
    pseudo_labels: str = field("", help="HDF5 pseudo labels from `semloc train export-pseudo`")
    init: str = field("", help="MagicPoint training checkpoint (checkpoint.pt) to start from")
    sources: ImageSourceConfig = field(ImageSourceConfig(), help="training images (same as the export)")
    crop_height: int = field(120, help="height of the training patches")
    crop_width: int = field(160, help="width of the training patches")
    homography: HomographyConfig = field(HomographyConfig(), help="pair homographies")
    mask_dynamic: bool = field(False, help="semantic variant (a): black out human/vehicle pixels")
    steps: int = field(3000, help="training steps")
    batch_size: int = field(4, help="pairs per step")
    lr: float = field(5e-4, help="Adam learning rate")
    descriptor_weight: float = field(1.0, help="weight of the descriptor loss")
    positive_weight: float = field(250.0, help="weight of positive cell pairs in the hinge loss")
    positive_margin: float = field(1.0, help="positive margin (cosine similarity)")
    negative_margin: float = field(0.2, help="negative margin (cosine similarity)")
    positive_radius: float = field(8.0, help="cell centres this close (px) after warping correspond")
    seed: int = field(0, help="seed of pairs and augmentation")
    checkpoint_every: int = field(50, help="save the resumable state every this many steps")
    num_threads: int = field(1, help="torch threads (0 = torch default)")
    precision: str = field("bf16", help="bf16 (mixed precision, faster on CPUs with AMX) or fp32")
    max_minutes: float = field(0.0, help="stop after this many minutes in this call (0 = no limit)")


def read_pseudo_labels(path: str | Path) -> dict[str, np.ndarray]:
    """key → N×2 points of a pseudo-label file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pseudo-label file not found: {path}")
    return {name: arrays["points"] for name, arrays in iter_entries(path) if "points" in arrays}


def _crop(img: np.ndarray, pts: np.ndarray, mask: np.ndarray | None, size: tuple[int, int], rng: np.random.Generator):
    h, w = size
    y0 = int(rng.integers(0, img.shape[0] - h + 1))
    x0 = int(rng.integers(0, img.shape[1] - w + 1))
    pts = pts - np.array([x0, y0])
    pts = pts[inside(pts, w, h)]
    m = mask[y0 : y0 + h, x0 : x0 + w] if mask is not None else None
    return img[y0 : y0 + h, x0 : x0 + w], pts, m


def make_pair(item: TrainingImage, points: np.ndarray, conf: SuperPointTrainConfig, rng: np.random.Generator):
    """(img0, cells0, img1, cells1, valid1, H) for one training crop."""
    h, w = conf.crop_height, conf.crop_width
    mask = dynamic_mask(item.labels) if conf.mask_dynamic else None
    img, pts, m = _crop(item.image, points, mask, (h, w), rng)
    if m is not None:
        img = np.where(m, 0.0, img).astype(np.float32)
    H = sample_homography(rng, w, h, conf.homography)
    img1 = warp_image(img, H, (w, h))
    pts1 = warp_points(H, pts)
    pts1 = pts1[inside(pts1, w, h)]
    valid1 = warp_image(np.ones((h, w), np.float32), H, (w, h), nearest=True)
    valid_cells = valid1.reshape(h // CELL, CELL, w // CELL, CELL).min(axis=(1, 3)) > 0
    img0 = photometric_augment(img, rng)
    img1 = photometric_augment(img1, rng)
    return (img0, points_to_cells(pts, h, w, rng), img1, points_to_cells(pts1, h, w, rng), valid_cells, H)


def descriptor_loss(
    d0: torch.Tensor, d1: torch.Tensor, Hs: torch.Tensor, valid1: torch.Tensor, conf: SuperPointTrainConfig
) -> torch.Tensor:
    """Hinge loss over all cell pairs of B×D×Hc×Wc descriptor maps; ``Hs`` (B×3×3) maps 0 → 1."""
    b, d, hc, wc = d0.shape
    ys, xs = torch.meshgrid(torch.arange(hc), torch.arange(wc), indexing="ij")
    centres = torch.stack([xs, ys], -1).reshape(-1, 2).to(d0.dtype) * CELL + (CELL - 1) / 2  # (HcWc, 2)
    homog = torch.cat([centres, torch.ones(len(centres), 1, dtype=d0.dtype)], 1)
    warped = homog @ Hs.to(d0.dtype).transpose(1, 2)  # B × N × 3
    warped = warped[..., :2] / warped[..., 2:3]
    dist = torch.cdist(warped, centres[None].expand(b, -1, -1))  # B × N0 × N1
    positive = (dist <= conf.positive_radius).to(d0.dtype)
    sim = torch.einsum("bdn,bdm->bnm", d0.reshape(b, d, -1), d1.reshape(b, d, -1))
    pos = conf.positive_weight * positive * F.relu(conf.positive_margin - sim)
    neg = (1 - positive) * F.relu(sim - conf.negative_margin)
    weight = valid1.reshape(b, 1, -1).to(d0.dtype)
    return ((pos + neg) * weight).sum() / (weight.sum() * hc * wc).clamp(min=1.0)


def init_from_magicpoint(net: SuperPointNet, path: str | Path, state: dict | None = None) -> None:
    """Copy encoder + detector (and their batch norms) from a MagicPoint training checkpoint
    (``state``: the checkpoint already read from ``path``)."""
    state = state if state is not None else load_training_state(Path(path))
    if state is None:
        raise FileNotFoundError(f"MagicPoint checkpoint not found: {path}")
    own = net.state_dict()
    copied = {k: v for k, v in state["model"].items() if k in own and own[k].shape == v.shape}
    missing = [k for k in own if k not in copied and not k.startswith(("convD", "bn.convD"))]
    if missing:
        raise CheckpointError(f"{path}: MagicPoint checkpoint lacks {', '.join(missing)}")
    net.load_state_dict({**own, **copied})


def _superpoint_batch(items: list, labels: dict, conf: SuperPointTrainConfig, step: int) -> tuple[torch.Tensor, ...]:
    """(img0, img1, labels0, labels1, valid1, homographies) of training step ``step`` (seeded by it)."""
    rng = np.random.default_rng([conf.seed, step])
    batch = [
        make_pair(items[int(i)], labels[items[int(i)].key], conf, rng)
        for i in rng.integers(0, len(items), conf.batch_size)
    ]
    img0 = torch.from_numpy(np.stack([b[0] for b in batch]))[:, None]
    img1 = torch.from_numpy(np.stack([b[2] for b in batch]))[:, None]
    return (img0, img1, *(torch.from_numpy(np.stack([b[k] for b in batch])) for k in (1, 3, 4, 5)))


def _superpoint_losses(net: SuperPointNet, batch: tuple[torch.Tensor, ...], conf: SuperPointTrainConfig):
    """(detector loss, descriptor loss) of one batch."""
    img0, img1, lab0, lab1, valid1, Hs = batch
    with autocast(conf.precision):
        out0, out1 = net(img0), net(img1)
    det = detector_loss(out0["logits"].float(), lab0) + detector_loss(out1["logits"].float(), lab1, valid1)
    desc = descriptor_loss(
        F.normalize(out0["descriptors"].float(), dim=1),
        F.normalize(out1["descriptors"].float(), dim=1),
        Hs,
        valid1,
        conf,
    )
    return det, desc


def _superpoint_start(conf: SuperPointTrainConfig, ckpt_path: Path, state, init_state):
    """(network, optimizer, step) — fresh, resumed from the checkpoint, or initialised from MagicPoint."""
    torch.manual_seed(conf.seed)
    net = SuperPointNet(descriptor=True, batchnorm=True)
    opt = torch.optim.Adam(net.parameters(), lr=conf.lr)
    step = 0
    if state is not None:
        check_same_config(
            state["config"],
            conf,
            ckpt_path,
            ignore=("steps", "max_minutes", "num_threads", "checkpoint_every", "precision"),
        )
        net.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        step = state["step"]
        logger.info("resuming SuperPoint from step %d", step)
    elif conf.init:
        init_from_magicpoint(net, conf.init, init_state)
    return net, opt, step


def train_superpoint(conf: SuperPointTrainConfig) -> Path:
    """Train (or resume) SuperPoint; returns the exported weights (public format, float16)."""
    set_threads(conf.num_threads)
    out = Path(conf.output)
    ckpt_path = out / "checkpoint.pt"
    log = RunLog(out / "log.jsonl")
    # checkpoints first: a file that cannot be used stops the run before any data is read
    state = load_training_state(ckpt_path)
    init_state = None
    if state is None and conf.init:
        init_state = load_training_state(Path(conf.init))
        if init_state is None:
            raise FileNotFoundError(f"MagicPoint checkpoint not found: {conf.init}")
    labels = read_pseudo_labels(conf.pseudo_labels)
    items = [t for t in training_images(conf.sources) if t.key in labels]
    if not items:
        raise RuntimeError(f"no training crop of {conf.sources} has pseudo labels in {conf.pseudo_labels}")
    logger.info("SuperPoint training on %d crops", len(items))
    net, opt, step = _superpoint_start(conf, ckpt_path, state, init_state)
    start = time.time()
    bar = tqdm(total=conf.steps, initial=step, desc="superpoint", unit="step")
    hist: list[tuple[float, float]] = []

    def save() -> None:
        save_training_state(
            ckpt_path, {"model": net.state_dict(), "optimizer": opt.state_dict(), "step": step, "config": to_dict(conf)}
        )
        save_state_dict(fold_batchnorm(net.eval()), out / "superpoint.pth", half=True)

    while step < conf.steps:
        if conf.max_minutes > 0 and time.time() - start > conf.max_minutes * 60:
            logger.info("time budget of %.1f min reached at step %d", conf.max_minutes, step)
            break
        net.train()
        det, desc = _superpoint_losses(net, _superpoint_batch(items, labels, conf, step), conf)
        loss = det + conf.descriptor_weight * desc
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        hist.append((float(det.detach()), float(desc.detach())))
        bar.update(1)
        recent = np.mean(hist[-50:], axis=0)
        bar.set_postfix(det=f"{recent[0]:.3f}", desc=f"{recent[1]:.3f}")
        if step % conf.checkpoint_every == 0 or step == conf.steps:
            log.write(
                step=step,
                detector_loss=float(recent[0]),
                descriptor_loss=float(recent[1]),
                elapsed_s=time.time() - start,
            )
            save()
    bar.close()
    save()
    write_run_record(out / "config.json", conf, {"step": step, "crops": len(items)})
    return out / "superpoint.pth"
