# HOME-style heatmap decoder (pipkit.models.motion.decoders.heatmap): an endpoint probability
# heatmap per agent, K endpoints by greedy probability coverage, a trajectory completed to each.
# Own loss terms: hm_cls, hm_traj (default weights 0.5 / 0.2; override with loss.weights.<term>).
name: heatmap
embed_dims: ${model.embed_dims} # C of the motion queries
num_modes: ${model.num_modes} # K
num_future_steps: ${model.num_future_steps} # T_f
heatmap_shape: [80, 80]       # H_hm (along x), W_hm (along y) cells
extent_m: [160.0, 160.0]      # metres covered along x, y, centred on the agent (2 m cells)
cover_radius_m: 3.0           # coverage disk of the sampler; the K picks are farther apart than this
target_sigma_m: 2.0           # sigma of the Gaussian around the GT endpoint (hm_cls)
hidden_dims: null             # null: embed_dims (also the rank of the bilinear logits)
num_freqs: 6                  # Fourier frequencies of the position encodings
