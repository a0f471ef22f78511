# detr with heatmap queries whose velocity map is the softmax-expected shift of the 9x9 cosine cost
# volume between the current BEV and the aligned previous one (up to 4 cells per frame: 8 m/s per
# axis on 2 m cells and frames 1 s apart, 16 m/s at 0.5 s), trained also by det_vel_shift.
defaults:
  - detr
  - override queries: heatmap
  - override velocity: cost_volume
  - _self_
