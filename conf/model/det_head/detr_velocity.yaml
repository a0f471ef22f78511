# detr with heatmap queries and a dense velocity map that compares the current BEV with the
# aligned previous one; each box reads its velocity from the map (the demo's det head).
defaults:
  - detr
  - _self_

query_init: heatmap
dense_velocity: true
velocity_history: true
velocity_from_map: true
