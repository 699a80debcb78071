"""Write the downscaled Lund door copy used by the tests (tests/data/lund_door/).

Usage: python scripts/make_lund_testdata.py SRC_DIR DST_DIR [--long-side 968] [--quality 90]

SRC_DIR is the shared lund_door folder (images/ + colmap_ground_truth/). Every photo is resized by
the same factor (longest side → --long-side, INTER_AREA) and saved as JPEG with a short EXIF block
(Make, Model, Orientation, FocalLength, FocalLengthIn35mmFilm, PixelX/YDimension of the new size).
The COLMAP text model is rescaled to match (focal length and principal point × factor; the
SIMPLE_RADIAL k is in normalised coordinates and does not change) and written without its 2D/3D
points (semloc re-triangulates with its own features and never reads them).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from PIL import Image

EXIF_IFD = 0x8769


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("src", type=Path)
    ap.add_argument("dst", type=Path)
    ap.add_argument("--long-side", type=int, default=968)
    ap.add_argument("--quality", type=int, default=90)
    args = ap.parse_args()
    (args.dst / "images").mkdir(parents=True, exist_ok=True)
    (args.dst / "colmap").mkdir(parents=True, exist_ok=True)
    scale = None
    for path in sorted((args.src / "images").iterdir()):
        with Image.open(path) as img:
            src_exif = img.getexif()
            src_sub = src_exif.get_ifd(EXIF_IFD)
            w, h = img.size
            s = args.long_side / max(w, h)
            if scale is None:
                scale = s
            assert abs(s - scale) < 1e-12, "all photos must share one size"
            new = img.convert("RGB").resize((round(w * s), round(h * s)), Image.Resampling.LANCZOS)
        exif = Image.Exif()
        exif[0x010F] = src_exif.get(0x010F, "")  # Make
        exif[0x0110] = src_exif.get(0x0110, "")  # Model
        exif[0x0112] = 1  # Orientation
        sub = exif.get_ifd(EXIF_IFD)
        sub[0x920A] = src_sub[0x920A]  # FocalLength (mm)
        sub[0xA405] = src_sub[0xA405]  # FocalLengthIn35mmFilm
        sub[0xA002], sub[0xA003] = new.size  # PixelX/YDimension
        new.save(args.dst / "images" / path.name, quality=args.quality, exif=exif)
    assert scale is not None
    gt = args.src / "colmap_ground_truth"
    cam_lines = []
    for line in (gt / "cameras.txt").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            cam_lines.append(line)
            continue
        cid, model, w, h, f, cx, cy, *rest = line.split()
        assert model == "SIMPLE_RADIAL"
        vals = [float(f) * scale, float(cx) * scale, float(cy) * scale]
        cam_lines.append(
            f"{cid} {model} {round(int(w) * scale)} {round(int(h) * scale)} "
            + " ".join(f"{v:.6g}" for v in vals)
            + " "
            + " ".join(rest)
        )
    (args.dst / "colmap" / "cameras.txt").write_text("\n".join(cam_lines) + "\n")
    out = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID) -- removed in this copy",
    ]
    lines = [ln for ln in (gt / "images.txt").read_text().splitlines() if not ln.startswith("#")]
    for i in range(0, len(lines), 2):
        out += [lines[i].strip(), ""]
    (args.dst / "colmap" / "images.txt").write_text("\n".join(out) + "\n")
    (args.dst / "colmap" / "points3D.txt").write_text(
        "# 3D point list: removed in this copy (semloc re-triangulates)\n"
    )
    print(f"scale {scale:.6f}")


if __name__ == "__main__":
    main()
