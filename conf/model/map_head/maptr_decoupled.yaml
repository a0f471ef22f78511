# MapTRv2-style map head: maptr's N_I x N_P queries with decoupled self-attention (within each
# instance's points, then across instances per point index) and, in training only, one-to-many
# auxiliary instance queries matched to the GT repeated aux_repeat times (MapLoss adds their
# terms, times loss.map.aux_weight, into map_cls / map_reg).
name: maptr_decoupled
embed_dims: ${model.embed_dims}   # C
num_instances: 100       # N_I
num_points: 20           # N_P (MapTR: 20; the PIP paper uses 100 x 10)
num_layers: 6            # decoder layers (each refines the points)
num_heads: ${model.num_heads} # attention heads
num_cross_points: 4      # deformable sampling points per head
num_classes: 3           # map classes: divider, ped_crossing, boundary
dropout: 0.1             # dropout in the decoder layers
num_aux_instances: null  # N_aux one-to-many queries (training only); null = aux_repeat * num_instances; 0 = off
aux_repeat: 6            # GT repeats for the auxiliary matching (MapTRv2: k = 6)
bev_segmentation: false  # also a BEV segmentation of the map (logits map_bev_seg, loss term map_seg)
activation_checkpointing: false  # true: recompute each decoder layer in the backward instead of keeping its activations (mmcv with_cp; less memory, more compute; docs/memory.md)
