# bevformer plus BEVDet4D-style conv fusion of the aligned previous BEV after the current frame's
# layers (the demo's encoder): concat(current, previous) -> 3 dilated 3x3 convs -> added.
defaults:
  - bevformer
  - _self_

temporal_conv_layers: 3 # dilated 3x3 convs over concat(current, aligned previous BEV); 0: no fusion
