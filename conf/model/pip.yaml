# The PIP model: Perceive (backbone -> BEV -> det + map heads), Interact (Motion Interactor),
# Predict (trajectory decoder). Each sub-group names a registry entry; swap one with e.g.
#   model/traj_decoder=goal   or   model/bev_encoder=lss
defaults:
  - backbone: resnet18
  - bev_encoder: bevformer
  - det_head: detr
  - map_head: maptr
  - map_encoder: vectornet
  - map_filter: score_distance
  - traj_decoder: regression
  - _self_

embed_dims: 256          # C, shared by the queries
num_agent_queries: 300   # N_A
num_modes: 6             # K (= N_mode)
num_future_steps: ${data.num_future_steps}   # T_f
num_history_frames: ${data.num_history_frames} # T_h, from the data
history_stride: ${data.history_stride}       # recorded: predicting from a checkpoint checks the data against it
num_cameras: 6           # N_v
map_range_m: ${data.map_range_m} # the map heads' range, from the data
num_heads: 8            # attention heads of the Motion Interactor
agent_wise_normalization: true   # PE input p_M - p_A; with map_source=gt also VectorNet's input, per agent, in its frame (table: pipkit.models.motion.interactor)
motion_map_interaction: true # the motion-map cross-attention (false: the paper's "w/o interaction" row)
interaction_pe: true    # the interaction positional encoding of p_M - p_A (false: the "interaction" row)
map_source: predicted    # predicted | gt (the HD-map row of the paper's Table 2: the GT map, normalized and filtered per agent, into VectorNet)
