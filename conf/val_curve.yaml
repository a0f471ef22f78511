# pipkit val-curve run=RUN_DIR [keys=[det_mAP,map_mAP,minADE]]
# A training run's validation curve, one Markdown row per validation, read from its metrics.csv
# (logger=csv). Nothing is written.
defaults:
  - paths: default
  - hydra: tool
  - _self_

task_name: val_curve
run: ???                 # a run directory of `pipkit train` (its newest csv/version_*/metrics.csv), or a metrics.csv
keys: [det_mAP, map_mAP, map_AP_divider, map_AP_boundary, map_AP_ped_crossing, minADE, minFDE, EPA, MR]  # val/<key> columns
