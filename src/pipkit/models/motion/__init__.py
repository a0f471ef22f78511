"""Interact + Predict: the Motion Interactor, map encoders, map filters, trajectory decoders."""
