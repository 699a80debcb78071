# The query-side half of `fast` (issue 13), an overlay like `exhaustive`: reference pairs matched with
# the full LightGlue as in `exhaustive` (the same map), queries localized progressively: LightGlue on
# the retrieved images in rank order, PnP as soon as there are enough 2D-3D correspondences, stop at
# >= 200 inliers with an inlier ratio >= 0.5 (the full top-n otherwise): the rule of the `default`
# preset. It is the loosest rule that lost no query at any evaluation threshold on either synth-small
# city (seeds 0 and 1) when replayed by benchmarks/replay.py; the 64 / 0.4 of `fast` stops on wrong
# poses there. Measured in
# docs/benchmarks.md (benchmarks/speed.py).
matching:
  model: lightglue
  features: aliked
  precision: auto
  options: {}
localization:
  progressive: true
  progressive_min_correspondences: 24
  early_stop_inliers: 200
  early_stop_inlier_ratio: 0.5
