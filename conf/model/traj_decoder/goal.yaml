# TNT / DenseTNT-style goal decoder (pipkit.models.motion.decoders.goal): score goal candidates
# (a grid around each agent + points of the map polylines it attends to), pick K with a distance
# NMS, complete a trajectory to each goal. Own loss terms: goal_cls, goal_reg, goal_traj
# (default weights 0.5 / 0.2 / 0.2; override with loss.weights.<term>).
name: goal
embed_dims: ${model.embed_dims} # C of the motion queries
num_modes: ${model.num_modes} # K
num_future_steps: ${model.num_future_steps} # T_f
grid_extent_m: 160.0          # side of the candidate square around the agent (15 m/s x 6 s fits)
grid_step_m: 4.0              # grid spacing; the per-candidate offset refines within a cell
use_map_candidates: true      # add the kept map instances' points as candidates
map_samples_per_segment: 1    # points per polyline segment (1 = vertices only; 2 adds midpoints)
nms_radius_m: 3.0             # a selected goal suppresses candidates closer than this
hidden_dims: null             # null: embed_dims
num_freqs: 6                  # Fourier frequencies of the position encodings
