# @package _global_
# The CPU default: the synthetic world, small images, a small BEV.
defaults:
  - override /data: synthetic
  - override /trainer: cpu

data:
  image_size: [96, 176]
  num_history_frames: 2
