# Fine-tuning the demo's synthetic-world weights on a few real KITTI frames:
# the shared real sample's eight frames (one street) train, same-frame pairs
# (the sample has no poses) and the demo's protocol (yaw +-0.5 rad, +-3 m).
# Nothing validates or tests here: every other frame of that street is the
# same place, so score the weights on frames of other places. The network is
# configs/synthetic.yaml's, so the weights fit; InitWeights loads them before
# the first step.
#   deepi2p fit --config configs/kitti_sample_finetune.yaml \
#     --trainer.callbacks.init_args.checkpoint runs/synthetic/csv/version_0/checkpoints/final.ckpt
#   deepi2p evaluate --ckpt_path runs/kitti_sample_finetune/csv/version_0/checkpoints/last.ckpt \
#     --data.init_args.root ../shared/data/kitti_real_dev --data.init_args.test_sequences '[14,15,16,17,18,19,20]'
# (benchmarks/RESULTS.md, "Synthetic to real")
seed_everything: 0
trainer:
  max_epochs: 150
  accelerator: cpu
  devices: 1
  precision: bf16-mixed
  log_every_n_steps: 10
  # validation on the training frames: the fit's progress; nothing is chosen on it
  check_val_every_n_epoch: 50
  default_root_dir: runs/kitti_sample_finetune
  num_sanity_val_steps: 0
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs/kitti_sample_finetune
        name: csv
  callbacks:
    - class_path: deepi2p.callbacks.ModelCheckpoint
      init_args:
        save_last: true
        filename: step-{step}
    - class_path: deepi2p.callbacks.RunProgressBar
    # last, so that --trainer.callbacks.init_args.checkpoint names its weights
    - class_path: deepi2p.callbacks.InitWeights
      init_args:
        checkpoint: runs/synthetic/csv/version_0/checkpoints/final.ckpt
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
      - class_path: deepi2p.solvers.Reclassified
        init_args:
          solver:
            class_path: deepi2p.solvers.InverseProjectionSolver
            init_args:
              dof: 2d
              outside_residual: min
              # the min throughout and no dead-zone hypothesis (not the defaults)
              coarse_outside_residual: null
              selection: consensus
              boundary_margin: 0.0
              grid_cells: true
          passes: 1
          radius: 2.0
      - class_path: deepi2p.solvers.Reclassified
        init_args:
          solver:
            class_path: deepi2p.solvers.GridPnPSolver
          passes: 1
          radius: 2.0
    # a tenth of the demo's rate: the weights are trained, the frames few
    schedule:
      lr: 0.0002
      step_epochs: 50
    solving:
      every_n_epochs: 50
      max_batches: 1
data:
  class_path: deepi2p.datasets.KittiDataModule
  init_args:
    root: ../shared/data/kitti_real_sample
    pairing: same_frame
    cameras: [2]
    train_sequences: ["00"]
    val_sequences: []
    test_sequences: []
    # each scored frame under 8 perturbations (deepi2p evaluate on other places)
    eval_draws: 8
    preprocessing:
      num_points: 4096
      image_size: [64, 256]
      crop_top: 50
      image_scale: 0.25
      num_nodes1: 64
      num_nodes2: 32
    augmentation:
      rotation_range: [0.0, 0.5, 0.0]
      translation_range: [3.0, 0.0, 3.0]
    batch_size: 4
    num_workers: 1
