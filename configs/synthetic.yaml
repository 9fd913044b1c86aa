# The embedded default: the synthetic street world (generated on first use into
# data/synthetic), a small DeepI2P that trains usefully in minutes on a 2-core
# CPU, and the solvers in validation. `make demo` runs it end to end.
#   deepi2p fit --config configs/synthetic.yaml
# Protocol: CorrI2P's same-frame pairing (image and scan of one frame) with a
# random yaw in [-0.5, 0.5] rad and +-3 m along camera x and z (the paper's
# +-pi / +-10 m: configs/synthetic_paper.yaml), 4096 points, a 64 x 256 crop of
# the 0.25-scaled image.
seed_everything: 0
trainer:
  max_epochs: 44
  accelerator: cpu
  devices: 1
  # bf16 autocast: faster steps on a CPU with native bf16 (AVX512-BF16 /
  # AMX); on a CPU without it (emulated bf16, far slower) `deepi2p fit` and
  # `deepi2p demo` train in 32-true and say so (trainer.bf16_fallback)
  precision: bf16-mixed
  log_every_n_steps: 10
  limit_val_batches: 4
  # validation (with the solvers) every 11th epoch leaves the demo's time to training
  check_val_every_n_epoch: 11
  default_root_dir: runs/synthetic
  num_sanity_val_steps: 0
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs/synthetic
        name: csv
    - class_path: deepi2p.loggers.WandbLogger
      init_args:
        project: deepi2p
        group: synthetic
        tags: [synthetic, demo]
        job_type: train
        save_dir: runs/synthetic
  callbacks:
    # best by the best solver's validation success rate; every_n_epochs
    # matches model.solving.every_n_epochs (the epochs that log val/success)
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val/success
        mode: max
        every_n_epochs: 1
        filename: best-{epoch}-{step}
    # step checkpoints plus last.ckpt: a killed run resumes with
    # --ckpt_path last and loses at most every_n_train_steps steps; deepi2p's
    # ModelCheckpoint also writes last.ckpt at the final step of a finished run
    - class_path: deepi2p.callbacks.ModelCheckpoint
      init_args:
        every_n_train_steps: 50
        save_last: true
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
        # one block per stage: cheaper than ResNet-18, so more steps fit
        # in the demo's minutes (the model is under-trained, not too small)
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
    # a pair context in both heads (each point's decoder features joined with
    # their max and mean over its cloud before the logits; the paper's heads
    # see one point each): more points labelled right, and with them more
    # pairs registered by the solvers below (benchmarks/RESULTS.md,
    # "Trained-model labels", "Pair-context heads")
    frustum_context: 64
    grid_context: 64
    solvers:
      # each solver followed by one pass of: move the cloud into the estimated
      # camera frame, classify it again, solve again (the classifier's errors
      # pull the pose towards the middle of its training perturbations; from
      # nearer, less), which registers more pairs than the solve alone
      # (benchmarks/RESULTS.md, "Re-classification passes"); the pass's solve
      # searches within 2 m of the first pose: as many pairs in less time than
      # a full solve ("Local re-classification solves")
      - class_path: deepi2p.solvers.Reclassified
        init_args:
          # the label-noise-robust variant (benchmarks/RESULTS.md, "Label
          # noise"): continuous outside residual, inits chosen by the Eq. 8
          # label count, and each point labelled inside held to its predicted
          # grid cell (the classifier's second head): more pairs registered
          # than with the paper's cost, on this config's model and on the
          # paper's per-point heads ("Trained-model labels")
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
    schedule:
      lr: 0.002
      step_epochs: 13
    solving:
      every_n_epochs: 1
      max_batches: 2
data:
  class_path: deepi2p.datasets.SyntheticDataModule
  init_args:
    root: data/synthetic
    # 00 and 01 train, 02 validates (and chooses), 03 is the test sequence
    num_sequences: 4
    frames: 150
    pairing: same_frame
    preprocessing:
      num_points: 4096
      image_size: [64, 256]
      crop_top: 50
      image_scale: 0.25
      num_nodes1: 64
      num_nodes2: 32
      # each image decoded once per loader worker (the 300 training images fit in the cache; the PNG
      # decode is a large part of a sample's time: benchmarks/RESULTS.md, "Datasets and loading")
      image_cache_mb: 64
    augmentation:
      # a smaller perturbation than the paper's (yaw +-pi, +-10 m) so that a
      # model trained for minutes on a CPU registers most pairs
      rotation_range: [0.0, 0.5, 0.0]
      translation_range: [3.0, 0.0, 3.0]
    batch_size: 8
    num_workers: 1
