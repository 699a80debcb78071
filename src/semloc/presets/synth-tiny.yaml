# The tiny synthetic benchmark (320x240 images, 30 references, 20 queries): cheap enough for tests.
# At this size keypoint precision dominates: ALIKED runs on images upsampled to 640 px (twice
# the precision in original pixels), the epipolar check and RANSAC thresholds are scaled down
# for the small images, and points need 3 deg of triangulation angle (forward-moving cameras).
features:
  preset: aliked-n16-640   # semloc extract --list
  resize_force: true
matching:
  preset: lightglue-aliked   # semloc match --list
reference_pairs:
  method: poses
  num_pairs: 5
  max_angle: 45.0
mapping:
  method: triangulation
  verification: epipolar
  epipolar_max_error: 2.0
  min_tri_angle: 3.0
query_pairs:
  method: retrieval
retrieval:
  method: vlad
  num_loc: 5
  num_clusters: 16
localization:
  ransac_max_error: 6.0
  progressive: false   # benchmark preset: every retrieved image matched (comparable with hloc and the thesis)
  uncertainty_rule: false   # benchmark preset: poses judged by the benchmark's thresholds (records keep the uncertainty)
seed: 0
