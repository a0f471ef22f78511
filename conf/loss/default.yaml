# One multi-task loss; a task with weight 0 is switched off (the paper's multi-task ablation).
weights:
  det_cls: 0.8     # lambda_1
  det_reg: 0.1     # lambda_2
  map_cls: 0.8     # lambda_3
  map_reg: 0.4     # lambda_4
  mot_reg: 0.2     # lambda_5
  mode_cls: 0.5
  map_dir: 0.0     # MapTR's direction loss (MapTR: 0.005); 0 = off
  map_seg: 0.0     # BEV segmentation of the GT map (MapTRv2's auxiliary); needs model.map_head.bev_segmentation=true
  det_heatmap: 1.0 # BEV centre heatmap; used only with model/det_head/queries=heatmap
  det_vel_map: 0.2 # dense BEV velocity at GT centres; used only with a velocity map (model/det_head/velocity=dense_map, cost_volume or track)
  det_vel_shift: 1.0 # cross-entropy of the velocity shift logits at GT centres; used only with a cost-volume velocity (model/det_head/velocity=cost_volume, or a track over one)
  bev_depth: 0.0   # depth of the lifted image cells against the LIDAR_TOP points (BEVDepth); needs model.bev_encoder.depth_supervision=true (lss) and data.lidar_depth=true
focal_alpha: 0.25
focal_gamma: 2.0
# how the det and map terms reduce over their decoder layers: mean (each term averaged over the layers) |
# sum (added, each layer at weight 1: BEVFormer's, MapTR's and VAD's, whose heads' `loss` (maptr_head.py,
# VAD_head.py) return one entry per layer that mmdet's _parse_losses adds; pipkit.losses.det_map._reduce_layers).
# Motion is the last layer's either way, so sum weighs det / map L times as much against it.
# loss.det.layer_reduction / loss.map.layer_reduction, where set, override it for that task
layer_reduction: mean
det:                 # options of the detection loss (pipkit.losses.det_map.DetLoss)
  velocity_map_target: centre  # where det_vel_map trains the dense velocity map: centre (CenterPoint) | gaussian (each box's heatmap window)
  velocity_map_loss: l1        # det_vel_map: l1 (CenterPoint; the median) | mse (half the squared error; the mean)
  velocity_shift_window: 0     # det_vel_shift: w > 0 also scores the cells within w of each GT centre against its shift target
  heading_symmetric: false     # true: (sin, cos) scored against the nearer of yaw and yaw + pi (the box axis without its front)
  gt_in_bev_range: true        # drop GT boxes centred outside the det head's BEV range before matching (BEVFormer's ObjectRangeFilter)
  cls_target: onehot           # det_cls: onehot (focal loss, target 1) | varifocal (target = the box's quality, VarifocalNet's loss)
  quality_thresholds_m: [0.5, 1.0, 2.0, 4.0]  # varifocal: the quality is the share of these centre distances (m) the box is within (nuScenes' thresholds)
  varifocal_alpha: 0.75        # varifocal: the weight of the negatives (VarifocalNet: 0.75)
  varifocal_gamma: 2.0         # varifocal: their focusing exponent
  aux_weight: 1.0              # the one-to-many auxiliary queries' terms (model.det_head.num_aux_queries > 0) are added into det_cls / det_reg times this
motion:              # options of the winner-take-all motion loss (pipkit.losses.motion)
  assignment: fde    # the winning mode: fde (PIP: smallest final displacement of the current modes) | anchor (nearest of anchors_m, fixed by the GT)
  anchors_m: null    # anchor: K x [x, y] endpoint anchors (m from the centre, at 6 s); `pipkit anchors` clusters them
  anchor_frame: ego  # the anchors' axes: ego | agent (x along the agent's motion; needs model.traj_decoder.agent_frame=true)
