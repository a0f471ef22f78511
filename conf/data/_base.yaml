# Shared by every data option: the loader and what a Sample holds (see DESIGN.md).
name: nuscenes                  # dataset registry entry
num_history_frames: 3           # T_h key frames incl. the current one, at 2 Hz
history_stride: 1               # key frames between history frames (1: adjacent, 0.5 s apart)
num_future_steps: 12            # T_f steps at 2 Hz = 6 s
map_range_m: [-30.0, 30.0, -15.0, 15.0]   # x_min, x_max, y_min, y_max in the ego frame (x forward)
map_num_points: 20              # N_P points per GT map element
image_size: [192, 352]          # H, W after resize
photometric_aug: false  # true: random brightness / contrast / saturation / hue per training image
bev_rotation:                   # train samples' ego frame turned about +z (pipkit.data.bev_rotation)
  max_deg: 0.0                  #   by a yaw uniform in [-max_deg, max_deg] (0: off)
  share: 1.0                    #   for this share of the samples (the others unturned)
  warp_images: false            #   true: the cameras stay on the car, the images warped (a turned ego; pipkit.data.ego_turn)
turned_sampling:                # train frames on turned roads drawn more often (pipkit.data.sampling)
  min_deg: 20.0                 #   a frame's GT dividers at least this far off the ego's axes (mean, deg)
  weight: 1.0                   #   is drawn weight times as often as the others (1: off, the usual shuffle)
lidar_depth: false              # true: samples also hold their LIDAR_TOP points' pixels and depths (gt_depth_uvd), for loss.weights.bev_depth
batch_size: 2           # samples per step (per GPU under DDP)
num_workers: 2          # loader processes (0: in the training process)
val_every_n: 1                  # the fit loop validates on every n-th val sample (eval and predict read all)
