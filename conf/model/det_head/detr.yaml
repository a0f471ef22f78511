name: detr
num_layers: 6
num_classes: 10
