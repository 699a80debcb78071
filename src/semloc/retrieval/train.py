"""Fine-tune a NetVLAD layer on images with known poses (weakly supervised triplets, as in NetVLAD).

The layer (thesis Eq. 4.4-4.6) starts from the k-means vocabulary of the images' local descriptors
and is trained with a triplet margin loss: for an anchor image, a *positive* is an image within
``positive_m`` metres and ``positive_deg`` degrees, a *negative* one farther than ``negative_m``
metres; the hardest of ``num_negatives`` sampled negatives is used. The local descriptors stay fixed
(they come from the features file), so training is cheap on a CPU. The result is a semloc checkpoint
for ``RetrievalConfig(method="checkpoint", checkpoint=...)``.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from semloc.config import to_dict
from semloc.geometry import Pose, pose_error
from semloc.io.atomic import atomic_write_text
from semloc.retrieval.checkpoint import save_checkpoint
from semloc.retrieval.config import NetVLADTrainConfig, RetrievalConfig
from semloc.retrieval.netvlad import NetVLAD
from semloc.retrieval.retrieve import LocalDescriptors, RetrievalError, sample_descriptors, single_torch_thread
from semloc.retrieval.vlad import kmeans, soft_assignment_alpha

logger = logging.getLogger(__name__)


def _neighbours(names: list[str], poses: dict[str, Pose], conf: NetVLADTrainConfig) -> tuple[list, list]:
    pos, neg = [], []
    for a in names:
        pa = poses[a]
        p_i, n_i = [], []
        for j, b in enumerate(names):
            if b == a:
                continue
            dt, dr = pose_error(poses[b], pa)
            if dt <= conf.positive_m and dr <= conf.positive_deg:
                p_i.append(j)
            elif dt > conf.negative_m:
                n_i.append(j)
        pos.append(p_i)
        neg.append(n_i)
    return pos, neg


@torch.no_grad()
def triplet_loss_all(
    layer: NetVLAD, descs: list[torch.Tensor], anchors: list[int], pos: list, neg: list, margin: float
) -> float:
    """Mean triplet loss over every anchor and each of its positives against its hardest negative."""
    v = torch.cat([layer(d[None]) for d in descs])
    d2 = torch.cdist(v, v) ** 2
    losses = [torch.relu(d2[a, pos[a]] - d2[a, neg[a]].min() + margin).mean() for a in anchors]
    return float(torch.stack(losses).mean())


def _triplet(
    layer: NetVLAD,
    descs: list[torch.Tensor],
    a: int,
    pos: list,
    neg: list,
    conf: NetVLADTrainConfig,
    rng: np.random.Generator,
) -> torch.Tensor:
    """Triplet margin loss of anchor ``a``: a random positive against the hardest of the sampled negatives."""
    p = pos[a][rng.integers(len(pos[a]))]
    negs = rng.choice(neg[a], size=min(conf.num_negatives, len(neg[a])), replace=False)
    va, vp = layer(descs[a][None]), layer(descs[p][None])
    vn = torch.cat([layer(descs[j][None]) for j in negs])
    return torch.relu(((va - vp) ** 2).sum() - ((va - vn) ** 2).sum(1).min() + conf.margin)


def train_netvlad(features: Path, poses: dict[str, Pose], conf: NetVLADTrainConfig, output: Path) -> Path:
    """Train on the images ``poses`` names (all must be in ``features``); returns the checkpoint path.

    Also writes ``<output>.json`` with the config, the loss per iteration, the mean triplet loss over
    all anchors before and after training, and the number of usable anchors.
    """
    with single_torch_thread(True):  # many tiny ops: threads only add hand-off cost on a CPU
        return _train(Path(features), poses, conf, Path(output))


def _train(features: Path, poses: dict[str, Pose], conf: NetVLADTrainConfig, output: Path) -> Path:
    names = sorted(poses)
    rconf = RetrievalConfig(num_clusters=conf.num_clusters, max_descriptors_per_image=conf.max_descriptors_per_image)
    with LocalDescriptors(features, rconf) as read:
        descs = [torch.from_numpy(read(n)) for n in tqdm(names, desc="load descriptors", unit="img", disable=None)]
        sample = sample_descriptors(read, names, conf.max_kmeans_descriptors, conf.seed)
    if len(sample) < conf.num_clusters:
        raise RetrievalError(f"only {len(sample)} descriptors in {features} for num_clusters={conf.num_clusters}")
    centroids, _ = kmeans(sample, conf.num_clusters, 25, conf.seed)
    layer = NetVLAD.from_vocabulary(centroids, soft_assignment_alpha(sample, centroids))
    pos, neg = _neighbours(names, poses, conf)
    anchors = [i for i in range(len(names)) if pos[i] and neg[i]]
    if not anchors:
        raise RetrievalError(
            f"no image has both a positive (≤ {conf.positive_m} m, {conf.positive_deg}°) and a negative "
            f"(> {conf.negative_m} m): check the poses or the thresholds"
        )
    torch.manual_seed(conf.seed)
    rng = np.random.default_rng(conf.seed)
    optim = torch.optim.Adam(layer.parameters(), lr=conf.learning_rate)
    before = triplet_loss_all(layer, descs, anchors, pos, neg, conf.margin)
    losses: list[float] = []
    for _ in tqdm(range(conf.iterations), desc="train netvlad", unit="it", disable=None):
        batch = rng.choice(anchors, size=min(conf.batch_size, len(anchors)), replace=False)
        loss = torch.stack([_triplet(layer, descs, int(a), pos, neg, conf, rng) for a in batch]).mean()
        optim.zero_grad()
        loss.backward()
        optim.step()
        losses.append(float(loss.detach()))
    layer.eval()
    after = triplet_loss_all(layer, descs, anchors, pos, neg, conf.margin)
    path = save_checkpoint(output, layer, "netvlad", num_clusters=conf.num_clusters, dim=int(centroids.shape[1]))
    report = {
        "config": to_dict(conf),
        "anchors": len(anchors),
        "images": len(names),
        "loss": losses,
        "loss_all_before": before,
        "loss_all_after": after,
    }
    atomic_write_text(output.with_name(output.name + ".json"), json.dumps(report) + "\n")
    logger.info(
        "NetVLAD trained on %d anchors: mean triplet loss over all anchors %.4f → %.4f", len(anchors), before, after
    )
    return path
