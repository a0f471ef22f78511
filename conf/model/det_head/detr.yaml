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
velocity_scale_mps: 1.0   # velocity outputs in units of this (1.0: BEVFormer's raw m/s)
dense_velocity: false     # true (heatmap init only): CenterPoint-style dense velocity map, loss term det_vel_map
velocity_history: false   # true: the dense velocity head also sees the aligned previous-frame BEV
velocity_from_map: false  # true: box velocity = the dense velocity map at the box centre + the query's output
velocity_correlation_radius: 0  # r > 0 (with velocity_history): the velocity head also reads a (2r+1)^2-channel cost volume of the two BEVs
velocity_cost_volume: false     # true (radius >= 1): the velocity map is the softmax-expected shift of that cost volume, in m/s
frame_interval_s: ${history_interval_s:${data.history_stride}}  # s between the previous and current frame: 0.5 s key frames x data.history_stride
heading_along_velocity_mps: null  # m/s: a box moving at least this fast against its heading turns by pi (pair with loss.det.heading_symmetric)
