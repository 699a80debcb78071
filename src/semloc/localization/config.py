"""Configuration of the localization stage (2D–3D correspondences → absolute pose)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from semloc.config import FieldValueError, check_number, field

#: ``camera_mode`` values: what is estimated of a query camera that was not given
CAMERA_MODES = ("fixed", "refine", "estimate")


#: the fields of ``localization.cascade``: left out of cache keys while it is off, so the keys of
#: folders made before it existed stay valid (:func:`key_fields`)
CASCADE_FIELDS = ("cascade", "cascade_options", "cascade_min_inliers")
#: fields added after folders were cached, with their defaults: left out of cache keys while they hold
#: them (a folder made before they existed computed exactly that)
LATER_DEFAULTS: dict[str, Any] = {"rerank": False, "rerank_keep": 0, "cascade_accept": True}


def key_fields(loc: dict[str, Any]) -> dict[str, Any]:
    """A localization config dict as it enters cache keys: without :data:`CASCADE_FIELDS` when the cascade is
    off, and without the :data:`LATER_DEFAULTS` fields that hold their defaults."""
    drop = {k for k, v in LATER_DEFAULTS.items() if loc.get(k, v) == v}
    if not loc.get("cascade"):  # the later fields act through the cascade's matcher too
        drop.update(CASCADE_FIELDS, LATER_DEFAULTS)
    return {k: v for k, v in loc.items() if k not in drop}


@dataclass
class LocalizationConfig:
    """PnP-RANSAC on the 2D–3D correspondences of a query (pycolmap LO-RANSAC, or weighted sampling)."""

    ransac_max_error: float = field(12.0, help="RANSAC inlier threshold: max reprojection error (px)")
    ransac_min_inlier_ratio: float = field(0.01, help="RANSAC: lowest inlier ratio assumed (bounds the trials)")
    ransac_confidence: float = field(0.9999, help="RANSAC: confidence for adaptive termination")
    ransac_min_trials: int = field(100, help="RANSAC: minimum number of trials")
    ransac_max_trials: int = field(10000, help="RANSAC: maximum number of trials")
    min_inliers: int = field(12, help="a pose with fewer inliers is a failure (→ fallback pose)")
    refine_focal_length: bool = field(
        False, help="refine the focal length of every query with the pose, given intrinsics too (see camera_mode)"
    )
    camera_mode: str = field(
        "estimate",
        help="queries without given intrinsics: fixed (use the EXIF or default-field-of-view camera as is) | "
        "refine (refine the focal length and one radial term with the pose) | estimate (as refine, and without "
        "an EXIF focal length RANSAC estimates it, from the default field of view); given intrinsics stay fixed",
    )
    radial_min_inliers: int = field(
        100, help="camera_mode refine|estimate: refine one radial term only with at least this many inliers"
    )
    focal_range: list[float] = field(
        [0.3, 4.0],
        help="a pose whose focal length was estimated is a failure unless focal / longest image side lies in this range",
    )
    uncertainty_rule: bool = field(
        True,
        help="a pose failing focal_range or the uncertainty limits below is a failure (fallback); off in the "
        "benchmark presets, whose poses are judged by the benchmark's thresholds as hloc's are (records keep the fields)",
    )
    max_rotation_uncertainty_deg: float = field(
        1.0, help="a pose whose rotation uncertainty (1 sigma, worst axis, degrees) is larger is a failure"
    )
    max_position_uncertainty_ratio: float = field(
        0.05,
        help="a pose whose position uncertainty (1 sigma, worst axis) exceeds this share of the median depth "
        "of its inliers is a failure (scale-free: map units differ from map to map)",
    )
    covisibility_clustering: bool = field(
        False, help="split retrieved images into covisible clusters, keep the cluster with most inliers"
    )
    weighted: bool = field(
        False, help="use per-keypoint 'weights' of the query features file: weighted-sampling RANSAC"
    )
    num_threads: int = field(1, help="RANSAC threads (1 keeps seeded runs bit-identical)")
    progressive: bool = field(
        False,
        help="match retrieved images in rank order during localization; stop once a pose passes the "
        "early-stop rule (the full top-n is the fallback)",
    )
    progressive_min_correspondences: int = field(
        24, help="progressive: run PnP once this many 2D-3D correspondences exist"
    )
    early_stop_inliers: int = field(200, help="progressive: stop when a pose has at least this many inliers ...")
    early_stop_inlier_ratio: float = field(
        0.5, help="progressive: ... and this share of the correspondences are inliers"
    )
    cascade: str = field(
        "",
        help="progressive: a cheap matcher (nn | sinkhorn; '' = off) first, on the same descriptors; its pose is "
        "accepted only if it passes the early-stop rule, otherwise the configured matcher runs as without it",
    )
    cascade_options: dict[str, Any] = field(
        {},
        help="cascade: matching keys of the cheap matcher, e.g. {ratio_threshold: 0.9} (device: matching's unless set)",
    )
    cascade_min_inliers: int = field(
        0, help="cascade: the cheap matcher's pose also needs this many inliers (0 = the early-stop rule alone)"
    )
    cascade_accept: bool = field(
        True,
        help="cascade: accept the cheap matcher's pose when it passes the rule; false = the cheap matcher only "
        "re-ranks (with rerank) and the configured matcher always gives the pose",
    )
    rerank: bool = field(
        False,
        help="cascade: before matching, order the retrieved images by the PnP inliers of the cheap matcher's "
        "matches to each image alone (ties keep the retrieval rank); the fallback is then the best-ranked image",
    )
    rerank_keep: int = field(0, help="rerank: match only the first this many re-ranked images (0 = all retrieved)")

    def __post_init__(self) -> None:
        check_number(self.ransac_max_error, "ransac_max_error", minimum=0, exclusive_minimum=True)
        check_number(
            self.ransac_confidence,
            "ransac_confidence",
            minimum=0,
            maximum=1,
            exclusive_minimum=True,
            exclusive_maximum=True,
        )
        check_number(
            self.ransac_min_inlier_ratio, "ransac_min_inlier_ratio", minimum=0, maximum=1, exclusive_minimum=True
        )
        check_number(self.ransac_min_trials, "ransac_min_trials", minimum=1)
        check_number(self.ransac_max_trials, "ransac_max_trials", minimum=1)
        check_number(self.min_inliers, "min_inliers", minimum=0)
        check_number(self.num_threads, "num_threads", minimum=1, allowed=(-1,))
        if self.ransac_min_trials > self.ransac_max_trials:
            raise FieldValueError("ransac_min_trials", f"must be <= ransac_max_trials ({self.ransac_max_trials})")
        if not 0 <= self.early_stop_inlier_ratio <= 1:
            raise FieldValueError("early_stop_inlier_ratio", f"must lie in [0, 1], got {self.early_stop_inlier_ratio}")
        if self.camera_mode not in CAMERA_MODES:
            raise FieldValueError("camera_mode", f"must be one of {', '.join(CAMERA_MODES)}, got {self.camera_mode!r}")
        check_number(self.radial_min_inliers, "radial_min_inliers", minimum=0)
        if len(self.focal_range) != 2 or not 0 < self.focal_range[0] < self.focal_range[1]:
            raise FieldValueError("focal_range", f"must be [low, high] with 0 < low < high, got {self.focal_range}")
        check_number(
            self.max_rotation_uncertainty_deg, "max_rotation_uncertainty_deg", minimum=0, exclusive_minimum=True
        )
        check_number(
            self.max_position_uncertainty_ratio, "max_position_uncertainty_ratio", minimum=0, exclusive_minimum=True
        )
        check_number(self.cascade_min_inliers, "cascade_min_inliers", minimum=0)
        check_number(self.rerank_keep, "rerank_keep", minimum=0)
        if not self.cascade_accept and not self.rerank:
            raise FieldValueError("cascade_accept", "false needs rerank: true (the cheap matcher would do nothing)")
        if self.rerank and not self.cascade:
            raise FieldValueError(
                "rerank", "needs localization.cascade: the cheap matcher (nn | sinkhorn) that re-ranks"
            )
        if self.cascade and not self.progressive:
            raise FieldValueError("cascade", f"{self.cascade!r} needs progressive: true (it matches on demand)")
        if self.progressive_min_correspondences < 4:
            raise FieldValueError("progressive_min_correspondences", "must be >= 4 (a PnP sample)")
