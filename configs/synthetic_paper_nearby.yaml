# The paper's own KITTI pairing on configs/synthetic_paper.yaml: each scan is
# paired with the image of a frame whose camera lies within 10 m of it (and at
# most 40 frames away), from the left or the right colour camera, the frames'
# own offset being the translation (no random shift on top), yaw +-pi. The
# scan then sees other surfaces than the camera (occlusion). Both cameras
# double the pairs of an epoch, so 12 epochs of 450 steps are the same-frame
# model's 5400 steps, with the same network, rate and schedule (halved every
# 1800 steps). The world needs camera 3's images: generated with them on first
# use, or `deepi2p synth --out data/synthetic_paper --overwrite --cameras 2 3
# --sequences 14 --frames 150 --seed 1` (camera 2's images and the scans come
# out the same bytes).
#   deepi2p fit --config configs/synthetic_paper.yaml --config configs/synthetic_paper_nearby.yaml
trainer:
  max_epochs: 12
  check_val_every_n_epoch: 1
  default_root_dir: runs/synthetic_paper_nearby
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs/synthetic_paper_nearby
        name: csv
    - class_path: deepi2p.loggers.WandbLogger
      init_args:
        project: deepi2p
        group: synthetic_paper_nearby
        tags: [synthetic, paper-protocol, nearby]
        job_type: train
        save_dir: runs/synthetic_paper_nearby
  callbacks:
    - class_path: deepi2p.callbacks.ModelCheckpoint
      init_args:
        # one checkpoint per epoch (450 steps), all kept: the learning curve
        every_n_train_steps: 450
        save_last: true
        save_top_k: -1
        filename: step-{step}
    - class_path: deepi2p.callbacks.FigureCallback
    - class_path: deepi2p.callbacks.RunProgressBar
model:
  init_args:
    schedule:
      step_epochs: 4
data:
  init_args:
    pairing: nearby
    cameras: [2, 3]
    max_translation: 10.0
    max_frame_gap: 40
    augmentation:
      translation_range: [0.0, 0.0, 0.0]
