"""BEV encoders (registered under ``bev_encoder``) and the BEV grid helpers they share."""

from pipkit.models.bev.bevformer import BEVFormerEncoder
from pipkit.models.bev.grid import (
    bev_cell_centers,
    bev_reference_points,
    cur_from_prev_poses,
    ego_xy_to_cell,
    ego_xy_to_grid,
    pillar_points,
    project_to_images,
    warp_bev,
)

__all__ = [
    "BEVFormerEncoder",
    "bev_cell_centers",
    "bev_reference_points",
    "cur_from_prev_poses",
    "ego_xy_to_cell",
    "ego_xy_to_grid",
    "pillar_points",
    "project_to_images",
    "warp_bev",
]
