name: maptr
num_instances: 100       # N_I
num_points: 20           # N_P
num_layers: 6
num_classes: 3
