# The depth baseline trained as MonoDepth2 trains, without depth: from the
# neighbouring frames (one before, one after) and their poses, by the
# photometric error of the warped views, with auto-masking and edge-aware
# smoothness. Overlay after configs/monodepth.yaml:
#   deepi2p fit --config configs/synthetic_paper.yaml --config configs/monodepth.yaml \
#     --config configs/monodepth_self_supervised.yaml
# The depth maps are read for the validation and test depth errors only.
model:
  init_args:
    supervised_weight: 0.0
    photometric_weight: 1.0
    smoothness_weight: 0.001
data:
  init_args:
    context_offsets: [-1, 1]
