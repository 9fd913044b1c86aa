# The grid-classification baseline: RANSAC EPnP on the predicted 32-px cells
# only (threshold 0.6 cells, 500 iterations). Overlay on any config.
model:
  init_args:
    solvers:
      - class_path: deepi2p.solvers.GridPnPSolver
        init_args:
          reprojection_threshold: 0.6
          iterations: 500
