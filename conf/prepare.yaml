# pipkit prepare [data=nuscenes data.root=DIR data.version=VER]
# Reads a nuScenes-format root once through the devkit and writes the index cache; the last
# line printed is one JSON object of counts.
defaults:
  - paths: default
  - data: synthetic
  - hydra: tool
  - _self_

task_name: prepare
force: false             # rebuild even if a valid cache exists
