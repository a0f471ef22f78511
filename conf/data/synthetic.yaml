# The embedded default: a procedural world in nuScenes v1.0 format, generated on first use
# into ${paths.cache_dir}/synth-<hash of the world's parameters> (see `pipkit synth`).
defaults:
  - _base
  - _self_

root: null              # null: the cache directory of the world described below
version: v1.0-trainval  # the version folder the world is written as
synthetic:              # pipkit.data.synth.SynthConfig: metres, seconds
  seed: 0               # the world's random seed (another seed, another world)
  num_train_scenes: 24  # train scenes drive the three Singapore maps,
  num_val_scenes: 6     # val scenes boston-seaport: a layout no train scene saw
  scene_duration_s: 20.0 # s per scene (key frames at 2 Hz)
  image_width: 352      # camera images; intrinsics are the real 1600x900 rig scaled
  image_height: 198     # (352 x 198: 1600 x 900 scaled by 0.22)
  grid_size: 5          # intersections per side of each map's street grid
  block_min_m: 55.0     # m: the shortest street-grid block
  block_max_m: 110.0    # m: the longest
  lanes_per_direction_min: 1 # lanes each way, drawn per street
  lanes_per_direction_max: 3  # (1 to 3 lanes each way)
  num_vehicles: 34      # per scene
  num_pedestrians: 22   # per scene
  num_cyclists: 6       # per scene
  num_parked: 8         # parked cars per scene
  num_road_works: 2     # barriers, cones and a construction vehicle
  annotation_range_m: 55.0 # m from the ego within which agents are annotated
  lidar_points_ground: 1200 # LIDAR_TOP ground points per sweep (for data.lidar_depth)
  jpeg_quality: 90      # of the written camera images
