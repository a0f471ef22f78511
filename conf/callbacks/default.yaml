model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "epoch{epoch:03d}"
  auto_insert_metric_name: false
  save_last: true
  save_top_k: 1
  monitor: null
learning_rate_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
validation_pictures:
  _target_: pipkit.training.callbacks.ValidationPictures
  num_samples: 4          # pictures of val samples, every validation epoch (W&B images + table, PNGs)
  complete_history: true  # only samples whose history frames are all real (a scene's first key frames pad theirs)
  stride: 1               # every stride-th of those in the val batches, from the first
  out_dir: ${paths.output_dir}
  protocol: ${metrics.protocol}
