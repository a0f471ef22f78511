# pipkit synth [root=DIR] [seed=N] [data.synthetic.<field>=...]
# Writes a synthetic nuScenes-format world. Without root=, into the cache directory that
# data=synthetic reads, so a later `pipkit train` finds it there.
defaults:
  - paths: default
  - data: synthetic
  - hydra: tool
  - _self_

task_name: synth
root: null
seed: ${data.synthetic.seed}
overwrite: false
workers: null            # scene-generation processes; null: one per CPU core
