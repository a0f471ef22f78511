name: lss
embed_dims: ${model.embed_dims}            # = backbone out_channels (the depth head's input) = the BEV's channels
bev_shape: [200, 200]                      # H_bev x W_bev cells (rows: ego x, columns: ego y)
bev_range_m: [-51.2, 51.2, -51.2, 51.2]    # x_min, x_max, y_min, y_max, ego frame
depth_bins_m: [1.0, 60.0, 1.0]             # d_min, d_max, step along the optical axis; bin centres are used
z_range_m: [-5.0, 3.0]                     # ego z of the frustum points that are splatted
context_channels: 64                       # C_ctx of the frustum features (the lifted BEV's channels)
feature_level: 0                           # backbone level that is lifted (0: the finest)
num_layers: 2                              # conv3x3 + BatchNorm + ReLU blocks of the BEV conv
dropout: 0.0                               # on the BEV conv's output
temporal: true                             # fuse the history frames' BEVs, warped into the current ego frame
history_grad: true                         # false: history frames lifted without gradients (cheaper)
depth_supervision: false                   # true: the model also returns the current frame's depth logits, for loss.weights.bev_depth (with data.lidar_depth=true)
