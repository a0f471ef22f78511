# The embedded default: a procedural world in nuScenes v1.0 format, generated on first use
# into ${paths.cache_dir}/synth-<hash of the world's parameters> (see `pipkit synth`).
defaults:
  - _base
  - _self_

root: null              # null: the cache directory of the world described below
version: v1.0-trainval
synthetic:              # pipkit.data.synth.SynthConfig fields
  seed: 0
