"""The frustum and grid losses."""

from __future__ import annotations

import math

import pytest
import torch

from deepi2p.models import frustum_loss, grid_loss

torch.set_num_threads(2)


def test_losses():
    logits = torch.tensor([[[4.0, -4.0], [-4.0, 4.0]]])  # (1, 2, 2): point 0 outside, point 1 inside
    right = torch.tensor([[False, True]])
    assert frustum_loss(logits, right) < 1e-4 < frustum_loss(logits, ~right)
    assert frustum_loss(logits, ~right, "ce").item() == pytest.approx(8.0, abs=1e-2)
    grid_logits = torch.zeros(1, 4, 3, requires_grad=True)
    assert grid_loss(grid_logits, torch.tensor([[1, -1, 2]])).item() == pytest.approx(math.log(4))
    empty = grid_loss(grid_logits, torch.full((1, 3), -1))
    empty.backward()
    assert empty == 0 and grid_logits.grad is not None
