# City "busy": `small` size, other blocks (2×3 of 40×30 m: shorter streets, more crossings), twice
# small's dynamic objects: the middle of the range (4Seasons' lower half, ~10 %).
# semloc synth --preset small --config benchmarks/cities/busy.yaml --output data/cities/busy
name: city-busy
seed: 12
world: {blocks_x: 2, blocks_y: 3, block_size: [40.0, 30.0]}
dynamic: {density: 2.0}
