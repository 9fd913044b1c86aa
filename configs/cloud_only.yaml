# The cloud-only baseline of a recipe: the network is given black images in
# training and test, so its labels come from the cloud alone; what the full
# model scores above it is what it reads from the image
# (benchmarks/RESULTS.md, "What the network reads").
#   deepi2p fit --config configs/synthetic_paper.yaml --config configs/synthetic_winding.yaml --config configs/cloud_only.yaml
trainer:
  default_root_dir: runs/cloud_only
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs/cloud_only
        name: csv
    - class_path: deepi2p.loggers.WandbLogger
      init_args:
        project: deepi2p
        group: cloud_only
        tags: [synthetic, cloud-only]
        job_type: train
        save_dir: runs/cloud_only
model:
  init_args:
    image_encoder:
      init_args:
        blank_input: true
