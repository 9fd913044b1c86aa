# The recipe of the synthetic-only weights shipped before (6ee14ca), on
# configs/synthetic_paper.yaml (the paper's protocol: yaw +-pi, +-10 m,
# same-frame pairs, the demo's network): the KITTI-like world (KITTI's camera
# and lidar response, sidewalk clutter, standing traffic; generated into
# data/synthetic_paper_kitti on first use) and photometric augmentation of
# the training images, 12 epochs with the rate halved every 4.
#   deepi2p fit --config configs/synthetic_paper.yaml --config configs/synthetic_paper_to_real.yaml
trainer:
  max_epochs: 12
  default_root_dir: runs/synthetic_paper_to_real
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs/synthetic_paper_to_real
        name: csv
    - class_path: deepi2p.loggers.WandbLogger
      init_args:
        project: deepi2p
        group: synthetic_paper_to_real
        tags: [synthetic, paper-protocol, real]
        job_type: train
        save_dir: runs/synthetic_paper_to_real
model:
  init_args:
    schedule:
      step_epochs: 4
data:
  init_args:
    root: data/synthetic_paper_kitti
    realism: true
    clutter_density: 0.5
    photometric:
      class_path: deepi2p.datasets.PhotometricAugmentation
