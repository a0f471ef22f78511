# pipkit eval ckpt_path=PATH [overrides]
defaults:
  - _self_               # first, so that experiment/debug presets override these values
  - paths: default
  - data: synthetic
  - model: pip
  - loss: default
  - trainer: cpu
  - logger: csv
  - experiment: null
  - debug: null

task_name: eval
seed: 42
ckpt_path: ???
split: val
protocol: pip            # motion-metric protocol: pip | vip3d | vad

hydra:
  run:
    dir: ${paths.log_dir}/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: ${paths.log_dir}/multirun/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
  job_logging:
    root:
      handlers: [file]   # the run's <task>.log; Lightning prints to the terminal itself
