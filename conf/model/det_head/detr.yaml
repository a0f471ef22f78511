# DETR-style 3D detection head (BEVFormer's, 2D reference points refined per layer).
# bev_range_m is passed by the model assembler from the BEV encoder. Its two parts are groups of
# their own: queries (how the queries start) and velocity (where the boxes' velocity comes from),
# e.g. model/det_head/queries=heatmap model/det_head/velocity=cost_volume.
defaults:
  - queries: learned
  - velocity: none
  - _self_

name: detr
embed_dims: ${model.embed_dims}          # C
num_queries: ${model.num_agent_queries}  # N_A (paper: 300)
num_layers: 6           # decoder layers (each refines the reference points)
num_heads: ${model.num_heads} # attention heads
num_points: 4            # deformable sampling points per head
num_classes: 10         # the 10 nuScenes detection classes
dropout: 0.1            # dropout in the decoder layers
heading_along_velocity_mps: null  # m/s: a box moving at least this fast against its heading turns by pi (pair with loss.det.heading_symmetric)
activation_checkpointing: false  # true: recompute each decoder layer in the backward instead of keeping its activations (mmcv with_cp; less memory, more compute; docs/memory.md)
