# Aachen Day-Night with the thesis' SuperPoint + SuperGlue (hloc "superpoint_aachen"): 4096
# keypoints, NMS 3, grayscale, resize 1024, SuperGlue outdoor with 50 Sinkhorn iterations
# (the filtering study: --set features.max_keypoints=1024 --set matching.sinkhorn_iterations=5).
# No weights ship with semloc: give local checkpoints with
#   --set features.weights=/path/superpoint.pth --set matching.weights=/path/superglue_outdoor.pth
features:
  preset: superpoint   # semloc extract --list
matching:
  preset: superglue   # semloc match --list
reference_pairs:
  method: poses
  num_pairs: 20
  max_angle: 30.0
query_pairs:
  method: retrieval
retrieval:
  num_loc: 50
localization:
  ransac_max_error: 12.0
  progressive: false   # benchmark preset: every retrieved image matched (comparable with hloc and the thesis)
  uncertainty_rule: false   # benchmark preset: poses judged by the benchmark's thresholds (records keep the uncertainty)
evaluation:
  thresholds: [[0.25, 2.0], [0.5, 5.0], [5.0, 10.0]]
submission_names: basename
seed: 0
