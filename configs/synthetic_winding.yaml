# The paper's protocol (configs/synthetic_paper.yaml) on a world whose cloud
# cannot give the camera's heading away: one winding street of every heading,
# driven in either lane, both sides alike, the rig pitched with the road's
# grade (deepi2p synth --layout winding, generated into data/synthetic_winding
# on first use); half the training pairs mirrored (image flipped left-right,
# cloud mirrored about the camera's vertical plane) and every training cloud
# tilted by up to 5 deg about the camera's x and z axes (the lidar's axis,
# which KITTI's mount holds 0.6 deg from the camera's, would tell the
# heading), so that which way along the street the camera looks must be read
# from the image (benchmarks/RESULTS.md, "What the network reads").
#   deepi2p fit --config configs/synthetic_paper.yaml --config configs/synthetic_winding.yaml
trainer:
  default_root_dir: runs/synthetic_winding
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs/synthetic_winding
        name: csv
    - class_path: deepi2p.loggers.WandbLogger
      init_args:
        project: deepi2p
        group: synthetic_winding
        tags: [synthetic, paper-protocol, winding]
        job_type: train
        save_dir: runs/synthetic_winding
data:
  init_args:
    root: data/synthetic_winding
    layout: winding
    # 00-05 train, 06 validates, 07 tests
    num_sequences: 8
    augmentation:
      rotation_range: [0.0, 3.141592653589793, 0.0]
      translation_range: [10.0, 0.0, 10.0]
      mirror: 0.5
      tilt: 5.0
