# pipkit predict ckpt_path=PATH [overrides]: writes per-sample predictions.
defaults:
  - _self_               # first, so that experiment/debug presets override these values
  - paths: default
  - data: synthetic
  - model: pip
  - trainer: cpu
  - experiment: null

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
