# detr with heatmap queries and a dense velocity map that compares the current BEV with the
# aligned previous one; each box reads its velocity from the map.
defaults:
  - detr
  - override queries: heatmap
  - override velocity: dense_map
  - _self_
