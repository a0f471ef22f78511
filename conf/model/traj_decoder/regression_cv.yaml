# regression decoder whose modes are residuals from the det head's constant-velocity path and
# whose MLPs also read that velocity and, when the motion loss assigns by anchor, where each mode's
# anchor lies from the constant-velocity endpoint (the demo's decoder).
defaults:
  - regression
  - _self_

velocity_prior: true    # modes are residuals from the constant-velocity path
velocity_input: true    # the MLPs also read the box velocity
anchors_m: ${loss.motion.anchors_m}  # null unless loss.motion.anchors_m is set
