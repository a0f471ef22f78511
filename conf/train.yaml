# pipkit train [overrides]   e.g.  pipkit train experiment=demo trainer=ddp_sim logger=wandb
defaults:
  - paths: default
  - data: synthetic
  - model: pip
  - loss: default
  - trainer: cpu
  - logger: csv
  - callbacks: default
  - experiment: null
  - debug: null
  - _self_

task_name: train
seed: 42
ckpt_path: null          # resume from this checkpoint

hydra:
  run:
    dir: ${paths.log_dir}/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: ${paths.log_dir}/multirun/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
