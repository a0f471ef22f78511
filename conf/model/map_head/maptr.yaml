# MapTR (v1) vectorized-map head: N_I instance x N_P point queries, points refined per layer.
# bev_range_m (BEV encoder) and map_range_m (data.map_range_m) are passed by the model assembler;
# GT polylines are resampled to num_points by the loss.
name: maptr
embed_dims: ${model.embed_dims}   # C
num_instances: 100       # N_I
num_points: 20           # N_P (MapTR: 20; the PIP paper uses 100 x 10)
num_layers: 6
num_heads: ${model.num_heads}
num_cross_points: 4      # deformable sampling points per head
num_classes: 3
dropout: 0.1
bev_segmentation: false  # also a BEV segmentation of the map (logits map_bev_seg, loss term map_seg)
road_frame: false        # decode in the road frame the segmentation gives (needs bev_segmentation; README)
road_frame_min_coherence: 0.3  # below this segmentation coherence in [0, 1] a sample stays in the ego frame
# where the queries start: learned points (MapTR), or segmentation: each instance on a line of the
# head's own BEV segmentation, along it, or mixed: there where the segmentation is sure, else at the
# learned points (both need bev_segmentation, not with road_frame; README). On the
# demo segmentation does not learn (map mAP 0.003 against 0.091 after 2,000 steps), mixed learns less
# (0.066 / 0.069 against 0.091 / 0.074, seeds 42 / 1; over 14,741 steps 0.208 against 0.267;
# docs/experiments.md, "Map queries that start on the segmentation", "`mixed` over the long schedule")
query_init: learned
seg_peak_kernel: 5          # odd NMS window (BEV cells) between two instances' start cells
seg_structure_window: 5     # odd neighbourhood (BEV cells) a start line's direction is read over
seg_half_length_m: 8.0      # a start line reaches this far on either side of its cell
seg_min_prob: 0.5           # query_init=mixed: a slot starts on the segmentation where its cell is a maximum this sure, else at its learned point
