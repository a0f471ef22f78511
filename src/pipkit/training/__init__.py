"""Training: the LightningModule and callbacks."""
