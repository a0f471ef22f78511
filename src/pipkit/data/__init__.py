"""Data: the synthetic nuScenes-format world, the nuScenes index, dataset and datamodule."""
