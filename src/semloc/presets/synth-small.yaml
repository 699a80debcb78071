# The small synthetic benchmark (640x480 images, 160 references, 96 queries): `semloc demo`.
# Fewer pairs than the Aachen settings keep it to minutes on a laptop CPU; 3 deg of
# triangulation angle filters the poorly conditioned points of the forward-moving car sequences.
features:
  preset: aliked-n16-640   # semloc extract --list
matching:
  preset: lightglue-aliked   # semloc match --list
reference_pairs:
  method: poses
  num_pairs: 8
  max_angle: 40.0
mapping:
  method: triangulation
  verification: epipolar
  epipolar_max_error: 3.0
  min_tri_angle: 3.0
query_pairs:
  method: retrieval
retrieval:
  method: vlad
  num_loc: 10
  num_clusters: 32
localization:
  ransac_max_error: 8.0
  progressive: false   # benchmark preset: every retrieved image matched (comparable with hloc and the thesis)
  uncertainty_rule: false   # benchmark preset: poses judged by the benchmark's thresholds (records keep the uncertainty)
seed: 0
