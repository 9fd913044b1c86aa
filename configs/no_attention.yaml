# Table 2 "noAtten.": every node gets the global image feature instead of the
# attention-weighted one. Overlay: --config configs/kitti.yaml --config configs/no_attention.yaml
model:
  init_args:
    fusion: deepi2p.models.NoFusion
