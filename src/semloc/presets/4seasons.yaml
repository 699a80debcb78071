# 4Seasons: 10 localization pairs per query (its reference frame and neighbours, as in the
# thesis), translation-only recall at 0.10 / 0.20 / 0.50 m.
features:
  preset: aliked-n16   # semloc extract --list
matching:
  preset: lightglue-aliked   # semloc match --list
reference_pairs:
  method: poses
  num_pairs: 20
  max_angle: 30.0
query_pairs:
  method: retrieval
retrieval:
  method: vlad
  num_loc: 10
localization:
  ransac_max_error: 12.0
  progressive: false   # benchmark preset: every retrieved image matched (comparable with hloc and the thesis)
  uncertainty_rule: false   # benchmark preset: poses judged by the benchmark's thresholds (records keep the uncertainty)
evaluation:
  thresholds: [[0.10, 0.0], [0.20, 0.0], [0.50, 0.0]]
seed: 0
