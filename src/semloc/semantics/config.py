"""Configuration of the semantic stage (segmentation provider, image masking, keypoint filtering)."""

from __future__ import annotations

from dataclasses import dataclass

from semloc.config import field


@dataclass
class SegmentationConfig:
    provider: str = field("none", help="label-map source: none | labels | noisy | segformer | onnx | people")
    labels_dir: str = field("", help="labels/noisy: folder of Cityscapes labelIds PNGs (default: the dataset's)")
    checkpoint: str = field("", help="segformer: local checkpoint dir; onnx: model file")
    class_mapping: str = field("", help="onnx: YAML/JSON file mapping model output index -> Cityscapes labelId")
    noise_seed: int = field(0, help="noisy: random seed")
    noise_dilate: int = field(0, help="noisy: grow (>0) or shrink (<0) every object mask by this many px")
    noise_drop_prob: float = field(0.0, help="noisy: probability of dropping a whole instance (component)")
    noise_confuse_prob: float = field(0.0, help="noisy: probability of relabelling a component to another class")
    instances_dir: str = field(
        "",
        help="noisy: folder of instance-id PNGs named like the labels (default: <labels_dir>/../instances if it exists)",
    )
    noise_classes: list[str] = field(
        [], help="noisy: classes the noise acts on (default: the classes with instances: person..bicycle)"
    )
    resize_max: int = field(1024, help="segformer/onnx: longest image side fed to the model (0 = full size)")
    mean: list[float] = field([0.485, 0.456, 0.406], help="segformer/onnx: RGB normalisation mean")
    std: list[float] = field([0.229, 0.224, 0.225], help="segformer/onnx: RGB normalisation std")
    device: str = field("cpu", help="segformer: torch device")
    people_detector: str = field("ssdlite", help="people: person detector, ssdlite (SSDLite-MobileNetV2) | hog")
    people_threshold: float = field(
        -1.0, help="people: minimum detection score (-1 = the detector's default: ssdlite 0.5, hog 1.0)"
    )
    people_shrink: float = field(0.0, help="people: shrink every person box by this fraction of its size (0..1)")

    def __post_init__(self) -> None:
        if self.provider not in ("none", "labels", "noisy", "segformer", "onnx", "people"):
            raise ValueError(
                f"semantics.segmentation.provider must be none|labels|noisy|segformer|onnx|people, got {self.provider!r}"
            )
        if self.people_detector not in ("ssdlite", "hog"):
            raise ValueError(
                f"semantics.segmentation.people_detector must be ssdlite|hog, got {self.people_detector!r}"
            )
        if not 0.0 <= self.people_shrink < 1.0:
            raise ValueError(f"semantics.segmentation.people_shrink must lie in [0, 1), got {self.people_shrink}")
        if not 0.0 <= self.noise_drop_prob <= 1.0 or not 0.0 <= self.noise_confuse_prob <= 1.0:
            raise ValueError("semantics.segmentation.noise_*_prob must lie in [0, 1]")
        if len(self.mean) != 3 or len(self.std) != 3:
            raise ValueError("semantics.segmentation.mean and std need 3 values (RGB)")


@dataclass
class FilterConfig:
    groups: list[str] = field(["human", "vehicle"], help="groups whose keypoints are dynamic")
    side: str = field("none", help="which keypoints to filter: none | query | reference | both")
    mode: str = field("drop", help="drop dynamic keypoints, or weight them down in RANSAC")
    margin: int = field(0, help="dilate the dynamic masks by this many pixels before labelling")
    weight: float = field(0.1, help="weight mode: sampling weight of a dynamic correspondence (static = 1)")

    def __post_init__(self) -> None:
        if self.margin < 0:
            raise ValueError(f"semantics.filter.margin must be >= 0, got {self.margin}")
        if not 0.0 <= self.weight <= 1.0:
            raise ValueError(f"semantics.filter.weight must lie in [0, 1], got {self.weight}")
        if self.side not in ("none", "query", "reference", "both"):
            raise ValueError(f"semantics.filter.side must be none|query|reference|both, got {self.side!r}")
        if self.mode not in ("drop", "weight"):
            raise ValueError(f"semantics.filter.mode must be drop|weight, got {self.mode!r}")


@dataclass
class SemanticsConfig:
    segmentation: SegmentationConfig = field(SegmentationConfig(), help="where label maps come from")
    mask_groups: list[str] = field([], help="groups blacked out in the images before feature extraction")
    mask_side: str = field("both", help="which images are masked: query | reference | both")
    filter: FilterConfig = field(FilterConfig(), help="dynamic-keypoint filtering")
    groups: dict[str, list[str]] = field({}, help="extra/overriding groups: name -> Cityscapes class names")

    def __post_init__(self) -> None:
        if self.mask_side not in ("query", "reference", "both"):
            raise ValueError(f"semantics.mask_side must be query|reference|both, got {self.mask_side!r}")
        from semloc.semantics.cityscapes import parse_groups, resolve_groups

        known = resolve_groups(self.groups)
        self.mask_groups = parse_groups(self.mask_groups, known)
        self.filter.groups = parse_groups(self.filter.groups, known)

    def all_groups(self) -> dict[str, tuple[str, ...]]:
        """Thesis groups merged with the user's ``groups``: name -> Cityscapes class names."""
        from semloc.semantics.cityscapes import resolve_groups

        return resolve_groups(self.groups)

    def needed_groups(self) -> list[str]:
        """Groups whose masks the configured masking and filtering read."""
        needed = list(self.mask_groups)
        if self.filter.side != "none":
            needed += [g for g in self.filter.groups if g not in needed]
        return needed

    @property
    def enabled(self) -> bool:
        return bool(self.mask_groups) or self.filter.side != "none"
