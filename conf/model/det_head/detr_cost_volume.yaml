# detr_velocity whose velocity map is the softmax-expected shift of the 9x9 cosine cost volume
# between the current BEV and the aligned previous one (up to 4 cells per frame: 8 m/s per axis on
# 2 m cells and the demo's frames 1 s apart, 16 m/s at 0.5 s), trained also by det_vel_shift (the
# demo's det head).
defaults:
  - detr_velocity
  - _self_

velocity_correlation_radius: 4
velocity_cost_volume: true
