# City "sparse": `small` size (3×2 blocks, 160 reference + 96 query images at 640×480, small's six
# conditions), another layout seed, a wider lens and fewer dynamic objects: the low end of the thesis's
# dynamic share (Aachen: 5.6–8.5 % of the keypoints on dynamic objects).
# semloc synth --preset small --config benchmarks/cities/sparse.yaml --output data/cities/sparse
name: city-sparse
seed: 11
camera: {hfov: 80.0}
dynamic: {density: 0.6}
