# detr_cost_volume whose last-layer boxes take their velocity from tracks to the previous frame's
# detections (track_velocity; the demo's det head). With 2 frames the previous frame's BEV is built
# without a history of its own, so its detections score lower than the current frame's: they pair
# from 0.05 (the demo's 2 frames; it was kept while the demo had 3, where that BEV has a history).
defaults:
  - detr_cost_volume
  - _self_

track_velocity: true
track_min_score: 0.05
