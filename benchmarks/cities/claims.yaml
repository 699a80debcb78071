# The thesis's claims across five cities (issue 25): `small` (seed 0) and the four cities of this folder,
# every semantic study on each, then the paired per-query tests pooled over the cities.
#   semloc experiment cities benchmarks/cities/claims.yaml --output experiments/claims --report
# Resumable: a second invocation reads every finished run and sweep point back (the cities' stage caches
# live in experiments/claims/cities/<city>/work). Cities are rendered into data/cities/<city> when missing.
# Pipeline: the synth-small preset (ALIKED-n16, 1024 keypoints at 640 px) with mutual nearest-neighbour
# matching instead of LightGlue: the masking combinations re-extract and re-map every image and the sweep
# re-matches every query pair per point, which LightGlue makes ~10x slower on a CPU (docs/semantics.md).
name: claims
preset: synth-small
base:
  matching: {model: nn, features: "", mutual: true}
cities:
  - {name: small, dataset: data/cities/small, synth_preset: small, seed: 0}
  - {name: sparse, dataset: data/cities/sparse, synth_preset: small, synth: sparse.yaml}
  - {name: overcast, dataset: data/cities/overcast, synth_preset: small, synth: overcast.yaml}
  - {name: busy, dataset: data/cities/busy, synth_preset: small, synth: busy.yaml}
  - {name: crowded, dataset: data/cities/crowded, synth_preset: small, synth: crowded.yaml}
studies: [filtering, masking, sweep, noise]
filtering:
  variants: [none, query-drop, reference-drop, both-drop, query-weight]
  runs: 2
masking:
  groups: hvsn          # the thesis's 15 combinations + the unmasked baseline
  runs: 2
sweep:
  static_levels: [1.0, 0.95, 0.9, 0.85, 0.8, 0.75, 0.7, 0.65, 0.6, 0.55, 0.5, 0.45, 0.4, 0.35, 0.3, 0.25, 0.2, 0.15, 0.1, 0.05]
  dynamic_levels: [1.0, 0.0]
  runs: 3
  seed: 0
noise:
  variants: [query-drop]
  runs: 2
  levels:
    - {name: mild, noise_dilate: 2, noise_drop_prob: 0.1, noise_confuse_prob: 0.05}
    - {name: strong, noise_dilate: -3, noise_drop_prob: 0.3, noise_confuse_prob: 0.2}
claims:
  alpha: 0.05
  margin: 2.0
  sweep_levels: [1.0, 0.3, 0.2, 0.1]
  bootstrap: {n_resamples: 2000, level: 0.95, seed: 0}
