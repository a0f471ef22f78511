# @package _global_
# A few batches per epoch, for a quick real run.
trainer:
  max_epochs: 2
  limit_train_batches: 4
  limit_val_batches: 2
