# Arguments of lightning.Trainer.
_target_: lightning.Trainer
default_root_dir: ${paths.output_dir}
max_epochs: 10
accelerator: cpu
devices: 1
precision: 32-true
log_every_n_steps: 10
check_val_every_n_epoch: 1
gradient_clip_val: 35.0
deterministic: false
