# pipkit anchors [experiment=demo] [k=6] [split=train|val] [symmetry=none|mirror|rot4] [frame=ego|agent] [seed=0] [data overrides]
# Endpoint anchors for loss.motion.assignment=anchor: k-means of the GT agents' endpoints of a split of
# the prepared index (m, ego-frame axes); prints a table and the loss.motion.anchors_m override.
# Nothing is trained or written.
defaults:
  - paths: default
  - data: synthetic
  - model: pip
  - loss: default
  - trainer: cpu         # unused; experiments override it
  - experiment: demo     # the data and the BEV range (model.bev_encoder.bev_range_m) the anchors are for
  - hydra: tool
  - _self_

task_name: anchors
seed: 0                  # k-means initialization
k: ${model.num_modes}    # number of anchors: one per mode
split: train             # the split clustered (both are scored): train | val
symmetry: rot4           # copies clustered with the endpoints: none | mirror | rot4 (3 quarter turns, the demo's)
frame: ego               # the anchors' axes: ego | agent (each agent's frame, for loss.motion.anchor_frame=agent)
