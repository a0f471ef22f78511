# pipkit predict ckpt_path=PATH [overrides]: writes per-sample predictions.
defaults:
  - paths: default
  - data: synthetic
  - model: pip
  - trainer: cpu
  - experiment: null
  - _self_

task_name: predict
seed: 42
ckpt_path: ???
split: val
out: ${paths.output_dir}/predictions.pkl

hydra:
  run:
    dir: ${paths.log_dir}/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
