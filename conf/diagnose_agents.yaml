# pipkit diagnose-agents ckpt_path=CKPT [split=val] [samples=40] [head.<rule>=VALUE] [data overrides]
# What a checkpoint perceives of each matched dynamic agent (centre, heading, velocity, final
# displacement of its modes) against its GT: tables of means and medians. Nothing is written.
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

task_name: diagnose_agents
seed: 0                  # picks the samples: two checkpoints see the same ones
ckpt_path: ???
split: val               # train | val
samples: 40              # samples read (at least; whole batches)
data:
  batch_size: 2
head:                    # read-out rules set on the checkpoint before the run; null: as trained
  heading_from_velocity_mps: null  # m/s: above it a box's heading follows its predicted velocity (postprocess's rule)
  track_gate_m: null     # m: the track's association gate (a det head whose velocity is a track)
  track_min_score: null  # the previous frame's detections the track reads from this score
  track_min_speed_mps: null  # m/s: a track slower than this keeps the box's own velocity
