# Multi-GPU DDP on one node (NCCL); on SLURM set devices = tasks per node.
# find_unused_parameters: while the map head is untrained, the map filter drops every
# instance and the map encoder gets no gradient in that step.
defaults:
  - default
accelerator: gpu
devices: 8
num_nodes: 1
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  find_unused_parameters: true
sync_batchnorm: true
precision: 16-mixed
