"""Reference models: triangulation from known poses, or structure-from-motion from scratch."""

from semloc.reconstruction.config import MappingConfig
from semloc.reconstruction.sfm import build_model, guess_camera, reconstruct
from semloc.reconstruction.triangulation import triangulate

__all__ = ["MappingConfig", "build_model", "guess_camera", "reconstruct", "triangulate"]
