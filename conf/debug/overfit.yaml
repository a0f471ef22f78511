# @package _global_
# Overfit a handful of batches: the loss must go to ~0 if the model can learn at all.
trainer:
  max_epochs: 50
  overfit_batches: 2
  check_val_every_n_epoch: 10
data:
  photometric_aug: false
