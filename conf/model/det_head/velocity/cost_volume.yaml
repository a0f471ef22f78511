# The velocity map is the softmax-expected shift of the cosine cost volume between the current BEV
# and the aligned previous one, in m/s; loss terms det_vel_map and det_vel_shift.
name: cost_volume
radius: 4               # cells: (2r+1)^2 shifts, up to r cells per frame per axis
frame_interval_s: ${history_interval_s:${data.history_stride}}  # s between the previous and current frame: 0.5 s key frames x data.history_stride
from_map: true          # box velocity = the map at the box centre + the box's own output
