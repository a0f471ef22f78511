"""Query-based heads on the BEV: the ``detr`` det_head (with its ``det_query_init`` and ``det_velocity``
parts) and the ``maptr`` map_head.

Importing this package registers them (``pipkit.registry``).
"""

from pipkit.models.heads.det import DETRDetHead
from pipkit.models.heads.map import MapDecoderLayer, MapTRHead

__all__ = ["DETRDetHead", "MapDecoderLayer", "MapTRHead"]
