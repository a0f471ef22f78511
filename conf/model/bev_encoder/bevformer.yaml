name: bevformer
bev_shape: [100, 100]                      # H_Q x W_Q BEV queries
bev_range_m: [-51.2, 51.2, -51.2, 51.2]    # x_min, x_max, y_min, y_max, ego frame
pillar_heights_m: [-1.0, 0.5, 2.0, 3.5]
num_layers: 3
num_points: 4            # deformable sampling points per head and level
num_heads: 8
