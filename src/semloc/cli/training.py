"""``semloc train``: Synthetic Shapes, MagicPoint, homographic adaptation, SuperPoint, evaluation.

    semloc train shapes-preview --set output=shapes.png
    semloc train magicpoint --set output=runs/mp --set crop=64 --set batch_size=24
    semloc train export-pseudo --set weights=runs/mp/magicpoint_best.pth --set output=runs/pseudo.h5
    semloc train superpoint --set pseudo_labels=runs/pseudo.h5 --set init=runs/mp/checkpoint.pt
    semloc train evaluate --set models.magicpoint=runs/mp/magicpoint_best.pth
    semloc train netvlad --set dataset=city --set features=city.h5 --set output=netvlad.pth

Every stage resumes from its output (checkpoints, HDF5 store) when rerun with the same config.
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass
from pathlib import Path

from semloc.cli.common import add_config_args, build_config, config_help
from semloc.config import field
from semloc.retrieval.config import NetVLADTrainConfig
from semloc.training.shapes import ShapesConfig

logger = logging.getLogger(__name__)


@dataclass
class PreviewConfig:
    """Config of ``semloc train shapes-preview``."""

    output: str = field("shapes_preview.png", help="PNG grid to write")
    count: int = field(32, help="number of images")
    columns: int = field(8, help="images per row")
    seed: int = field(0, help="data-set seed")
    shapes: ShapesConfig = field(ShapesConfig(), help="generator config")


def _preview(conf: PreviewConfig) -> Path:
    import cv2
    import numpy as np

    from semloc.io.atomic import atomic_path
    from semloc.training.shapes import sample_at

    tiles = []
    for i in range(conf.count):
        s = sample_at(conf.shapes, conf.seed, i)
        tile = cv2.cvtColor(np.clip(s.image * 255, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)
        for x, y in s.points:
            cv2.circle(tile, (int(round(x)), int(round(y))), 2, (0, 0, 255), -1)
        tiles.append(tile)
    while len(tiles) % conf.columns:
        tiles.append(np.zeros_like(tiles[0]))
    grid = np.concatenate(
        [np.concatenate(tiles[r : r + conf.columns], 1) for r in range(0, len(tiles), conf.columns)], 0
    )
    out = Path(conf.output)
    with atomic_path(out, suffix=out.suffix) as tmp:
        cv2.imwrite(str(tmp), grid)
    return out


@dataclass
class NetVLADStageConfig:
    """Config of ``semloc train netvlad``: a global descriptor for ``retrieval.method: checkpoint``."""

    dataset: str = field("", help="dataset folder whose images have known poses (the training city)")
    features: str = field("", help="local features file of the dataset's images (.h5, semloc extract)")
    queries: bool = field(
        True, help="train on the queries' ground-truth poses too (every condition), not only references"
    )
    output: str = field("netvlad.pth", help="checkpoint to write; a .json report goes beside it")
    train: NetVLADTrainConfig = field(NetVLADTrainConfig(), help="training settings")


def _netvlad(conf: NetVLADStageConfig) -> Path:
    from semloc.config import ConfigError
    from semloc.datasets import load_dataset
    from semloc.retrieval.train import train_netvlad

    if not conf.dataset or not conf.features:
        raise ConfigError("semloc train netvlad needs --set dataset=FOLDER and --set features=FILE.h5")
    ds = load_dataset(conf.dataset)
    images = ds.references + (ds.queries if conf.queries else [])
    poses = {r.name: r.pose for r in images if r.pose is not None}
    if not poses:
        raise ConfigError(f"no image of dataset {conf.dataset} has a known pose: nothing to train on")
    return train_netvlad(Path(conf.features), poses, conf.train, Path(conf.output))


def _stage(name: str):
    """(config class, runner) of a stage, imported lazily (torch is slow to import)."""
    if name == "shapes-preview":
        return PreviewConfig, _preview
    if name == "magicpoint":
        from semloc.training.magicpoint import MagicPointConfig, train_magicpoint

        return MagicPointConfig, train_magicpoint
    if name == "export-pseudo":
        from semloc.training.adaptation import ExportConfig, run_export

        return ExportConfig, run_export
    if name == "superpoint":
        from semloc.training.superpoint_train import SuperPointTrainConfig, train_superpoint

        return SuperPointTrainConfig, train_superpoint
    if name == "evaluate":
        from semloc.training.evaluate import DetectorEvaluationConfig, run_evaluation

        return DetectorEvaluationConfig, run_evaluation
    if name == "netvlad":
        return NetVLADStageConfig, _netvlad
    raise KeyError(name)


STAGES = {
    "shapes-preview": "write a PNG grid of Synthetic Shapes with their junction points",
    "magicpoint": "train MagicPoint on Synthetic Shapes (resumable)",
    "export-pseudo": "homographic adaptation: pseudo-label points for real images (HDF5, resumable)",
    "superpoint": "train SuperPoint on pseudo labels and homography pairs (resumable)",
    "evaluate": "detector evaluation: Synthetic Shapes mAP, repeatability, dynamic share",
    "netvlad": "train a NetVLAD global descriptor on images with known poses (retrieval.method: checkpoint)",
}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train and evaluate semloc's own SuperPoint, or a NetVLAD retrieval descriptor",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    stages = p.add_subparsers(dest="stage", metavar="STAGE")
    for name, help_ in STAGES.items():
        sp = stages.add_parser(
            name, help=help_, description=help_, epilog="--help-config lists the config keys (--set KEY=VALUE)"
        )
        sp.add_argument("--help-config", action="store_true", help="list the config keys and exit")
        add_config_args(sp)
        sp.set_defaults(func=run, stage=name)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def run(args: argparse.Namespace) -> int:
    cls, runner = _stage(args.stage)
    if args.help_config:
        print(config_help(cls))
        return 0
    conf = build_config(cls, None, args)
    result = runner(conf)
    logger.info("%s done: %s", args.stage, result)
    return 0
