# DeepI2P on KITTI Odometry, the paper's settings (Sec. 6, supplementary C.1):
# 160 x 512 crops of the 0.5-scaled left colour camera, 20480 points with
# intensity, pairs within 10 m, random yaw in [-pi, pi]; sequences 00-07 train,
# 08 validates (the checkpoints below are chosen on it; the paper trains on
# 00-08), 09-10 test. Point --data.root at the folder holding sequences/ and poses/.
#   deepi2p fit --config configs/kitti.yaml --data.root /data/kitti/odometry
seed_everything: 0
trainer:
  max_epochs: 100
  accelerator: auto
  devices: auto
  precision: 32
  default_root_dir: runs/kitti
  logger:
    - class_path: deepi2p.loggers.WandbLogger
      init_args:
        project: deepi2p
        group: kitti
        tags: [kitti, deepi2p]
        job_type: train
        save_dir: runs/kitti
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs/kitti
        name: csv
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
        every_n_train_steps: 1000
        save_last: true
        filename: step-{step}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
    - class_path: deepi2p.callbacks.FigureCallback
model:
  class_path: deepi2p.models.DeepI2P
  init_args:
    point_encoder:
      class_path: deepi2p.models.SONetEncoder
      init_args:
        in_features: 1
        k: 16
    image_encoder:
      class_path: deepi2p.models.ResNetEncoder
      init_args:
        arch: resnet34
        pretrained: true
    fusion:
      class_path: deepi2p.models.AttentionFusion
    decoder:
      class_path: deepi2p.models.Decoder
      init_args:
        k_interp: 16
    solvers:
      # the solver's defaults, the label-noise-robust variant: continuous
      # outside residual (the paper's in the coarse search, which converges
      # faster), inits chosen by the Eq. 8 label count, and a second
      # hypothesis that ignores disagreements within 2 m of the frustum's side
      # faces, chosen by a graded label count; it tolerates random and
      # boundary label flips that break the paper's cost (benchmarks/RESULTS.md,
      # "The configs' default")
      - class_path: deepi2p.solvers.InverseProjectionSolver
        init_args:
          dof: 2d
      # the same on the grid head's labels (each point labelled inside held to
      # its 32 px cell), logged beside it: on trained labels it registers more
      # pairs than the frustum labels, and it tolerates cells moved to a
      # neighbour (benchmarks/RESULTS.md, "Grid-cell variants under label noise")
      - class_path: deepi2p.solvers.InverseProjectionSolver
        init_args:
          grid_cells: true
      - class_path: deepi2p.solvers.GridPnPSolver
    # the paper's per-point heads; 64 puts a pair context in a head, which
    # labels better on the synthetic demo, untried on real data
    # (benchmarks/RESULTS.md, "Pair-context heads"; README "Swapping components")
    frustum_context: 0
    grid_context: 0
    loss:
      frustum: focal
    schedule:
      lr: 0.001
      step_epochs: 20
      decay: 0.5
      min_lr: 1.0e-05
    solving:
      every_n_epochs: 1
      max_batches: 20
data:
  class_path: deepi2p.datasets.KittiDataModule
  init_args:
    root: data/kitti
    pairing: nearby
    max_translation: 10.0
    preprocessing:
      num_points: 20480
      image_size: [160, 512]
      crop_top: 50
      image_scale: 0.5
      num_nodes1: 128
      num_nodes2: 64
    augmentation:
      # the paper's: yaw uniform in [-pi, pi]; the translation by pairing
      # (translation_range null): a nearby pair's own offset, none added;
      # same_frame pairs +-10 m along camera x and z
      rotation_range: [0.0, 3.141592653589793, 0.0]
    batch_size: 8
    num_workers: 8
