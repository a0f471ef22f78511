# DDP simulated on a CPU: 2 processes with the gloo backend (tests, laptops).
# find_unused_parameters: while the map head is untrained, the map filter drops every
# instance and the map encoder gets no gradient in that step.
defaults:
  - default
accelerator: cpu
devices: 2
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  process_group_backend: gloo
  find_unused_parameters: true
