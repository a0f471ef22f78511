# pipkit viz <sample|pred|attention|modes|scene> [overrides]
#   sample     [split=val] [index=0 | token=SAMPLE_TOKEN] [out=FILE.png]   the GT of one sample
#              [indices=[0,1,2] out=DIR/gt_%d.png]             the GT of several, one file each
#   pred       ckpt_path=PATH [split=val] [index=N]       6 cameras (pred bright, GT dim) + BEV
#   attention  ckpt_path=PATH [index=N] [agent=K]         top-4 motion-map cross-attention of an agent
#   modes      ckpt_path=PATH [split=val] [num_samples=N] endpoints of each mode query, agent frame
#   scene      [scene=NAME | index=N] [ckpt_path=PATH] [format=mp4|gif] [fps=2]   a scene as a video
# With a checkpoint, data.num_history_frames / num_future_steps follow the checkpoint's model;
# give data.image_size as it was trained.
defaults:
  - paths: default
  - data: synthetic
  - hydra: tool
  - _self_

task_name: viz
what: sample
split: val
index: 0
indices: null            # sample: several indices in one process, e.g. [0,1,2]; out must then hold %d
token: null
out: null                # default: viz/<what>_<sample token or scene>.<png|mp4|gif> in the current directory
ckpt_path: null          # required by pred, attention and modes; optional for scene

postprocess:             # the checkpoint's post-processing; a value set here replaces its own (null keeps it)
  max_agents: null
  max_map_elements: null
  nms_radius_m: null      # m: > 0 drops a box within this of a higher-scored box of its class; 0 = off
  nms_class_agnostic: null  # true: the NMS compares boxes of every class, not only of one
  heading_from_velocity_mps: null  # m/s: a box moving at least this fast takes its heading from its velocity

score_threshold: 0.3     # predictions drawn (and used by modes) from this score
agent: null              # attention: rank of the prediction by score (0 = best, the default)
top_k: 4                 # attention: map elements highlighted
num_samples: 8           # modes: samples of the split pooled
modes_range_m: 40.0      # modes: half-width of each panel (metres)
modes_heading: true      # modes: rotate endpoints into the agent's heading (x forward)
scene: null              # scene: scene name (default: the scene of sample `index`)
format: mp4              # scene: mp4 | gif
fps: 2
cam_width_px: 480
