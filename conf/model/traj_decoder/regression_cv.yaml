# regression decoder whose modes are residuals from the det head's constant-velocity path and
# whose MLPs also read that velocity and, when the motion loss assigns by anchor, where each mode's
# anchor lies from the constant-velocity endpoint (the demo's decoder).
defaults:
  - regression
  - _self_

velocity_prior: true
velocity_input: true
anchors_m: ${loss.motion.anchors_m}  # null unless loss.motion.anchors_m is set
