"""Configuration of the reference-model stage."""

from __future__ import annotations

from dataclasses import dataclass

from semloc.config import check_number, field

MAPPING_METHODS = ("triangulation", "sfm")
VERIFICATIONS = ("epipolar", "geometric", "both", "none")


@dataclass
class MappingConfig:
    """Triangulation from known poses, or structure-from-motion from scratch."""

    method: str = field(
        "triangulation", help="triangulation (known reference poses) | sfm (pycolmap incremental mapping)"
    )
    verification: str = field(
        "epipolar",
        help="triangulation: epipolar (against known poses) | geometric (pycolmap verify_matches) | both | none",
    )
    epipolar_max_error: float = field(4.0, help="epipolar: max symmetric point-to-epipolar-line distance (px)")
    min_matches: int = field(15, help="pairs with fewer verified matches are dropped")
    geometric_max_error: float = field(4.0, help="geometric: RANSAC max error (px)")
    min_tri_angle: float = field(1.5, help="min triangulation angle (degrees)")
    max_reproj_error: float = field(4.0, help="max reprojection error of a triangulated observation (px)")
    refine_intrinsics: bool = field(False, help="triangulation: refine camera intrinsics in bundle adjustment")
    num_threads: int = field(
        -1, help="pycolmap threads (-1 = the thread policy: --threads or the cores this process may use)"
    )
    seed: int = field(0, help="seed of pycolmap's RANSAC in triangulation / incremental mapping")

    def __post_init__(self) -> None:
        if self.method not in MAPPING_METHODS:
            raise ValueError(f"mapping.method must be one of {'|'.join(MAPPING_METHODS)}, got {self.method!r}")
        if self.verification not in VERIFICATIONS:
            raise ValueError(
                f"mapping.verification must be one of {'|'.join(VERIFICATIONS)}, got {self.verification!r}"
            )
        for name in ("epipolar_max_error", "geometric_max_error", "max_reproj_error"):
            check_number(getattr(self, name), name, minimum=0, exclusive_minimum=True)
        check_number(self.min_tri_angle, "min_tri_angle", minimum=0, maximum=180, exclusive_maximum=True)
        check_number(self.min_matches, "min_matches", minimum=0)
        check_number(self.num_threads, "num_threads", minimum=1, allowed=(-1,))
