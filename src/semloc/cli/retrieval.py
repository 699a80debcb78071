"""``semloc retrieve``: query → reference pairs from global descriptors."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from semloc.cli.common import add_config_args, add_executor_args, build_config, config_help, executor_config
from semloc.retrieval.config import RetrievalConfig

logger = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "retrieve",
        help="retrieve the most similar reference images of each query (VLAD / NetVLAD / checkpoint)",
        description=(
            "Write a pairs file of every query and its num_loc most similar references. The images are "
            "those of --dataset, or listed one per line in --refs / --queries. With --dataset and "
            "ground-truth query poses, prints retrieval recall@1/5/10 per condition."
        ),
        epilog=config_help(RetrievalConfig),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--features", type=Path, required=True, help="local features file of all images (.h5)")
    p.add_argument("--output", type=Path, required=True, help="output folder (caches and the pairs file)")
    p.add_argument("--dataset", type=Path, help="dataset folder (references and queries)")
    p.add_argument("--refs", type=Path, help="text file: reference image names")
    p.add_argument("--queries", type=Path, help="text file: query image names")
    p.add_argument("--images", type=Path, help="image folder (image-input checkpoints only)")
    p.add_argument("--recall-distance", type=float, default=5.0, help="recall: metres to count as a good reference")
    p.add_argument("--recall-angle", type=float, default=20.0, help="recall: degrees to count as a good reference")
    add_config_args(p)
    add_executor_args(p)
    p.set_defaults(func=run)


def _names(path: Path) -> list[str]:
    from semloc.io.names import read_name_list

    return read_name_list(path)


def run(args: argparse.Namespace) -> int:
    from semloc.retrieval.recall import recall_by_condition
    from semloc.retrieval.retrieve import retrieve

    conf = build_config(RetrievalConfig, None, args)
    ds = None
    if args.dataset is not None:
        from semloc.datasets import load_dataset

        ds = load_dataset(args.dataset)
        refs, queries = [r.name for r in ds.references], [q.name for q in ds.queries]
        images = args.images or ds.image_dir
    elif args.refs is not None and args.queries is not None:
        refs, queries, images = _names(args.refs), _names(args.queries), args.images
    else:
        raise FileNotFoundError("give --dataset, or both --refs and --queries")
    pairs = retrieve(args.features, refs, queries, conf, args.output, images=images, executor=executor_config(args))
    print(f"pairs: {pairs}")
    if ds is not None and any(q.pose is not None for q in ds.queries):
        rec = recall_by_condition(pairs, ds.queries, ds.references, args.recall_distance, args.recall_angle)
        print(f"retrieval recall within {args.recall_distance:g} m / {args.recall_angle:g}°:")
        for cond, r in rec.items():
            print(f"  {cond:<12} " + json.dumps(r))
    return 0
