# Training for real frames, on configs/synthetic.yaml: the synthetic world
# with KITTI's camera and lidar response and with sidewalk clutter and
# standing traffic (generated into data/synthetic_kitti on first use), and
# photometric augmentation of the training images. On the shared real KITTI
# sample, three runs: frustum accuracy 95.6-96.7%, inside-class IoU
# 65.9-73.4%, success 18.8-50.0%, against the demo recipe's 94.0-94.9%,
# 56.4-63.7%, 9.4-37.5%; on its own synthetic test sequence 47-83% against
# the demo's 88% (benchmarks/RESULTS.md, "Synthetic to real").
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
