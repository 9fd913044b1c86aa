# DeepI2P on KITTI raw drives, read in place as the raw release distributes
# them (docs/data.md, "KITTI raw drives"): ROOT holds the date folders
# (ROOT/2011_09_26/calib_*.txt, ROOT/2011_09_26/2011_09_26_drive_0009_sync/).
# The network is the shipped weights' (configs/synthetic_paper.yaml's small
# CPU network), so they score here as they are (their file in a checkout;
# an install's: python -c "from deepi2p.build import SHIPPED_WEIGHTS; print(SHIPPED_WEIGHTS)"):
#   deepi2p evaluate --config configs/kitti_raw.yaml --data.init_args.root ROOT \
#     --ckpt_path deepi2p/weights/deepi2p_synthetic_kitti.ckpt
# The splits name drives: the raw drives of odometry sequences 00-07 train,
# 08's validates and chooses checkpoints, and the test split is
# 2011_09_26_drive_0009_sync (a city drive in no odometry sequence, the
# project's real drive ../shared/data/kitti_raw_drive). Give your own on the
# command line: --data.init_args.test_sequences '[2011_09_30_drive_0033_sync]'.
#   deepi2p fit --config configs/kitti_raw.yaml --data.init_args.root ROOT
seed_everything: 0
trainer:
  max_epochs: 24
  accelerator: auto
  devices: 1
  # bf16 on a CPU with native bf16, float32 elsewhere (trainer.bf16_fallback)
  precision: bf16-mixed
  log_every_n_steps: 20
  limit_val_batches: 8
  default_root_dir: runs/kitti_raw
  num_sanity_val_steps: 0
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs/kitti_raw
        name: csv
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val/success
        mode: max
        every_n_epochs: 1
        filename: best-{epoch}-{step}
    - class_path: deepi2p.callbacks.ModelCheckpoint
      init_args:
        every_n_train_steps: 1000
        save_last: true
        filename: step-{step}
    - class_path: deepi2p.callbacks.RunProgressBar
model:
  class_path: deepi2p.models.DeepI2P
  init_args:
    point_encoder:
      class_path: deepi2p.models.SONetEncoder
      init_args:
        channels: [32, 64, 128]
    image_encoder:
      class_path: deepi2p.models.ResNetEncoder
      init_args:
        arch: resnet10
        pretrained: false
        channels: [64, 128, 128]
    fusion:
      class_path: deepi2p.models.AttentionFusion
      init_args:
        hidden: 64
    decoder:
      class_path: deepi2p.models.Decoder
      init_args:
        channels: [128, 64, 64]
    frustum_context: 64
    grid_context: 64
    solvers:
      # the shipped weights' configured 2D solver (grid cells, min outside, consensus)
      - class_path: deepi2p.solvers.InverseProjectionSolver
        init_args:
          dof: 2d
          outside_residual: min
          coarse_outside_residual: null
          selection: consensus
          boundary_margin: 0.0
          grid_cells: true
    schedule:
      lr: 0.002
      step_epochs: 8
    solving:
      every_n_epochs: 1
      max_batches: 4
data:
  class_path: deepi2p.datasets.KittiRawDataModule
  init_args:
    root: data/kitti_raw
    train_sequences:
      - 2011_10_03_drive_0027_sync  # odometry 00
      - 2011_10_03_drive_0042_sync  # 01
      - 2011_10_03_drive_0034_sync  # 02
      - 2011_09_26_drive_0067_sync  # 03
      - 2011_09_30_drive_0016_sync  # 04
      - 2011_09_30_drive_0018_sync  # 05
      - 2011_09_30_drive_0020_sync  # 06
      - 2011_09_30_drive_0027_sync  # 07
    val_sequences: [2011_09_30_drive_0028_sync]  # 08
    test_sequences: [2011_09_26_drive_0009_sync]
    # the paper's KITTI pairing (a scan within 10 m and 40 frames of the
    # image's frame, camera 2 or 3); same_frame: CorrI2P's
    pairing: nearby
    cameras: [2, 3]
    preprocessing:
      num_points: 4096
      image_size: [64, 256]
      crop_top: 50
      image_scale: 0.25
      num_nodes1: 64
      num_nodes2: 32
    augmentation:
      # yaw uniform in [-pi, pi]; the translation by pairing (nearby: the
      # frames' own offset, same_frame: +-10 m along camera x and z)
      rotation_range: [0.0, 3.141592653589793, 0.0]
    batch_size: 8
    num_workers: 1
