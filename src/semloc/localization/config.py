"""Configuration of the localization stage (2D–3D correspondences → absolute pose)."""

from __future__ import annotations

from dataclasses import dataclass

from semloc.config import field


@dataclass
class LocalizationConfig:
    """PnP-RANSAC on the 2D–3D correspondences of a query (pycolmap LO-RANSAC, or weighted sampling)."""

    ransac_max_error: float = field(12.0, help="RANSAC inlier threshold: max reprojection error (px)")
    ransac_min_inlier_ratio: float = field(0.01, help="RANSAC: lowest inlier ratio assumed (bounds the trials)")
    ransac_confidence: float = field(0.9999, help="RANSAC: confidence for adaptive termination")
    ransac_min_trials: int = field(100, help="RANSAC: minimum number of trials")
    ransac_max_trials: int = field(10000, help="RANSAC: maximum number of trials")
    min_inliers: int = field(12, help="a pose with fewer inliers is a failure (→ fallback pose)")
    refine_focal_length: bool = field(False, help="refine the query focal length with the pose")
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
    early_stop_inliers: int = field(64, help="progressive: stop when a pose has at least this many inliers ...")
    early_stop_inlier_ratio: float = field(
        0.4, help="progressive: ... and this share of the correspondences are inliers"
    )

    def __post_init__(self) -> None:
        if self.ransac_max_error <= 0:
            raise ValueError(f"localization.ransac_max_error must be > 0, got {self.ransac_max_error}")
        if not 0 < self.ransac_confidence < 1:
            raise ValueError(f"localization.ransac_confidence must lie in (0, 1), got {self.ransac_confidence}")
        if self.ransac_min_trials > self.ransac_max_trials:
            raise ValueError("localization.ransac_min_trials must be <= ransac_max_trials")
        if not 0 <= self.early_stop_inlier_ratio <= 1:
            raise ValueError(
                f"localization.early_stop_inlier_ratio must lie in [0, 1], got {self.early_stop_inlier_ratio}"
            )
        if self.progressive_min_correspondences < 4:
            raise ValueError("localization.progressive_min_correspondences must be >= 4 (a PnP sample)")
