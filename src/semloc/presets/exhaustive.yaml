# Today's matching behaviour, kept as a baseline for speed measurements (issue 13): every reference
# pair and every retrieved image is matched with the full LightGlue in float32, no early stopping.
# An overlay: it sets only the keys that define that behaviour, on top of a base preset
# (`semloc run --config exhaustive` layers it on `default`; benchmarks/speed.py on synth-tiny/small).
matching:
  model: lightglue
  features: aliked
  precision: float32
  options: {}
localization:
  progressive: false
  cascade: ""
