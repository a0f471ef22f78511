# The last layer's boxes take their velocity from tracks to the previous frame's detections (the
# head detects in the aligned previous BEV too); source gives the map before that.
name: track
source:                 # the velocity part that gives the map the track starts from
  name: cost_volume     # the demo's: the two BEVs' cost volume
  radius: 4             # cells: the cost volume's window is (2r+1)^2 shifts
  frame_interval_s: ${history_interval_s:${data.history_stride}}  # s between the two frames
  from_map: true        # the box velocity reads the map at its centre
frame_interval_s: ${history_interval_s:${data.history_stride}}  # s between the previous and current frame
gate_m: 4.0             # m: a box pairs with the previous detection nearest where its velocity puts it, within this
# least score of a previous-frame detection to pair with: with 2 frames the previous frame's BEV is
# built without a history of its own, so its detections score lower than the current frame's
min_score: 0.05
min_speed_mps: 3.0      # m/s: a tracked velocity slower than this leaves the box's own velocity
