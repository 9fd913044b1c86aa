# The shared real development frames (../shared/data/kitti_real_dev, 21 frames
# of 20 places, no poses: same-frame pairs) and the places they show, as an
# overlay on a KITTI-layout config. Sequences 01 and 06 show one intersection:
# `places` makes them one place, so fit refuses splits that hold them apart.
#   deepi2p fit --config configs/synthetic_paper.yaml --config configs/shipped_finetune.yaml \
#     --config configs/kitti_real_dev.yaml --data.init_args.train_sequences '[00,01,02,03,04,05,06]'
data:
  init_args:
    root: ../shared/data/kitti_real_dev
    places: {"06": "01"}
