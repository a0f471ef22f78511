# @package hydra
# For the tool commands (synth, prepare, viz): no run directory, log to the terminal only.
defaults:
  - override job_logging: none
  - override hydra_logging: none
run:
  dir: .
sweep:
  dir: ${paths.log_dir}/multirun/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  subdir: ${hydra.job.num}
output_subdir: null
job:
  chdir: false
