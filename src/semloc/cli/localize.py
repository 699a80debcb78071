"""``semloc localize --map MAP PHOTO...``: localize new photos against a built map (the map is not modified)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from semloc.cli.common import add_fuse_arg, add_people_args, load_map, people_filter

if TYPE_CHECKING:
    from semloc.geometry import Camera


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "localize",
        help="localize photos against a map built with 'semloc map build'",
        description=(
            "One JSON record per photo (name, success, qvec w,x,y,z and tvec world to camera, camera centre, camera "
            "and its source given|exif|default-fov|refined|estimated, focal length, position and rotation "
            "uncertainty, calibrated confidence, matches, inliers, retrieved references, timings, reason on "
            "failure). Intrinsics: --intrinsics, else EXIF (refined with --camera refine|estimate), else estimated "
            "(--camera estimate) or a default field of view. The map is only read."
        ),
    )
    p.add_argument("--map", type=Path, required=True, help="map folder")
    add_fuse_arg(p)
    p.add_argument("photos", type=Path, nargs="+", metavar="PHOTO", help="photos to localize")
    p.add_argument(
        "--intrinsics",
        metavar="JSON|FILE",
        help="camera of the photos: a JSON object {model, width, height, params} (COLMAP order), a file holding "
        "one, or a file with 'name MODEL W H params...' lines (per photo, by file name)",
    )
    p.add_argument(
        "--camera",
        choices=["fixed", "refine", "estimate"],
        help="photos without --intrinsics: fixed (EXIF / default field of view as is), refine (refine the focal "
        "length and a radial term with the pose), estimate (as refine; without EXIF the focal length is "
        "estimated, starting from the default field of view); default: the map's localization.camera_mode",
    )
    p.add_argument(
        "--normalize",
        choices=["none", "clahe", "gamma", "auto"],
        help="what is done to each photo before extraction: none, clahe (local contrast), gamma (brighten), auto "
        "(clahe on dark or low-contrast photos only); default: the map's normalize.method (none); the record's "
        "normalized field says what was done",
    )
    p.add_argument("--output", type=Path, required=True, help="results file")
    p.add_argument(
        "--format",
        choices=["jsonl", "txt", "kapture"],
        default="jsonl",
        help="jsonl: one JSON record per photo; txt: visuallocalization.net 'name qw qx qy qz tx ty tz' lines "
        "(localized photos only) and the JSON records next to it as OUTPUT.jsonl; kapture: OUTPUT is a kapture "
        "folder (the photos' cameras as sensors, every photo a camera record, the localized ones in "
        "sensors/trajectories.txt) and the JSON records next to it as OUTPUT.jsonl",
    )
    p.add_argument(
        "--relative-to",
        type=Path,
        metavar="DIR",
        help="name each photo by its path relative to DIR (default: its file name)",
    )
    p.add_argument("--device", help="torch device for the models (default: the map's, cpu)")
    add_people_args(p, "each photo before matching (the record's num_dropped_people says how many)")
    p.set_defaults(func=localize_command)


def _intrinsics(value: str | None, names: list[str]) -> dict[str, dict[str, Any] | Camera]:
    """{photo name: intrinsics dict or Camera} from --intrinsics."""
    from semloc.datasets.common import read_intrinsics_list
    from semloc.errors import SemlocError

    if value is None:
        return {}
    text, where = value, "--intrinsics"
    path = Path(value)
    if not value.lstrip().startswith("{") and path.is_file():
        text, where = path.read_text(), str(path)
        if not text.lstrip().startswith("{"):
            cams = read_intrinsics_list(path)
            missing = [n for n in names if n not in cams]
            if missing:
                raise SemlocError(f"{path}: no camera for photo {missing[0]!r}")
            return {n: cams[n] for n in names}
    elif not value.lstrip().startswith("{"):
        raise SemlocError(f"--intrinsics: {value!r} is neither a JSON object nor an existing file")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise SemlocError(f"{where}: not valid JSON ({err.msg} at line {err.lineno} column {err.colno})") from None
    return {n: data for n in names}


def _name(photo: Path, root: Path | None) -> str:
    from semloc.errors import SemlocError

    if root is None:
        return photo.name
    try:
        return photo.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        raise SemlocError(f"photo {photo} is not under --relative-to {root}") from None


def _write_kapture(folder: Path, results: list) -> Path:
    """The photos as a kapture folder: equal cameras share a sensor, timestamps number the photos in
    the given order, trajectories hold the localized ones (world → camera)."""
    from semloc.errors import SemlocError
    from semloc.geometry import Camera
    from semloc.io.kapture import KaptureImage, camera_ids, write_kapture

    if folder.exists() and (not folder.is_dir() or any(p for p in folder.iterdir() if p.name != "sensors")):
        raise SemlocError(f"--output {folder}: for --format kapture a new or kapture-only folder is needed")
    # a photo that failed before its camera was known (unreadable) has no camera record to write
    kept = [(i, r) for i, r in enumerate(results) if r.camera]
    cams = [Camera(r.camera["model"], r.camera["width"], r.camera["height"], r.camera["params"]) for _, r in kept]
    images = [
        KaptureImage(r.name, i, sid, cam, r.pose if r.success else None)
        for (i, r), cam, sid in zip(kept, cams, camera_ids(cams), strict=True)
    ]
    return write_kapture(folder, images)


def localize_command(args: argparse.Namespace) -> int:
    import logging

    from semloc.errors import SemlocError
    from semloc.io.atomic import atomic_write_text
    from semloc.io.poses import format_pose_line

    log = logging.getLogger("semloc.localize")
    for photo in args.photos:
        if not photo.is_file():
            raise SemlocError(f"photo not found: {photo}")
    names = [_name(p, args.relative_to) for p in args.photos]
    if len(set(names)) != len(names):
        raise SemlocError("two photos share a name; results are keyed by name (use --relative-to)")
    intrinsics = _intrinsics(args.intrinsics, names)
    m = load_map(args.map, args.fuse, device=args.device)
    m.people_filter = people_filter(args)
    records, lines, results = [], [], []
    for photo, name in zip(args.photos, names, strict=True):
        res = m.localize(
            photo, intrinsics=intrinsics.get(name), name=name, camera_mode=args.camera, normalize=args.normalize
        )
        records.append(res.to_json())
        results.append(res)
        if res.success and res.pose is not None:
            lines.append(format_pose_line(res.name, res.pose))
            sigma = f" ± {res.position_uncertainty:.3g}" if res.position_uncertainty is not None else ""
            dropped = f", {res.num_dropped_people} keypoints on people dropped" if m.people_filter is not None else ""
            if res.fused:
                dropped += " (" + ", ".join(f"{k} {v}" for k, v in res.fused.items()) + ")"
            print(
                f"{res.name}: localized, {res.num_inliers} inliers{dropped}, centre {[round(c, 3) for c in res.center or []]}"
                f"{sigma}, {res.camera_source} focal {res.focal_length or 0:.1f} px, "
                f"confidence {res.confidence if res.confidence is not None else 'n/a'}"
            )
        else:
            print(f"{res.name}: NOT localized ({res.reason})")
            log.warning("%s: not localized: %s", res.name, res.reason)
    jsonl = "".join(r + "\n" for r in records)
    if args.format == "txt":
        atomic_write_text(args.output, "".join(line + "\n" for line in lines))
        atomic_write_text(args.output.with_name(args.output.name + ".jsonl"), jsonl)
    elif args.format == "kapture":
        _write_kapture(args.output, results)
        atomic_write_text(args.output.with_name(args.output.name + ".jsonl"), jsonl)
    else:
        atomic_write_text(args.output, jsonl)
    ok = sum(1 for r in records if json.loads(r)["success"])
    print(f"{ok}/{len(records)} photos localized; results: {args.output}")
    return 0
