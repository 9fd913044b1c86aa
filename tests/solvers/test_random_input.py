"""Every pose solver on random clouds and labels: finite poses, and a NaN point it uses flags the solve."""

from __future__ import annotations

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from deepi2p.solvers import GridPnPSolver, InverseProjectionSolver, SolverSchedule


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(0, 300),
    inside_rate=st.floats(0.0, 1.0),
    nan=st.booleans(),
    dof=st.sampled_from(["2d", "3d"]),
)
def test_solvers_never_crash_or_return_nan(seed, n, inside_rate, nan, dof):
    g = torch.Generator().manual_seed(seed)
    points = (torch.rand(2, n, 3, generator=g) - 0.5) * 60
    if nan and n:
        points[0, 0, 1] = float("nan")
    labels = torch.rand(2, n, generator=g) < inside_rate
    K = torch.tensor([[100.0, 0, 128], [0, 100, 32], [0, 0, 1]]).expand(2, 3, 3)
    grid = torch.where(labels, torch.randint(0, 16, (2, n), generator=g), torch.full((2, n), -1))
    for solver, given_labels in (
        (
            InverseProjectionSolver(dof=dof, num_inits=4, schedule=SolverSchedule(coarse_iterations=3, iterations=3)),
            labels,
        ),
        (GridPnPSolver(iterations=20), grid),
    ):
        result = solver(points, given_labels, K, (64, 256))
        assert torch.isfinite(result.pose).all()
        assert result.success.dtype == torch.bool and result.cost.shape == (2,)
        # a NaN point the solver uses flags the solve (GridPnP uses inside points only)
        if nan and n and (isinstance(solver, InverseProjectionSolver) or given_labels[0, 0] >= 0):
            assert not result.success[0]
