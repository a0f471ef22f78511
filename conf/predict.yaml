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
streaming: true          # true: read each scene in time order (batch 1) and reuse the previous frame's BEV
                         # where the encoder can (bevformer), else recompute; false: every frame recomputes
                         # its whole history window, in batches of data.batch_size (see docs/model.md)
out: ${paths.output_dir}/predictions.pkl

postprocess:             # the checkpoint's post-processing; a value set here replaces its own (null keeps it)
  max_agents: null
  max_map_elements: null
  nms_radius_m: null      # m: > 0 drops a box within this of a higher-scored box of its class; 0 = off
  nms_class_agnostic: null  # true: the NMS compares boxes of every class, not only of one
  heading_from_velocity_mps: null  # m/s: a box moving at least this fast takes its heading from its velocity

hydra:
  run:
    dir: ${paths.log_dir}/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
