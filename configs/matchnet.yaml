# Table 1's 2D3D-MatchNet baseline (Feng et al.): OpenCV corners in the image,
# ISS keypoints in the cloud, a two-branch descriptor network (image patches,
# point patches) trained with a triplet loss, mutual nearest-neighbour matches
# and RANSAC EPnP. Overlay on the protocol's config:
#   deepi2p fit --config configs/synthetic_paper.yaml --config configs/matchnet.yaml
# Trained and scored without the yaw perturbation, as the original (its
# descriptors are not rotation invariant); same world, splits and translations
# as DeepI2P. 12 epochs of 225 steps, validated every second epoch; on a CPU
# shared with another training run, torch on one thread (OMP_NUM_THREADS=1)
# keeps its threads from contending with the other run (benchmarks/RESULTS.md,
# "Table 1: the other families"):
#   OMP_NUM_THREADS=1 deepi2p fit --config configs/synthetic_paper.yaml --config configs/matchnet.yaml
trainer:
  max_epochs: 12
  max_time: "00:01:00:00"
  default_root_dir: runs/matchnet
  check_val_every_n_epoch: 2
  limit_val_batches: 8
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs/matchnet
        name: csv
    - class_path: deepi2p.loggers.WandbLogger
      init_args:
        project: deepi2p
        group: matchnet
        tags: [synthetic, paper-protocol, baseline]
        job_type: train
        save_dir: runs/matchnet
  # the protocol's callbacks but the figures (DeepI2P's classification and solver figures)
  callbacks:
    - class_path: deepi2p.callbacks.ModelCheckpoint
      init_args:
        # one checkpoint per epoch (225 steps), all kept: the learning curve
        every_n_train_steps: 225
        save_last: true
        save_top_k: -1
        filename: step-{step}
    - class_path: deepi2p.callbacks.RunProgressBar
model:
  class_path: deepi2p.models.MatchNet2D3D
  init_args:
    descriptors:
      dim: 64
      patch_size: 16
      image_channels: [32, 64, 128]
      point_channels: [64, 128, 256]
      neighbors: 32
      patch_radius: 2.0
    keypoints:
      salient_radius: 1.0
      non_max_radius: 1.0
      max_3d: 256
      detector: gftt
      max_2d: 512
    triplets:
      margin: 0.5
      negative_temperature: 0.1
      random_negatives: 64
    # RANSAC EPnP on the matches (also what replaces the base config's solvers)
    solvers:
      - class_path: deepi2p.solvers.MatchPnPSolver
        init_args:
          threshold_px: 3.0
          iterations: 2000
    # every validation pair solved (a pair's keypoints, descriptors and RANSAC are cheap)
    solving:
      max_batches: null
    schedule:
      lr: 0.001
      step_epochs: 4
data:
  init_args:
    augmentation:
      rotation_range: [0.0, 0.0, 0.0]
