# @package _global_
# The CPU default that `make demo` runs: the synthetic world, small images, a small BEV and
# small heads, sized to train in under 10 minutes on 2 CPU cores and visibly learn.
defaults:
  - override /data: synthetic
  - override /trainer: cpu

data:
  image_size: [96, 176]
  num_history_frames: 2
  batch_size: 2
  num_workers: 2

model:
  embed_dims: 64
  num_agent_queries: 60
  num_heads: 4
  backbone:
    num_levels: 1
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
  map_head:
    num_instances: 20
    num_points: 10
    num_layers: 2
    dropout: 0.0

optim:
  lr: 1.0e-3
  warmup_steps: 50

trainer:
  max_epochs: 1
  log_every_n_steps: 10

predict_after_fit: true
