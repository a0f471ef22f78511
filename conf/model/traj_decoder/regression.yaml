# MLP regression of per-step offsets and one score per mode.
# Input: the interactor's motion queries with 2 * embed_dims channels.
name: regression
embed_dims: ${model.embed_dims}
num_modes: ${model.num_modes}
num_future_steps: ${model.num_future_steps}
hidden_dims: null        # null: 2 * embed_dims
