# VectorNet polyline subgraph: one feature (embed_dims) per map instance.
name: vectornet
embed_dims: ${model.embed_dims} # C of the polyline features
num_subgraph_layers: 3  # VectorNet subgraph layers (point MLP + max-pool + concat)
in_point_feats: ${model.embed_dims}   # channels of the map head's point features (0: positions only)
