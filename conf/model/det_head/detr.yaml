# DETR-style 3D detection head (BEVFormer's, 2D reference points refined per layer).
# bev_range_m is passed by the model assembler from the BEV encoder.
name: detr
embed_dims: ${model.embed_dims}          # C
num_queries: ${model.num_agent_queries}  # N_A (paper: 300)
num_layers: 6
num_heads: ${model.num_heads}
num_points: 4            # deformable sampling points per head
num_classes: 10
dropout: 0.1
query_init: learned       # learned (BEVFormer / ViP3D) | heatmap (TransFusion-style top-k of a BEV heatmap)
nms_kernel: 3             # max-pool window of the heatmap peak selection
heatmap_upsample: 1       # heatmap init: the heatmap lives on the BEV upsampled this many times (finer start cells)
heatmap_upsample_mode: bev  # how (upsample > 1): bev (the heatmap conv on the interpolated BEV) | subpixel (the conv on the BEV's cells, u*u logits per cell, pixel_shuffle)
peak_mode: per_class      # heatmap peaks: per_class (NMS per class; a cell may give a query per class) | per_cell (one query per cell) | class_agnostic (NMS on the max over classes)
num_aux_queries: 0        # N_aux one-to-many auxiliary queries (H-DETR's hybrid matching; training only); 0 = off
aux_repeat: 6             # the loss matches them to each sample's GT repeated this often (H-DETR: 6)
aux_peak_mode: per_class  # heatmap init: the peak_mode that picks the auxiliary queries' peaks
peak_score: peak_class    # heatmap init: the post-processing fuses each class probability with the peak class's heatmap probability (peak_class) or with that class's own at the query's cell (every_class)
class_from_heatmap: false # heatmap queries: class logits = the heatmap's logits at the peak + the branch's residual (score: that alone)
velocity_scale_mps: 1.0   # velocity outputs in units of this (1.0: BEVFormer's raw m/s)
dense_velocity: false     # true (heatmap init only): CenterPoint-style dense velocity map, loss term det_vel_map
velocity_history: false   # true: the dense velocity head also sees the aligned previous-frame BEV
velocity_from_map: false  # true: box velocity = the dense velocity map at the box centre + the query's output
velocity_correlation_radius: 0  # r > 0 (with velocity_history): the velocity head also reads a (2r+1)^2-channel cost volume of the two BEVs
velocity_cost_volume: false     # true (radius >= 1): the velocity map is the softmax-expected shift of that cost volume, in m/s
velocity_correction: full       # the cost volume's learnt correction: full (a logit per shift) | gate (a zero-shift boost and a sharpness per cell: it cannot move the cosines' peak)
velocity_readout: expectation  # the cost volume's velocity: expectation (over the window) | peak (0 if standing is likelier, else the expectation near the likeliest moving shift)
frame_interval_s: ${history_interval_s:${data.history_stride}}  # s between the previous and current frame: 0.5 s key frames x data.history_stride
heading_along_velocity_mps: null  # m/s: a box moving at least this fast against its heading turns by pi (pair with loss.det.heading_symmetric)
heading_from_velocity_mps: null   # m/s: in eval mode a box moving at least this fast takes its heading from its velocity
track_velocity: false             # true (with velocity_history): last-layer boxes take their velocity from the previous frame's detections
track_gate_m: 4.0                 # m: a box pairs with the previous detection nearest where its velocity puts it, within this
track_min_score: 0.3              # least score of a previous-frame detection to pair with
track_min_speed_mps: 3.0          # m/s: a tracked velocity slower than this leaves the box's own velocity
