# detr_cost_volume whose last-layer boxes take their velocity from tracks to the previous frame's
# detections (the demo's det head).
defaults:
  - detr
  - override queries: heatmap
  - override velocity: track
  - _self_
