# Table 1 "Inv.Proj. 3D": full 6-DoF inverse projection (started from the 2D
# solution) beside the 2D solver, both on the grid head's labels (each point
# labelled inside held to its predicted cell). Overlay on any config.
#
# In 3D the cells are what fix pitch and roll, so this 3D solver takes the
# paper's cost on the cells: on the trained model's labels it registers more
# pairs than the paper's cost on the frustum labels, or min outside +
# consensus (the 2D solver's options) on either labels, and on noisy oracle
# labels more than the paper's cost on the frustum labels
# (benchmarks/RESULTS.md, "Inv.Proj. 3D on the trained model's labels").
model:
  init_args:
    solvers:
      - class_path: deepi2p.solvers.InverseProjectionSolver
        init_args:
          dof: 2d
          outside_residual: min
          # the min throughout and no dead-zone hypothesis (not the defaults)
          coarse_outside_residual: null
          selection: consensus
          boundary_margin: 0.0
          grid_cells: true
      - class_path: deepi2p.solvers.InverseProjectionSolver
        init_args:
          dof: 3d
          grid_cells: true
          # the paper's cost (deepi2p.solvers.PAPER_COST)
          outside_residual: sum
          coarse_outside_residual: null
          selection: cost
          boundary_margin: 0.0
