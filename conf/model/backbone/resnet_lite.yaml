# A narrow residual trunk (torchvision BasicBlocks at chosen widths) + the FPN neck, for CPU budgets.
# Always random init: there are no pretrained weights for it.
name: resnet_lite
out_channels: ${model.embed_dims} # C of every FPN output map: the model width
num_levels: 2            # output maps, finest first: strides (8, 16) with max_stride 16
max_stride: 16           # stride of the coarsest map (4, 8, 16 or 32)
stage_channels: [32, 64, 128, 256]  # widths of the stages at strides 4, 8, 16, 32
blocks_per_stage: 1      # BasicBlocks per stage
stem_channels: 24        # width of the stride-2 stem
