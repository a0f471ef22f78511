# DDP simulated on a CPU: 2 processes with the gloo backend (tests, laptops).
defaults:
  - default
accelerator: cpu
devices: 2
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  process_group_backend: gloo
  start_method: popen
