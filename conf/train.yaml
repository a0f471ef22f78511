# pipkit train [overrides]   e.g.  pipkit train experiment=demo trainer=ddp_sim logger=wandb
defaults:
  - _self_               # first, so that experiment/debug presets override these values
  - paths: default
  - data: synthetic
  - model: pip
  - loss: default
  - trainer: cpu
  - logger: csv
  - callbacks: default
  - experiment: null
  - ablation: null       # one row of a paper table (conf/ablation/); experiment=ablation_* sweeps them
  - debug: null

task_name: train
seed: 42
variant: null            # a row label for `pipkit report` (set by conf/ablation/ options)
ckpt_path: null          # resume: a .ckpt path, or `last` (this run dir's, else the newest under paths.log_dir/train)
init_from: null          # a .ckpt whose model weights start this run (new optimizer, schedule, step 0): a stage after perception-only training
init_modules: null       # the model parts init_from copies, e.g. [backbone,bev_encoder,det_head,map_head]; null: all that it has
predict_after_fit: false # after training, predict the val split and draw BEV pictures of it
num_pictures: 4
picture_samples: spread  # spread: samples with a full history, evenly over the val split | first: its first samples (src/pipkit/viz/selection.py)

optim:
  lr: 2.0e-4
  weight_decay: 0.01
  warmup_steps: 100
  min_lr_ratio: 0.01
  time_budget_s: null     # set: the cosine follows wall time over this budget (demo)
  lr_mult: null           # {parameter-name prefix: lr factor}: optim.lr_mult={model.det_head.velocity:5}
  fused: null             # AdamW's fused kernel: null = where the parameters' device has it (CPU, CUDA)

postprocess:
  max_agents: 100
  max_map_elements: 50
  nms_radius_m: 0.0       # m: > 0 drops a box within this of a higher-scored box of its class (circle NMS on the BEV centres); 0 = off
  nms_class_agnostic: false  # true: the NMS compares boxes of every class, not only of one
  heading_from_velocity_mps: null  # m/s: a box moving at least this fast takes its heading from its velocity; null = off

metrics:                 # val/test metrics, logged per epoch as val/<key>, test/<key>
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
