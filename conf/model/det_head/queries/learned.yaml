# Learned queries (BEVFormer / ViP3D): N_A learned embeddings and reference points.
name: learned
num_aux_queries: 0  # N_aux one-to-many auxiliary queries (H-DETR's hybrid matching; training only); 0 = off
aux_repeat: 6       # the loss matches them to each sample's GT repeated this often (H-DETR: 6)
