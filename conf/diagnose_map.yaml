# pipkit diagnose-map ckpt_path=CKPT [split=val] [samples=120] [turned_deg=D] [turn_deg=A] [turn_ego=true]
#                     [blind=true] [min_score=0.3] [data overrides]
# How close a checkpoint's vectorized map comes to the GT: map AP under MapTR's and lenient chamfer
# thresholds, by road angle, the BEV segmentation's IoU, the dividers' jaggedness. Nothing is written.
# The data follows the checkpoint's history length and stride; give data.image_size as it was trained.
defaults:
  - paths: default
  - data: synthetic
  - model: pip           # unused: the model is the checkpoint's (a model.* override is refused)
  - loss: default
  - trainer: cpu         # unused; experiments override it
  - experiment: demo     # the data set-up the samples are read with
  - hydra: tool
  - _self_

task_name: diagnose_map
seed: 0                  # picks the samples: the same ones as diagnose-agents
ckpt_path: ???
split: val               # train | val
samples: 120             # samples read (at least; whole batches)
data:
  batch_size: 2
min_score: 0.3           # predictions counted as drawn (the pictures' threshold), in [0, 1]
turned_deg: null         # deg: also score the samples whose roads lie less / at least this far off the ego axes apart
turn_deg: 0.0            # deg in [0, 180]: every sample seen from an ego frame turned by this much (0: as recorded)
turn_ego: false          # with turn_deg: the cameras stay on the car and the images are warped (a turned ego)
blind: false             # true: every image replaced by its mean colour (what the map scores without the images)
