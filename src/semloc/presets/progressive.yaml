# The query-side half of `fast` (issue 13), an overlay like `exhaustive`: reference pairs matched with
# the full LightGlue as in `exhaustive` (the same map), queries localized progressively: LightGlue on
# the retrieved images in rank order, PnP as soon as there are enough 2D-3D correspondences, stop at
# >= 64 inliers with an inlier ratio >= 0.4 (the full top-n otherwise).
# Measured against `exhaustive` and `fast` in docs/benchmarks.md (benchmarks/speed.py).
matching:
  model: lightglue
  features: aliked
  precision: auto
  options: {}
localization:
  progressive: true
  progressive_min_correspondences: 24
  early_stop_inliers: 64
  early_stop_inlier_ratio: 0.4
