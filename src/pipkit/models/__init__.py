"""The PIP model: backbones, BEV encoders, heads, the Motion Interactor and decoders."""
