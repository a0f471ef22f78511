# @package _global_
# The CPU default that `make demo` runs: the synthetic world, small images, a small BEV and
# small heads, sized to train in under 10 minutes on 2 CPU cores and visibly learn.
defaults:
  - override /data: synthetic
  - override /trainer: cpu
  # BEVFormer plus a conv fusion of the aligned previous BEV: the current and previous BEV side by side
  - override /model/bev_encoder: bevformer_fusion
  # box velocity from the two BEVs' cost volume, then from each box's track in the previous frame
  - override /model/det_head: detr_tracked
  # the heatmap queries with one query per object (class-agnostic peaks), each class scored by both
  # classifiers, on the BEV upsampled twice (model/det_head/queries/heatmap_class_agnostic.yaml)
  - override /model/det_head/queries: heatmap_class_agnostic
  # modes as residuals from the constant-velocity path, each reading its endpoint anchor
  - override /model/traj_decoder: regression_cv
  # a narrow residual trunk sized for a CPU step
  - override /model/backbone: resnet_lite

data:
  image_size: [96, 176]
  num_history_frames: 2   # T_h: the current frame and one previous frame
  # the previous frame 1 s back (2 key frames of 0.5 s); the det head's velocity.frame_interval_s follows the stride
  history_stride: 2
  batch_size: 1           # one sample a step: more optimizer steps in the CPU budget
  num_workers: 1          # one loader process: on 2 cores a second one takes CPU from the step
  # the fit loop's validation reads val samples 0, 6, 12, ...: the 40 batches of limit_val_batches
  # then span all 6 val scenes (40 samples) instead of the first scene's first 40 key frames
  val_every_n: 6
  # half the training samples seen from an ego frame turned by up to 30 deg (the map vectorized
  # again for the turned pose): the synthetic train split has few roads off the ego's axes
  bev_rotation:
    max_deg: 30.0         # deg: the largest turn
    share: 0.5            # share of the training samples turned

model:
  embed_dims: 64
  num_agent_queries: 60
  num_heads: 4
  backbone:
    # strides 8 and 16: the stride-8 map gives the BEV 4x the image cells to sample
    num_levels: 2
    max_stride: 16
  bev_encoder:
    bev_shape: [32, 32]   # H_bev, W_bev cells: 2 m cells over the range below
    bev_range_m: [-32.0, 32.0, -32.0, 32.0]  # x_min, x_max, y_min, y_max (m, ego frame)
    num_layers: 1
    dropout: 0.0
    history_grad: false   # the history BEVs are computed without gradient
  det_head:
    num_layers: 2
    dropout: 0.0
    heading_along_velocity_mps: 1.0  # m/s: a box moving against its (axis-only) heading turns by pi
  map_head:
    num_instances: 20
    num_points: 10
    num_layers: 2
    dropout: 0.0
    bev_segmentation: true  # the BEV segmentation that loss.weights.map_seg trains (below)

optim:
  lr: 1.0e-3
  warmup_steps: 50
  time_budget_s: 435      # s: the cosine follows wall time, and ends 60 s before max_time below

loss:
  weights:
    det_vel_map: 1.0
    map_reg: 2.0          # the map points against the classes as in MapTR (points : classes = 5 : 2)
    map_seg: 10.0         # MapTRv2's auxiliary BEV segmentation of the GT map: a signal for every BEV cell
    mode_cls: 1.0         # the mode score, which picks among the anchors' manoeuvres
  det:
    heading_symmetric: true  # (sin, cos) learns the box axis; the velocity gives the front
  motion:
    # the mode score's target is the anchor nearest the GT endpoint, which does not move with the modes
    assignment: anchor
    # m, ego axes, one per mode (stand, ahead, right, left, behind, far ahead): k-means of the default
    # synthetic world's train endpoints with their quarter turns (`pipkit anchors
    # symmetry=rot4`); an override of model.num_modes needs its own loss.motion.anchors_m
    anchors_m: [[-0.6, -0.1], [23.3, 0.7], [0.1, -33.3], [-0.5, 33.3], [-33.4, -0.2], [47.5, -0.1]]

trainer:
  precision: ${cpu_precision:}  # bf16-mixed where the CPU has native bf16 (AVX-512 / AMX), else 32-true
  max_epochs: 4           # not reached on 2 cores: max_time ends the run
  # 8 min 15 s of training, so that all of `make demo` (world, index, GT pictures, start-up, the last
  # validation and the pictures) stays under 10 minutes
  max_time: "00:00:08:15"
  log_every_n_steps: 10
  limit_val_batches: 40   # 40 samples at batch 1

predict_after_fit: true

postprocess:
  heading_from_velocity_mps: 2.0   # m/s: a box moving this fast points along its velocity

callbacks:
  validation_pictures:
    stride: 10            # every 10th validated sample with a full history is pictured
