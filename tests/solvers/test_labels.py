"""OracleLabels: the grid labels follow the corrupted frustum labels."""

from __future__ import annotations

import torch

from tests.models.helpers import make_batch


def test_oracle_grid_labels_follow_the_corrupted_frustum_labels():
    from deepi2p.solvers import OracleLabels

    batch = make_batch(B=2, N=1024, seed=3)
    labels = OracleLabels(flip_rate=0.1)(batch, 0)
    flipped_in = labels["frustum"] & ~batch["frustum_label"].bool()
    assert flipped_in.any()
    # inside exactly where the frustum label says so; true cells kept
    assert torch.equal(labels["grid"] >= 0, labels["frustum"])
    kept = labels["frustum"] & batch["frustum_label"].bool()
    assert torch.equal(labels["grid"][kept], batch["grid_label"][kept])
