# Table 1's depth baselines (the paper's "MonoDepth2 + GT-ICP" and "MonoDepth2 +
# USIP", ISS + FPFH standing in for USIP): a depth network on the image,
# supervised by the synthetic world's ray-cast depth, its depth back-projected
# and registered to the lidar cloud. Overlay on the protocol's config:
#   deepi2p fit --config configs/synthetic_paper.yaml --config configs/monodepth.yaml
# (the world needs its depth maps: `deepi2p synth --depth`, which the data
# module runs on first use). Same data, splits and perturbations as DeepI2P.
trainer:
  max_epochs: 16
  max_time: "00:01:00:00"
  check_val_every_n_epoch: 2
  limit_val_batches: 8
  callbacks:
    - class_path: deepi2p.callbacks.ModelCheckpoint
      init_args:
        every_n_train_steps: 450
        save_last: true
        save_top_k: -1
        filename: step-{step}
    - class_path: deepi2p.callbacks.RunProgressBar
model:
  class_path: deepi2p.models.MonoDepthRegistration
  init_args:
    depth_net:
      class_path: deepi2p.models.DepthNet
      init_args:
        arch: resnet10
        pretrained: false
        min_depth: 0.5
        max_depth: 120.0
    registrations:
      - class_path: deepi2p.solvers.GroundTruthICP
      - class_path: deepi2p.solvers.FeatureRANSAC
    # the validation solves of 16 pairs every second epoch (FPFH RANSAC is slow)
    solving:
      max_batches: 2
    schedule:
      lr: 0.001
      step_epochs: 6
data:
  init_args:
    depth: true
