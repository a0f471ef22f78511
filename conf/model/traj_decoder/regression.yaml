# MLP regression of per-step offsets and one score per mode.
# Input: the interactor's motion queries with 2 * embed_dims channels.
name: regression
embed_dims: ${model.embed_dims} # C of the motion queries
num_modes: ${model.num_modes} # K
num_future_steps: ${model.num_future_steps} # T_f
hidden_dims: null        # null: 2 * embed_dims
offset_scale_m: 1.0      # metres per output unit (1.0: raw metres)
velocity_prior: false    # true: offsets are residuals from the det head's constant-velocity path
step_s: 0.5              # seconds between future steps (2 Hz), for velocity_prior
velocity_input: false    # true: the MLPs also read the det head's velocity (vx, vy, speed) / 5 m/s
agent_frame: false       # true: offsets (and velocity features) in each agent's frame, x along its predicted velocity (or box yaw when slower than frame_min_speed_mps)
frame_min_speed_mps: 1.0 # m/s: with agent_frame, a slower agent's frame follows its box yaw
anchors_m: null          # K endpoint anchors (the motion loss's loss.motion.anchors_m): each mode's MLPs also read its anchor relative to the constant-velocity endpoint (needs velocity_input)
