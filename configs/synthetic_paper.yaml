# The paper's protocol on the synthetic street world: yaw uniform in [-pi, pi]
# and +-10 m along camera x and z (CorrI2P's same-frame pairing), on a world of
# 14 independent street grids (12 train, 1 val, 1 test; generated on first use
# into data/synthetic_paper), with the demo's small network, trained on a CPU
# (benchmarks/RESULTS.md, "The paper's protocol on the synthetic world");
# `deepi2p demo --config configs/synthetic_paper.yaml` trains, saves
# final.ckpt and scores the test sequence. The paper's nearby pairing (a scan
# within 10 m of the image's frame, whose offset is then the translation) is
# scored on the same test sequence with `--data.init_args.pairing nearby
# --data.init_args.augmentation.translation_range [0,0,0]`
# (benchmarks/bench_paper_protocol.py scores both pairings).
seed_everything: 0
trainer:
  max_epochs: 24
  # a hard stop at 2 hours, whatever the CPU
  max_time: "00:02:00:00"
  accelerator: cpu
  devices: 1
  # bf16 on a CPU with native bf16, float32 elsewhere (trainer.bf16_fallback)
  precision: bf16-mixed
  log_every_n_steps: 20
  # 64 validation pairs for the frustum metrics, 32 of them solved
  limit_val_batches: 8
  check_val_every_n_epoch: 2
  default_root_dir: runs/synthetic_paper
  num_sanity_val_steps: 0
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs/synthetic_paper
        name: csv
    - class_path: deepi2p.loggers.WandbLogger
      init_args:
        project: deepi2p
        group: synthetic_paper
        tags: [synthetic, paper-protocol]
        job_type: train
        save_dir: runs/synthetic_paper
  callbacks:
    - class_path: deepi2p.callbacks.ModelCheckpoint
      init_args:
        # one checkpoint per epoch (225 steps), all kept: the learning curve
        every_n_train_steps: 225
        save_last: true
        save_top_k: -1
        filename: step-{step}
    - class_path: deepi2p.callbacks.FigureCallback
    # Lightning's bar with the whole run's progress and ETA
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
      # the configured 2D solver of the demo (grid cells, min outside, consensus)
      - class_path: deepi2p.solvers.InverseProjectionSolver
        init_args:
          dof: 2d
          outside_residual: min
          # the min throughout and no dead-zone hypothesis (not the defaults)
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
  class_path: deepi2p.datasets.SyntheticDataModule
  init_args:
    root: data/synthetic_paper
    num_sequences: 14
    frames: 150
    world_seed: 1
    pairing: same_frame
    preprocessing:
      num_points: 4096
      image_size: [64, 256]
      crop_top: 50
      image_scale: 0.25
      num_nodes1: 64
      num_nodes2: 32
      # each image decoded once per loader worker (the 1800 training images fit in the cache; the PNG
      # decode is a large part of a sample's time: benchmarks/RESULTS.md, "Datasets and loading")
      image_cache_mb: 256
    augmentation:
      rotation_range: [0.0, 3.141592653589793, 0.0]
      translation_range: [10.0, 0.0, 10.0]
    batch_size: 8
    num_workers: 1
