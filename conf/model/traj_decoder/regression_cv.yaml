# regression decoder whose modes are residuals from the det head's constant-velocity path and
# whose MLPs also read that velocity (the demo's decoder).
defaults:
  - regression
  - _self_

velocity_prior: true
velocity_input: true
