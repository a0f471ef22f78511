name: resnet50
pretrained: null         # a local checkpoint path (torchvision state_dict); nothing is ever downloaded
out_channels: ${model.embed_dims}
num_levels: 1            # single C5 map at stride 32 (as VAD-Base); 3 gives strides (8, 16, 32)
max_stride: 32
frozen_stages: 1         # meant for a pretrained trunk: the stem and layer1 stay fixed
norm_eval: true
