# pipkit viz sample [split=val] [index=0 | token=SAMPLE_TOKEN] [out=FILE.png]
defaults:
  - paths: default
  - data: synthetic
  - hydra: tool
  - _self_

task_name: viz
what: sample
split: val
index: 0
token: null
out: null                # default: viz/<what>_<sample token>.png in the current directory
