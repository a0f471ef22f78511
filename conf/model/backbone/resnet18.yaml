name: resnet18
pretrained: null         # a local checkpoint path (torchvision state_dict); nothing is ever downloaded
out_channels: ${model.embed_dims} # C of every FPN output map: the model width
num_levels: 2            # output maps, finest first: strides (16, 32) with max_stride 32
max_stride: 32           # stride of the coarsest map (16 drops layer4)
frozen_stages: -1        # -1 none; 0 the stem; k the stem and layer1..k; >= 0 needs pretrained (frozen random weights never learn)
norm_eval: false         # keep trunk BatchNorms in eval mode while training; true needs pretrained
