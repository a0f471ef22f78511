# Heatmap queries, one per object (the demo's): class-agnostic peaks on the BEV upsampled twice (1 m
# cells on a 2 m BEV, so neighbours 2-3 m apart get a query each), each class scored by the decoder
# and the heatmap together.
defaults:
  - heatmap
  - _self_

upsample: 2             # the heatmap on the BEV upsampled this many times (1 m cells)
peak_mode: class_agnostic # NMS on the max over classes: one query per object
peak_score: every_class # each class scored by the decoder and that class's heatmap at the cell
