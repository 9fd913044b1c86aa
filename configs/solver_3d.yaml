# Table 1 "Inv.Proj. 3D": full 6-DoF inverse projection (started from the 2D
# solution) beside the 2D solver. Overlay on any config.
model:
  init_args:
    solvers:
      - class_path: deepi2p.solvers.InverseProjectionSolver
        init_args:
          dof: 2d
          outside_residual: min
          coarse_outside_residual: sum
          selection: consensus
          boundary_margin: 2.0
      - class_path: deepi2p.solvers.InverseProjectionSolver
        init_args:
          dof: 3d
          outside_residual: min
          selection: consensus
