# A real nuScenes root (v1.0-trainval or v1.0-mini), or any nuScenes-format root.
#   pipkit prepare data=nuscenes data.root=/data/nuscenes data.version=v1.0-mini
defaults:
  - _base
  - _self_

root: ???               # required: the directory that holds v1.0-*/ samples/ maps/
version: v1.0-trainval  # v1.0-trainval | v1.0-mini | another version folder of the root
synthetic: null         # no synthetic world: the root is read as it is
