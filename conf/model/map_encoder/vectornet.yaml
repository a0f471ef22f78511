name: vectornet
num_subgraph_layers: 3
