# Each box's velocity is its own regression (BEVFormer).
name: none
