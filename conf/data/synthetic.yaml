# The embedded default: a procedural world in nuScenes v1.0 format, generated on first use
# into ${paths.cache_dir}/synth-<hash of the world's parameters> (see `pipkit synth`).
defaults:
  - _base
  - _self_

root: null              # null: the cache directory of the world described below
version: v1.0-trainval
synthetic:              # pipkit.data.synth.SynthConfig: metres, seconds
  seed: 0
  num_train_scenes: 24  # train scenes drive the three Singapore maps,
  num_val_scenes: 6     # val scenes boston-seaport: a layout no train scene saw
  scene_duration_s: 20.0
  image_width: 352      # camera images; intrinsics are the real 1600x900 rig scaled
  image_height: 198
  grid_size: 5          # intersections per side of each map's street grid
  block_min_m: 55.0
  block_max_m: 110.0
  lanes_per_direction_min: 1
  lanes_per_direction_max: 3
  num_vehicles: 34      # per scene
  num_pedestrians: 22
  num_cyclists: 6
  num_parked: 8
  num_road_works: 2     # barriers, cones and a construction vehicle
  annotation_range_m: 55.0
  lidar_points_ground: 1200
  jpeg_quality: 90
