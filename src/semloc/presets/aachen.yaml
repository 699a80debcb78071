# Aachen Day-Night (v1.0 / v1.1), thesis settings with the offline extractor: SuperPoint-style
# resizing to 1024 px, 4096 keypoints (the thesis' filtering study used 1024; try
# --set features.max_keypoints=1024 or 2048), top-50 retrieval, 20 reference pairs within 30 deg,
# Aachen recall thresholds (0.25 m, 2 deg) / (0.5 m, 5 deg) / (5 m, 10 deg).
# With SuperPoint + SuperGlue checkpoints use the aachen-superpoint preset.
features:
  preset: aliked-n16-1024   # semloc extract --list
matching:
  preset: lightglue-aliked   # semloc match --list
reference_pairs:
  method: poses
  num_pairs: 20
  max_angle: 30.0
mapping:
  method: triangulation
  verification: epipolar
query_pairs:
  method: retrieval
retrieval:
  method: vlad
  num_loc: 50
  num_clusters: 64
localization:
  ransac_max_error: 12.0
  progressive: false   # benchmark preset: every retrieved image matched (comparable with hloc and the thesis)
  uncertainty_rule: false   # benchmark preset: poses judged by the benchmark's thresholds (records keep the uncertainty)
  covisibility_clustering: false
evaluation:
  thresholds: [[0.25, 2.0], [0.5, 5.0], [5.0, 10.0]]
submission_names: basename
seed: 0
