# City "overcast": `small` size with conditions `small` does not have (overcast, day_exposure: strong
# exposure and gamma changes) beside dusk, night, winter and fog; 1.3 × small's density, 75° lens.
# Same image counts as small: 100 + 60 reference frames (day), 96 queries in six conditions.
# semloc synth --preset small --config benchmarks/cities/overcast.yaml --output data/cities/overcast
name: city-overcast
seed: 14
camera: {hfov: 75.0}
dynamic: {density: 1.3}
sequences:
  - {name: ref_car, role: reference, path: car, condition: day, frames: 100}
  - {name: ref_walk, role: reference, path: walk, condition: day, frames: 60, height: [1.35, 1.85], yaw_jitter: 40.0, pitch_jitter: 6.0, roll_jitter: 3.0}
  - {name: q_overcast_car, role: query, path: car, condition: overcast, frames: 10, lateral_offset: 1.6, yaw_jitter: 3.0, along_jitter: 1.5, start: 0.0}
  - {name: q_overcast_walk, role: query, path: walk, condition: overcast, frames: 8, height: [1.35, 1.85], yaw_jitter: 40.0, pitch_jitter: 6.0, roll_jitter: 3.0, along_jitter: 2.0, start: 0.0}
  - {name: q_day_exposure_car, role: query, path: car, condition: day_exposure, frames: 8, lateral_offset: -0.6, yaw_jitter: 3.0, along_jitter: 1.5, start: 0.01}
  - {name: q_day_exposure_walk, role: query, path: walk, condition: day_exposure, frames: 6, height: [1.35, 1.85], yaw_jitter: 40.0, pitch_jitter: 6.0, roll_jitter: 3.0, along_jitter: 2.0, start: 0.02}
  - {name: q_dusk_car, role: query, path: car, condition: dusk, frames: 10, lateral_offset: 1.6, yaw_jitter: 3.0, along_jitter: 1.5, start: 0.02}
  - {name: q_dusk_walk, role: query, path: walk, condition: dusk, frames: 8, height: [1.35, 1.85], yaw_jitter: 40.0, pitch_jitter: 6.0, roll_jitter: 3.0, along_jitter: 2.0, start: 0.04}
  - {name: q_night_car, role: query, path: car, condition: night, frames: 8, lateral_offset: -0.6, yaw_jitter: 3.0, along_jitter: 1.5, start: 0.03}
  - {name: q_night_walk, role: query, path: walk, condition: night, frames: 6, height: [1.35, 1.85], yaw_jitter: 40.0, pitch_jitter: 6.0, roll_jitter: 3.0, along_jitter: 2.0, start: 0.06}
  - {name: q_winter_car, role: query, path: car, condition: winter, frames: 10, lateral_offset: 1.6, yaw_jitter: 3.0, along_jitter: 1.5, start: 0.04}
  - {name: q_winter_walk, role: query, path: walk, condition: winter, frames: 8, height: [1.35, 1.85], yaw_jitter: 40.0, pitch_jitter: 6.0, roll_jitter: 3.0, along_jitter: 2.0, start: 0.08}
  - {name: q_fog_car, role: query, path: car, condition: fog, frames: 8, lateral_offset: -0.6, yaw_jitter: 3.0, along_jitter: 1.5, start: 0.05}
  - {name: q_fog_walk, role: query, path: walk, condition: fog, frames: 6, height: [1.35, 1.85], yaw_jitter: 40.0, pitch_jitter: 6.0, roll_jitter: 3.0, along_jitter: 2.0, start: 0.1}
