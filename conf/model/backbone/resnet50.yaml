name: resnet50
pretrained: null         # a local checkpoint path (torchvision state_dict); nothing is ever downloaded
out_channels: ${model.embed_dims} # C of every FPN output map: the model width
num_levels: 1            # single C5 map at stride 32 (as VAD-Base); 3 gives strides (8, 16, 32)
max_stride: 32          # stride of the coarsest map (16 drops layer4)
frozen_stages: -1        # -1 none; 0 the stem; k the stem and layer1..k; >= 0 needs pretrained (experiment=paper_r50: 1)
norm_eval: false         # keep trunk BatchNorms in eval mode while training; true needs pretrained (paper_r50: true)
