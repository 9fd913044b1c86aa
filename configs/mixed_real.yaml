# The mixed recipe: the winding world (configs/synthetic_winding.yaml) and the
# shared real KITTI frames in one training, on configs/synthetic_paper.yaml
# (the paper's protocol, the demo's network). Starts from the winding world's
# weights (InitWeights; train them first with `deepi2p fit --config
# configs/synthetic_paper.yaml --config configs/synthetic_winding.yaml`), then
# draws half of every epoch from the real frames, every real place alike,
# half from the world; real and synthetic pairs are mirrored half the time and
# photometrically augmented (benchmarks/RESULTS.md, "Real frames in training").
#   deepi2p fit --config configs/synthetic_paper.yaml --config configs/mixed_real.yaml
trainer:
  max_epochs: 8
  max_time: null
  check_val_every_n_epoch: 8
  default_root_dir: runs/mixed_real
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs/mixed_real
        name: csv
    - class_path: deepi2p.loggers.WandbLogger
      init_args:
        project: deepi2p
        group: mixed_real
        tags: [synthetic, real, paper-protocol, winding]
        job_type: train
        save_dir: runs/mixed_real
  callbacks:
    - class_path: deepi2p.callbacks.ModelCheckpoint
      init_args:
        save_last: true
        filename: step-{step}
    - class_path: deepi2p.callbacks.RunProgressBar
    # last, so that --trainer.callbacks.init_args.checkpoint names its weights
    - class_path: deepi2p.callbacks.InitWeights
      init_args:
        checkpoint: runs/synthetic_winding/csv/version_0/checkpoints/last.ckpt
model:
  init_args:
    schedule:
      lr: 0.0005
      step_epochs: 4
    solving:
      every_n_epochs: 8
      max_batches: 1
data:
  class_path: deepi2p.datasets.MixedDataModule
  init_args:
    # the world's share, then the real parts' by their places (20, 1, 1)
    shares: [0.5, 0.4545, 0.0227, 0.0227]
    weigh: place
    epoch_size: 896
    batch_size: 8
    num_workers: 1
    photometric:
      class_path: deepi2p.datasets.PhotometricAugmentation
    parts:
      - class_path: deepi2p.datasets.SyntheticDataModule
        init_args:
          root: data/synthetic_winding
          layout: winding
          num_sequences: 8
          frames: 150
          world_seed: 1
          pairing: same_frame
          preprocessing: &preprocessing
            num_points: 4096
            image_size: [64, 256]
            crop_top: 50
            image_scale: 0.25
            num_nodes1: 64
            num_nodes2: 32
            image_cache_mb: 256
          augmentation: &augmentation
            rotation_range: [0.0, 3.141592653589793, 0.0]
            translation_range: [10.0, 0.0, 10.0]
            mirror: 0.5
      - class_path: deepi2p.datasets.KittiDataModule
        init_args:
          root: ../shared/data/kitti_real_dev
          places: {"06": "01"}
          train_sequences: [00, 01, 02, 03, 04, 05, 06, 07, 08, 09, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20]
          val_sequences: []
          test_sequences: []
          pairing: same_frame
          cameras: [2]
          preprocessing: *preprocessing
          augmentation: *augmentation
      - class_path: deepi2p.datasets.KittiDataModule
        init_args:
          root: ../shared/data/kitti_real_sample
          train_sequences: ["00"]
          val_sequences: []
          test_sequences: []
          pairing: same_frame
          cameras: [2]
          preprocessing: *preprocessing
          augmentation: *augmentation
      - class_path: deepi2p.datasets.KittiRawDataModule
        init_args:
          root: ../shared/data/kitti_raw_drive
          train_sequences: [2011_09_26_drive_0009_sync]
          val_sequences: []
          test_sequences: []
          pairing: same_frame
          cameras: [2]
          preprocessing: *preprocessing
          augmentation: *augmentation
