# Queries on the top-k peaks of a BEV class heatmap (TransFusion / CenterPoint-style), trained by
# the loss term det_heatmap.
name: heatmap
nms_kernel: 3             # max-pool window (odd) of the peak selection; 1 = no NMS
upsample: 1               # the heatmap lives on the BEV upsampled this many times (bilinear; finer start cells)
peak_mode: per_class      # per_class (NMS per class; a cell may give a query per class) | class_agnostic (NMS on the max over classes)
peak_score: peak_class    # the post-processing fuses each class probability with the peak class's heatmap probability (peak_class) or with that class's own at the query's cell (every_class)
num_aux_queries: 0        # N_aux one-to-many auxiliary queries (H-DETR's hybrid matching; training only); 0 = off
aux_repeat: 6             # the loss matches them to each sample's GT repeated this often (H-DETR: 6)
aux_peak_mode: per_class  # the peak_mode that picks the auxiliary queries' peaks
