# A CenterPoint-style dense BEV velocity map (m/s), loss term det_vel_map.
name: dense_map
history: true           # the map's conv head also sees the aligned previous-frame BEV (the model then builds it)
correlation_radius: 0   # r > 0 (with history): it also reads a (2r+1)^2-channel cosine cost volume of the two BEVs
from_map: true          # box velocity = the map at the box centre + the box's own output
