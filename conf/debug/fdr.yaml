# @package _global_
# One train and one val batch, no checkpoints or loggers: does the whole chain run?
trainer:
  fast_dev_run: 1
data:
  num_workers: 0
