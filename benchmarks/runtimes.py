"""ALIKED per image on each runtime and LightGlue per pair with each attention, in one run, with the
FLOPs (torch.utils.flop_counter) and the compute-bound time beside the measured time.

    python benchmarks/runtimes.py [--threads 2] [--repeats 3] [--clock-ghz 2.45] [--output table.md]

ALIKED-n16, 1024 keypoints, on a real 640×480 photo (scikit-image ``astronaut``): torch, ONNX Runtime
and OpenVINO in float32 (``features.runtime``), and torch in bf16 where the CPU computes it natively
(AMX-BF16 / AVX512-BF16; elsewhere bf16 is emulated and not timed). LightGlue-ALIKED (adaptive depth
and width on, the defaults) on two Lund door photos (tests/data/lund_door) at 640 px, 1024 keypoints:
the packaged einsum cross-attention against semloc's fused one (``options.attention=sdpa``), with the
share of identical matches. Times are medians of ``--repeats`` after one warm-up run.

Compute-bound time = FLOPs ÷ peak; peak = threads × 2 FMA units × (8 float32 lanes with AVX2, 16 with
AVX-512) × 2 flop × clock (semloc.runtime.precision.cpu_peak). FLOPs are those torch's counter sees
on the torch path, with the CPU's fused attention that it lacks added (semloc.runtime.flops):
torchvision's deform_conv2d is not counted (the bound is a lower bound).
"""

from __future__ import annotations

import argparse
import logging
import statistics
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
LUND = ROOT / "tests" / "data" / "lund_door" / "images"


def _median_time(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--clock-ghz", type=float, default=0.0, help="CPU clock for the peak (default: BogoMIPS / 2)")
    parser.add_argument("--output", type=Path, help="also write the markdown table here")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)

    from semloc.runtime.threads import apply_thread_policy

    apply_thread_policy(args.threads)

    import torch

    from semloc.features.base import ExtractorConfig, build_extractor
    from semloc.features.compiled import runtime_available
    from semloc.io.images import read_image
    from semloc.matching.base import MatcherConfig, build_matcher
    from semloc.runtime.flops import count_flops
    from semloc.runtime.precision import cpu_peak, cpu_supports_bf16
    from semloc.testing import skimage_photo

    cpu = cpu_peak(torch.get_num_threads(), args.clock_ghz)
    lines = [
        f"CPU: {cpu.describe()}; torch {torch.__version__}",
        "",
        "| model | path | GFLOP | compute-bound | measured | measured ÷ bound | agreement |",
        "|---|---|---:|---:|---:|---:|---|",
    ]

    def row(name: str, path: str, flops: int, seconds: float, agreement: str) -> None:
        bound = cpu.bound_seconds(flops)
        lines.append(
            f"| {name} | {path} | {flops / 1e9:.1f} | {1000 * bound:.0f} ms | {1000 * seconds:.0f} ms | "
            f"{seconds / bound:.1f}× | {agreement} |"
        )
        print(lines[-1], flush=True)

    # -- ALIKED per image -------------------------------------------------------------------------
    photo = cv2.resize(skimage_photo("astronaut"), (640, 480), interpolation=cv2.INTER_AREA)
    base = dict(model="aliked", variant="aliked-n16", max_keypoints=1024, resize_max=640, nms_radius=4)
    reference = build_extractor(ExtractorConfig(**base, precision="float32"))
    ref_feats = reference(photo)
    flops = count_flops(lambda: reference(photo))
    paths = [("torch", "float32")] + [(r, "float32") for r in ("onnxruntime", "openvino") if runtime_available(r)]
    if cpu_supports_bf16():
        paths += (
            [("torch", "bfloat16"), ("openvino", "bfloat16")]
            if runtime_available("openvino")
            else [("torch", "bfloat16")]
        )
    for runtime, precision in paths:
        ex = build_extractor(ExtractorConfig(**base, precision=precision, runtime=runtime))
        feats = ex(photo)
        from scipy.spatial import cKDTree

        dist, idx = cKDTree(feats.keypoints).query(ref_feats.keypoints)
        cos = (ref_feats.descriptors * feats.descriptors[idx]).sum(1)
        agree = f"{100 * np.mean(dist < 0.1):.1f} % kp < 0.1 px, min cos {cos.min():.4f}"
        row(
            "ALIKED-n16 640×480, 1024 kp",
            f"{runtime} {precision}",
            flops,
            _median_time(lambda: ex(photo), args.repeats),
            agree,
        )
    if not cpu_supports_bf16():
        lines.append("| ALIKED-n16 | bf16 | | | not timed: bf16 is emulated on this CPU | | |")

    # -- LightGlue per pair ----------------------------------------------------------------------
    ex = build_extractor(ExtractorConfig(**base, precision="float32"))
    f0, f1 = ex(read_image(LUND / "DSC_0001.JPG")), ex(read_image(LUND / "DSC_0002.JPG"))
    matches = {}
    for attention in ("einsum", "sdpa"):
        conf = MatcherConfig(
            model="lightglue", features="aliked", precision="float32", options={"attention": attention}
        )
        matcher = build_matcher(conf)
        matcher.check({"family": "aliked", "descriptor_dim": 128})
        matches[attention] = matcher._match(f0, f1)[0]
        flops = count_flops(lambda: matcher._match(f0, f1))
        m0 = matches[attention]
        a = matches["einsum"]
        either = ((a >= 0) | (m0 >= 0)).sum()
        agree = f"{(m0 >= 0).sum()} matches, {100 * ((a >= 0) & (a == m0)).sum() / max(either, 1):.1f} % identical"
        name = f"LightGlue pair, {len(f0)}/{len(f1)} kp (adaptive)"
        row(name, f"{attention} float32", flops, _median_time(lambda: matcher._match(f0, f1), args.repeats), agree)

    table = "\n".join(lines)
    if args.output:
        args.output.write_text(table + "\n")
    print()
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
