# The five-city study in miniature (tests, a first look): two `tiny` cities (seeds 0 and 1, rendered into
# data/cities/tiny0 and tiny1 when missing, < 1 min each), cheap SIFT features and NN matching, fewer
# variants, combinations, sweep points and runs. Same keys and outputs as claims.yaml.
#   semloc experiment cities benchmarks/cities/claims-tiny.yaml --output experiments/claims-tiny --report
name: claims-tiny
preset: synth-tiny
base:
  features: {model: sift, variant: "", max_keypoints: 384, resize_max: 320, grayscale: true, remove_borders: 0}
  matching: {model: nn, features: "", mutual: true, ratio_threshold: 0.8}
  reference_pairs: {method: poses, num_pairs: 4, max_angle: 45.0}
  mapping: {num_threads: 1}
cities:
  - {name: tiny0, dataset: data/cities/tiny0, synth_preset: tiny, seed: 0}
  - {name: tiny1, dataset: data/cities/tiny1, synth_preset: tiny, seed: 1}
studies: [filtering, masking, sweep, noise]
filtering:
  variants: [none, query-drop, reference-drop]
  runs: 1
masking:
  groups: hv
  runs: 1
sweep:
  static_levels: [1.0, 0.3, 0.1]
  dynamic_levels: [1.0, 0.0]
  runs: 3
noise:
  variants: [query-drop]
  runs: 1
  levels:
    - {name: mild, noise_dilate: 2, noise_drop_prob: 0.1}
    - {name: strong, noise_dilate: -3, noise_drop_prob: 0.3, noise_confuse_prob: 0.2}
claims:
  sweep_levels: [1.0, 0.3, 0.1]
  bootstrap: {n_resamples: 500}
  gallery: 4
