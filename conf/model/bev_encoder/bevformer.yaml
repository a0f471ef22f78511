name: bevformer
embed_dims: ${model.embed_dims}            # = backbone out_channels
bev_shape: [200, 200]                      # H_Q x W_Q BEV queries (rows: ego x, columns: ego y)
bev_range_m: [-51.2, 51.2, -51.2, 51.2]    # x_min, x_max, y_min, y_max, ego frame
pillar_heights_m: [-1.0, 0.5, 2.0, 3.5]    # ego z (m) of the pillar points each cell is lifted to
num_layers: 6           # encoder layers (temporal self-attention, spatial cross-attention, FFN)
num_points: 2            # sampling points per head, level and reference point (TSA: per frame, SCA: per height)
num_heads: ${model.num_heads} # attention heads
num_levels: ${model.backbone.num_levels} # image feature levels sampled (the backbone's num_levels)
dropout: 0.1            # dropout in the attention and FFN blocks
history_grad: true       # false: history BEVs built without gradients, as BEVFormer (cheaper; see bench/bench_bev.py)
temporal_conv_layers: 0   # BEVDet4D-style concat fusion of the aligned previous BEV: n dilated 3x3 convs (0: TSA only, as BEVFormer)
temporal_self_attention: true  # false: each frame's BEV from its own images alone; the history enters through temporal_conv_layers only
max_visible_share: 0.28  # share of the BEV cells (0, 1] each camera's cross-attention gathers (a fixed size: no host sync); a camera seeing more drops the rest, and training warns with the share the data needs
activation_checkpointing: false  # true: recompute each encoder layer in the backward instead of keeping its activations (BEVFormer's with_cp; less memory, one more forward of each layer; docs/memory.md)
sampling_chunk_queries: null     # int: SCA samples this many queries per camera at a time, each chunk recomputed in the backward (less memory); null: all at once
