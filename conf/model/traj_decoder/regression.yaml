name: regression
num_modes: ${model.num_modes}
num_future_steps: ${model.num_future_steps}
