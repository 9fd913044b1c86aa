# Table 1 "Inv.Proj. 3D": full 6-DoF inverse projection (started from the 2D
# solution) beside the 2D solver, both on the grid head's labels (each point
# labelled inside held to its predicted cell). Overlay on any config.
#
# In 3D the cells are what fix pitch and roll. On the synthetic demo model's
# labels (600 test pairs, no re-classification pass) this 3D solver (the
# paper's cost on the cells) registers 83.3% against 48.5% for the paper's
# cost on the frustum labels, 78.5% with min outside + consensus on the cells
# (the 2D solver's options), and 13.7% with min outside + consensus on the
# frustum labels (this overlay's earlier 3D solver). Real KITTI, oracle labels
# with 5% flips and 40% of the cells moved to a neighbour: 100% against the
# paper cost's 87.5% (benchmarks/RESULTS.md, "Inv.Proj. 3D on the trained
# model's labels").
model:
  init_args:
    solvers:
      - class_path: deepi2p.solvers.InverseProjectionSolver
        init_args:
          dof: 2d
          outside_residual: min
          selection: consensus
          grid_cells: true
      - class_path: deepi2p.solvers.InverseProjectionSolver
        init_args:
          dof: 3d
          grid_cells: true
