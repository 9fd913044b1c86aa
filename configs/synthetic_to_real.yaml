# Training for real frames, on configs/synthetic.yaml: the synthetic world
# with KITTI's camera and lidar response and with sidewalk clutter and
# standing traffic (generated into data/synthetic_kitti on first use), and
# photometric augmentation of the training images. On the shared real KITTI
# sample it labels and registers better than the demo recipe, on its own
# synthetic test sequence worse (benchmarks/RESULTS.md, "Synthetic to real").
#   deepi2p fit --config configs/synthetic.yaml --config configs/synthetic_to_real.yaml
trainer:
  default_root_dir: runs/synthetic_to_real
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs/synthetic_to_real
        name: csv
    - class_path: deepi2p.loggers.WandbLogger
      init_args:
        project: deepi2p
        group: synthetic_to_real
        tags: [synthetic, real]
        job_type: train
        save_dir: runs/synthetic_to_real
data:
  init_args:
    root: data/synthetic_kitti
    realism: true
    clutter_density: 0.5
    photometric:
      class_path: deepi2p.datasets.PhotometricAugmentation
