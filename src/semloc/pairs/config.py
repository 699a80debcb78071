"""Configuration of pair generation."""

from __future__ import annotations

from dataclasses import dataclass

from semloc.config import field

PAIR_METHODS = ("poses", "frustum", "covisibility", "exhaustive")


@dataclass
class PairsConfig:
    """How reference (or oracle query) pairs are chosen."""

    method: str = field(
        "poses",
        help="poses (k nearest cameras) | frustum (k most overlapping view frustums) | covisibility (existing model) "
        "| exhaustive",
    )
    num_pairs: int = field(20, help="pairs per image (nearest cameras / most covisible images)")
    max_angle: float = field(30.0, help="poses: max angle between viewing directions (degrees); <= 0 = no limit")
    max_distance: float = field(0.0, help="poses: max camera-centre distance (metres); 0 = no limit")
    cross_route: int = field(
        0,
        help="poses: extra partners per image among the references facing more than max_angle away (another "
        "route or heading through the same place), most overlapping view frustum first (min_overlap, near, far); "
        "0 = none",
    )
    model: str = field("", help="covisibility: COLMAP model folder to read covisibility from")
    min_overlap: float = field(
        0.3, help="frustum, poses.cross_route: least shared share of the two view frustums (0..1)"
    )
    near: float = field(1.0, help="frustum, poses.cross_route: nearest scene depth sampled (metres)")
    far: float = field(40.0, help="frustum, poses.cross_route: farthest scene depth sampled (metres)")

    def __post_init__(self) -> None:
        if self.method not in PAIR_METHODS:
            raise ValueError(f"pairs method must be one of {'|'.join(PAIR_METHODS)}, got {self.method!r}")
        if not 0 <= self.min_overlap <= 1:
            raise ValueError(f"min_overlap must lie in [0, 1], got {self.min_overlap}")
        if not 0 < self.near < self.far:
            raise ValueError(f"frustum depths need 0 < near < far, got near={self.near}, far={self.far}")
        if self.num_pairs < 1:
            raise ValueError(f"num_pairs must be >= 1, got {self.num_pairs}")
        if self.cross_route < 0:
            raise ValueError(f"cross_route must be >= 0, got {self.cross_route}")
        if self.cross_route and self.method != "poses":
            raise ValueError(f"cross_route adds to the poses method's pairs; method is {self.method!r}")
        if self.cross_route and self.max_angle <= 0:
            raise ValueError("cross_route needs max_angle > 0 (it pairs the images facing more than max_angle away)")
