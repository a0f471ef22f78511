"""Query-based heads on the BEV: the ``detr`` det_head and the ``maptr`` map_head.

Importing this package registers both (``pipkit.registry``).
"""

from pipkit.models.heads.det import DETRDetHead
from pipkit.models.heads.map import MapDecoderLayer, MapTRHead

__all__ = ["DETRDetHead", "MapDecoderLayer", "MapTRHead"]
