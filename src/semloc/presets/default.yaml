# semloc default pipeline: offline ALIKED-n16 + LightGlue, triangulation from known reference poses,
# VLAD retrieval (top 50), pycolmap LO-RANSAC (12 px), progressive localization (retrieved images
# matched in rank order until a pose has >= 200 inliers at an inlier ratio >= 0.5; the full top-n
# otherwise; docs/benchmarks.md). Every key: `semloc run --help`. The `exhaustive` overlay matches
# every retrieved image instead.
features:
  preset: aliked-n16   # semloc extract --list
matching:
  preset: lightglue-aliked   # semloc match --list
reference_pairs:
  method: poses
  num_pairs: 20
  max_angle: 30.0
mapping:
  method: triangulation
  verification: epipolar
  epipolar_max_error: 4.0
query_pairs:
  method: retrieval
retrieval:
  method: vlad
  num_loc: 50
localization:
  ransac_max_error: 12.0
  progressive: true
seed: 0
