# Multi-GPU DDP on one node (NCCL); on SLURM set devices = tasks per node.
defaults:
  - default
accelerator: gpu
devices: 8
num_nodes: 1
strategy: ddp
sync_batchnorm: true
precision: 16-mixed
