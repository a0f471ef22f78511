# @package _global_
# The CPU default that `make demo` runs: the synthetic world, small images, a small BEV and
# small heads, sized to train in under 10 minutes on 2 CPU cores and visibly learn.
defaults:
  - override /data: synthetic
  - override /trainer: cpu
  # velocity from comparing the current BEV with the aligned previous one, and trajectories
  # that start from it: the variant that first moved the predicted speed off 0 here (docs/experiments.md)
  - override /model/bev_encoder: bevformer_fusion
  # ... read as the expected shift of the two BEVs' cost volume, trained by det_vel_shift: on the
  # AVX2 machine fast agents 0.07 -> 3.2 m/s, cosine 0.72 -> 0.93 (docs/experiments.md); detr_tracked then gives
  # the last layer's boxes the velocity of their track in the previous frame's detections: fast agents
  # 3.6 -> 4.1-4.5 m/s for 6.7 (runs Y1, X2 and the 19:25 make demo in docs/experiments.md)
  - override /model/det_head: detr_tracked
  # its heatmap queries (model/det_head/queries/heatmap_class_agnostic.yaml). peak_mode class_agnostic,
  # one query per object: per-class peaks gave the 60 queries ~36 cells, and the look-alike queries on
  # one box split its class probability (median 0.18-0.19 best, 0.17-0.18 second). Class-agnostic peaks
  # put a box >= 0.3 on 22-29 % of the GT in the grid against 6-8 %, with the same precision there and
  # det mAP 0.026-0.030 against 0.031-0.033; but objects within ~4 m of a stronger one get no query, so
  # half the GT have no box within 2 m, against a quarter (600-step runs A, A1, E6, E6s1 in docs/experiments.md)
  # peak_score every_class, each class scored by both classifiers: the decoder's class probability times that class's heatmap
  # probability at the query's cell (geometric mean). After 600 steps the decoder calls 97 % of the trucks
  # and all buses cars, the heatmap 73 % and 92 % right; det mAP 0.026 -> 0.037 and 0.030 -> 0.046 on the
  # two class-agnostic checkpoints (E6, E6s1), a box >= 0.3 on 18 % of the GT in the grid against 22 %
  # (docs/experiments.md, "The decoder does not tell the classes apart")
  # upsample 2, the heatmap and the queries' start cells on the BEV upsampled twice (1 m cells): neighbours 2-3 m
  # apart no longer share one NMS window. det mAP 0.037 / 0.046 -> 0.058 / 0.060 (runs E6 / E6s1 against
  # U1 / U1s1), GT with a detection within 2 m 0.50 -> 0.58, near labels right 59 -> 74-78 %, boxes >= 0.3
  # elsewhere per sample 0.96 -> 0.4, but a box >= 0.3 on 13-16 % of the GT against 18 % (docs/experiments.md)
  - override /model/det_head/queries: heatmap_class_agnostic
  # (which, given the anchors below, also reads each mode's anchor relative to the constant-velocity
  # endpoint: fast agents' minFDE 15.1 -> 8.9 m median, all agents' best-scored mode 10.6 -> 7.2 m,
  # run S in docs/experiments.md)
  - override /model/traj_decoder: regression_cv
  # a narrow residual trunk: a demo step 1.16 -> 0.57 s, so ~1.4x the steps in the 9 minutes, and
  # val det mAP 0.109 -> 0.147, map 0.019 -> 0.028 (run M in docs/experiments.md)
  - override /model/backbone: resnet_lite

data:
  image_size: [96, 176]
  # two frames, not three: the third (2 s back, so that the previous BEV the track detects in has a
  # history of its own) moved fast agents' best-scored mode only 17.4-22.4 m -> 16.8-20.3 m on the AVX2
  # machine (runs Z1, Z2 in docs/experiments.md) and costs a fifth of a step; batch 1 and two frames
  # together more than double the steps in the budget (runs R0, R2 in docs/experiments.md)
  num_history_frames: 2
  # the previous frame 1 s back (2 key frames): a 6.7 m/s car moves 3.4 cells of 2 m between the two
  # BEVs instead of 1.7, so the cost volume reads its direction better (fast agents' best-scored mode
  # 25-29 m -> 22 m from the GT, run K in docs/experiments.md); the det head's velocity.frame_interval_s follows the stride
  history_stride: 2
  # one sample a step: twice the optimizer steps for 1.2x the cost per sample (0.82 s a step against
  # 1.36 s for two on the Zen 1 machine); 621 steps against 365, val det mAP 0.022 -> 0.032 (run R1).
  # Against batch 2 with two frames it is within the runs' noise: det / map mAP 0.035-0.074 /
  # 0.009-0.030 in four runs against 0.046 / 0.016 in one (runs R2-R6 in docs/experiments.md)
  batch_size: 1
  # one loader process, not two: on 2 cores the second one takes CPU from the step more than it
  # hides loading (80 steps on the Zen 1 machine: 64.0 s with 2 workers, 57.1 s with 1, 59.4 s with
  # none; `+trainer.profiler=simple trainer.max_steps=80`, docs/experiments.md, "Batch 1, two frames")
  num_workers: 1
  # the fit loop's validation reads val samples 0, 6, 12, ...: the 40 batches of limit_val_batches
  # then span all 6 val scenes (40 samples) instead of the first scene's first 40 key frames
  val_every_n: 6
  # half the training samples seen from an ego frame turned by up to 30 deg (the map vectorized again):
  # train has few roads off the ego's axes (5 % of its frames past 20 deg, val 18 %, bench/road_angles.py).
  # Fast agents' best-scored mode 18.5-19.7 -> 14.5-16.6 m from the GT in three runs, map mAP
  # 0.088-0.108 -> 0.063-0.073; the best of 6 and the slow agents' paths lose a little. share 1.0
  # gains on every motion column but leaves map mAP at 0.03 (runs R30h, R30, S10 in docs/experiments.md)
  # Over 14,741 steps share 0.8 against 0.5: turned roads' map mAP 0.098 -> 0.109, straight 0.344 -> 0.258,
  # minFDE 5.97 -> 5.35 m (docs/experiments.md, "More turned samples over a long run"); with
  # turned_sampling.weight=4 as well, turned 0.155 -> 0.132 and 0.145 -> 0.129 (seeds 42 and 1), straight
  # 0.308 -> 0.260 and 0.302 -> 0.241 ("The sampler with more turned samples")
  bev_rotation:
    max_deg: 30.0
    share: 0.5
  # turned_sampling stays off (weight 1): over 14,741 steps weight 4 took the turned roads' map mAP
  # 0.098 -> 0.155 and 0.115 -> 0.145 (seeds 42 and 1) at a cost to the straight ones (0.344 -> 0.308,
  # 0.322 -> 0.302); over the demo's 2,000 steps it moves the turned roads 0.005 -> 0.008 and costs the
  # straight ones 0.126 -> 0.093 (docs/experiments.md, "Turned frames drawn more often", "A second
  # seed for the sampler")

model:
  embed_dims: 64
  num_agent_queries: 60
  num_heads: 4
  backbone:
    # strides 8 and 16: the stride-8 map gives the BEV 4x the image cells to sample (the 6 cameras'
    # stride-16 maps hold 396); with map_reg 2.0 below, val det mAP 0.081 -> 0.090, map 0.013 -> 0.020 (docs/experiments.md)
    num_levels: 2
    max_stride: 16
  bev_encoder:
    bev_shape: [32, 32]
    bev_range_m: [-32.0, 32.0, -32.0, 32.0]
    num_layers: 1
    dropout: 0.0
    history_grad: false
  det_head:
    num_layers: 2
    dropout: 0.0
    heading_along_velocity_mps: 1.0  # a box moving against its (axis-only) heading turns by pi
  map_head:
    num_instances: 20
    num_points: 10
    num_layers: 2
    dropout: 0.0
    bev_segmentation: true  # the BEV segmentation that loss.weights.map_seg trains (below)

optim:
  lr: 1.0e-3
  warmup_steps: 50
  time_budget_s: 435      # the cosine follows wall time: ~7 min of training on 2 cores (max_time below, less 60 s)

loss:
  weights:
    det_vel_map: 1.0
    # the paper's 0.4 leaves the map's point L1 (normalized coordinates) flat at 0.20 from the
    # second third of the run; 2.0 (MapTR's points : classes = 5 : 2) brings it to 0.17-0.19 (docs/experiments.md)
    map_reg: 2.0
    # MapTRv2's auxiliary BEV segmentation of the GT map, a dense signal for every BEV cell: map mAP
    # on the whole val split 0.108 / 0.088 (seeds 42 / 1) against 0.027-0.040 in three runs without
    # it; 5.0 gave 0.059-0.078 in three runs, 1.0 gave 0.037 (runs S10, S5, S1 against D1, D2, B1 in
    # docs/experiments.md)
    map_seg: 10.0
    # the score picks among the anchors' manoeuvres: 1.0 against the default 0.5 gave fast agents'
    # best-scored mode 22.5 -> 19.6 m from the GT (runs S, T in docs/experiments.md; T also got 13 % more steps)
    mode_cls: 1.0
  det:
    heading_symmetric: true  # (sin, cos) learns the box axis: heading error 0.80 -> 0.48 rad (docs/experiments.md)
  motion:
    # the mode score's target is the anchor nearest the GT endpoint, not the nearest current mode:
    # with the fde winner the score fell to ln 6 in 3 of 5 fixed-step runs, with anchors in none of 4
    assignment: anchor
    # `python bench/endpoint_anchors.py --symmetry rot4` on the default synthetic world's train split
    # (k-means of its 1,630 endpoints and their quarter turns: stand, ahead 23 m, right, left, behind
    # 33 m, ahead 47.5 m; shares 0.46, 0.23, 0.07, 0.03, 0.07, 0.14). Without the turns there is no
    # anchor to the left (crossing traffic is rare in train) and val's left-movers get "stand". One per
    # mode, so an override of model.num_modes needs its own loss.motion.anchors_m
    anchors_m: [[-0.6, -0.1], [23.3, 0.7], [0.1, -33.3], [-0.5, 33.3], [-33.4, -0.2], [47.5, -0.1]]

trainer:
  precision: ${cpu_precision:}  # bf16-mixed where the CPU has native bf16 (AVX-512 / AMX), else 32-true
  max_epochs: 4           # not reached on 2 cores: max_time ends the run
  # 8 min 15 s of training, so that all of `make demo` (world, index, GT pictures, start-up, the last
  # validation and the pictures) stays under 10 minutes also in a slow hour and with a cold disk
  # (docs/experiments.md, "Measured speeds over time")
  max_time: "00:00:08:15"
  log_every_n_steps: 10
  limit_val_batches: 40   # 40 samples at batch 1

predict_after_fit: true

postprocess:
  # in eval mode a box moving >= 2 m/s points along its velocity: heading error (modulo pi, median)
  # 0.49 -> 0.17 rad for all agents, 0.88 -> 0.17 for the fast ones (docs/experiments.md, "Tracks for
  # the velocity, a heading from it, and smoother dividers")
  heading_from_velocity_mps: 2.0

callbacks:
  validation_pictures:
    # 38 of the 40 validated samples have a full history; every 10th of them: val samples 6, 66,
    # 132 and 192, in 4 of the 6 scenes
    stride: 10
