# pipkit bench [experiment=demo] [overrides] [ckpt_path=PATH] [repeats=N] [warmup=N] [batch_size=1]
#              [streaming=true|false]
#              [device=auto|cpu|cuda] [out=FILE.json]
# Inference latency per stage (backbone, BEV encoder, det head, map head, motion, postprocess)
# and throughput of a config on a synthetic batch of its shape; no dataset is read.
defaults:
  - _self_               # first, so that experiment/debug presets override these values
  - paths: default
  - data: synthetic
  - model: pip
  - trainer: cpu         # unused; experiments override it
  - experiment: null

task_name: bench
seed: 0
ckpt_path: null          # null: random weights; a .ckpt: its model (config and weights)
repeats: 20              # timed runs (each a staged pass and a plain forward)
warmup: 3                # untimed runs first
batch_size: 1
streaming: true          # true: each timed pass reads the previous pass's BEV state (one BEV a frame, as
                         # eval / predict stream) where the encoder can; false: recompute the history window
device: auto             # auto | cpu | cuda | cuda:N
threads: null            # torch.set_num_threads; null: torch's default
out: ${paths.output_dir}/bench.json

postprocess:
  max_agents: 100
  max_map_elements: 50
  nms_radius_m: 0.0
  nms_class_agnostic: false
  heading_from_velocity_mps: null

hydra:
  run:
    dir: ${paths.log_dir}/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
