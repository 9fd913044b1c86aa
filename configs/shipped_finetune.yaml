# Fine-tuning the shipped weights (deepi2p/weights/deepi2p_synthetic_kitti.ckpt) on real
# KITTI frames, on configs/synthetic_paper.yaml (the same network and the
# paper's protocol: yaw +-pi, +-10 m, same-frame pairs, as KITTI-layout folders
# without poses have). InitWeights loads the shipped weights (`shipped`: the
# installed package's file, from any directory) before the first step; a
# tenth of the recipe's learning rate (the shipped file's own last training:
# this overlay, from the plain recipe's weights, on the 80 shared real
# frames). Name the training sequences of your folder;
# nothing is chosen here (the last checkpoint is kept), so nothing validates
# by default, and a validation or test sequence must be a place of its own
# (`places` declares sequences that show one place).
#   deepi2p fit --config configs/synthetic_paper.yaml --config configs/shipped_finetune.yaml \
#     --data.init_args.root ROOT --data.init_args.train_sequences '[00,01]'
trainer:
  max_epochs: 60
  max_time: null
  limit_val_batches: 1.0
  check_val_every_n_epoch: 30
  log_every_n_steps: 5
  default_root_dir: runs/shipped_finetune
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs/shipped_finetune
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
        checkpoint: shipped
model:
  init_args:
    schedule:
      lr: 0.0002
      step_epochs: 30
    solving:
      every_n_epochs: 30
      max_batches: 1
data:
  class_path: deepi2p.datasets.KittiDataModule
  # the synthetic config's preprocessing, augmentation and loading: the weights' own
  prior_init_args: keep
  init_args:
    root: ../shared/data/kitti_real_sample
    pairing: same_frame
    cameras: [2]
    train_sequences: ["00"]
    val_sequences: []
    test_sequences: []
    eval_draws: 4
    photometric:
      class_path: deepi2p.datasets.PhotometricAugmentation
