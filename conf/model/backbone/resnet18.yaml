name: resnet18
pretrained: null         # a local checkpoint path; nothing is ever downloaded
out_channels: ${model.embed_dims}
frozen_stages: -1
