# Offline without a network: WANDB_MODE=offline, then `wandb sync <run dir>`.
wandb:
  _target_: lightning.pytorch.loggers.WandbLogger
  save_dir: ${paths.output_dir}
  project: pipkit
  entity: null
  group: null
  tags: []
  offline: false
  log_model: false
