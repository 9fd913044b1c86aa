# Supplementary C.2 baseline: regress the pose directly from the global image
# and point features (same encoders). Overlay on any config.
model:
  class_path: deepi2p.models.DirectRegression
  # keep the encoders of the base config
  prior_init_args: keep
  init_args:
    hidden: [512, 256]
    rotation_weight: 1.0
