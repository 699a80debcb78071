# City "crowded": `small` size, a narrower lens (dynamic objects fill more of each image), three times
# small's density with extra pedestrians and parked cars: the high end (4Seasons: up to 22.3 %).
# semloc synth --preset small --config benchmarks/cities/crowded.yaml --output data/cities/crowded
name: city-crowded
seed: 13
camera: {hfov: 60.0}
dynamic: {density: 3.0, pedestrians: 22.0, parked_cars: 14.0}
