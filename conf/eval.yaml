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
streaming: true          # true: read each scene in time order (batch 1) and reuse the previous frame's BEV
                         # where the encoder can (bevformer), else recompute; false: every frame recomputes
                         # its whole history window, in batches of data.batch_size (see docs/model.md)
variant: null            # a row label (W&B job type)
devkit: true             # also run the nuScenes devkit's DetectionEval (official mAP / NDS)

postprocess:             # the checkpoint's post-processing; a value set here replaces its own (null keeps it)
  max_agents: null
  max_map_elements: null
  nms_radius_m: null      # m: > 0 drops a box within this of a higher-scored box of its class; 0 = off
  nms_class_agnostic: null  # true: the NMS compares boxes of every class, not only of one
  heading_from_velocity_mps: null  # m/s: a box moving at least this fast takes its heading from its velocity

metrics:                 # the metrics of the split
  enabled: true
  protocol: pip          # motion-metric protocol: pip | vip3d | vad (see README, "Metrics")
  cv_baseline: true      # also score a constant-velocity baseline from the predicted boxes (cv_<key>)
  min_score: 0.3         # predictions below it are not given to the motion metrics
  score_threshold: null  # the protocol's own score filter; null = its default (vad: 0.6, others: none)
  perception_range_m: null  # m, [x_min, x_max, y_min, y_max] of the ego frame that pip scores; null = the model's BEV range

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
