# The last layer's boxes take their velocity from tracks to the previous frame's detections (the
# head detects in the aligned previous BEV too); source gives the map before that.
name: track
source:
  name: cost_volume
  radius: 4
  frame_interval_s: ${history_interval_s:${data.history_stride}}
  from_map: true
frame_interval_s: ${history_interval_s:${data.history_stride}}  # s between the previous and current frame
gate_m: 4.0             # m: a box pairs with the previous detection nearest where its velocity puts it, within this
# least score of a previous-frame detection to pair with: with 2 frames the previous frame's BEV is
# built without a history of its own, so its detections score lower than the current frame's
min_score: 0.05
min_speed_mps: 3.0      # m/s: a tracked velocity slower than this leaves the box's own velocity
