# detr_velocity whose velocity map is the softmax-expected shift of the 7x7 cosine cost volume
# between the current BEV and the aligned previous one (up to 3 cells = 12 m/s per axis on 2 m
# cells and 0.5 s frames), trained also by det_vel_shift (the demo's det head).
defaults:
  - detr_velocity
  - _self_

velocity_correlation_radius: 3
velocity_cost_volume: true
