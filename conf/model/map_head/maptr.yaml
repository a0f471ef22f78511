# MapTR (v1) vectorized-map head: N_I instance x N_P point queries, points refined per layer.
# bev_range_m (BEV encoder) and map_range_m (data.map_range_m) are passed by the model assembler;
# GT polylines are resampled to num_points by the loss.
name: maptr
embed_dims: ${model.embed_dims}   # C
num_instances: 100       # N_I
num_points: 20           # N_P (MapTR: 20; the PIP paper uses 100 x 10)
num_layers: 6            # decoder layers (each refines the points)
num_heads: ${model.num_heads} # attention heads
num_cross_points: 4      # deformable sampling points per head
num_classes: 3           # map classes: divider, ped_crossing, boundary
dropout: 0.1             # dropout in the decoder layers
bev_segmentation: false  # also a BEV segmentation of the map (logits map_bev_seg, loss term map_seg)
activation_checkpointing: false  # true: recompute each decoder layer in the backward instead of keeping its activations (mmcv with_cp; less memory, more compute; docs/memory.md)
