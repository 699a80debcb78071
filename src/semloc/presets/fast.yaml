# The fast configuration of issue 13 (an overlay on a base preset, like `exhaustive`):
# - reference pairs: epipolar-guided matching from the known poses (mutual nearest neighbours within
#   a 3 px band of the epipolar line), instead of LightGlue on every pair;
# - query side: progressive localization: LightGlue on the retrieved images in rank order, PnP as soon
#   as there are enough 2D-3D correspondences, stop at >= 64 inliers with an inlier ratio >= 0.4
#   (the full top-n otherwise), one read of the query features for all its retrieved images;
# - precision auto: bf16 where the CPU has AMX-BF16 / AVX512-BF16 (or on CUDA), float32 elsewhere.
# Measured against `exhaustive` in docs/benchmarks.md (benchmarks/speed.py).
matching:
  model: guided
  features: aliked
  precision: auto
  options:
    inner: lightglue
    guided: nn
    band: 3.0
localization:
  progressive: true
  progressive_min_correspondences: 24
  early_stop_inliers: 64
  early_stop_inlier_ratio: 0.4
