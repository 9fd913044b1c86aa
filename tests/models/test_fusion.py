"""The fusions: one image feature per node, the map's average without attention, convex weights with it."""

from __future__ import annotations

import pytest
import torch

from deepi2p.models import NoFusion
from tests.models.helpers import make_batch, tiny_parts

torch.set_num_threads(2)


def test_fusions_give_one_image_feature_per_node():
    batch = make_batch(N=256)
    parts = tiny_parts()
    point = parts["point_encoder"](batch["points"], batch["features"])
    image = parts["image_encoder"](batch["image"])
    for fusion in (parts["fusion"], NoFusion()):
        fused1, fused2 = fusion(image, point)
        assert fused1.shape == (2, 32, 32) and fused2.shape == (2, 64, 16)
    # No attention: every node sees the same feature, the map's average.
    fused1, _ = NoFusion()(image, point)
    assert torch.allclose(fused1, image.I1.mean((2, 3), keepdim=True).squeeze(-1).expand_as(fused1))
    # Attention: convex weights, so each node's feature lies within the map's range.
    fused1, _ = parts["fusion"](image, point)
    flat = image.I1.flatten(2)
    assert (fused1 <= flat.amax(2, keepdim=True) + 1e-5).all() and (fused1 >= flat.amin(2, keepdim=True) - 1e-5).all()
    with pytest.raises(ValueError, match="image_size"):
        parts["fusion"](parts["image_encoder"](torch.rand(1, 3, 64, 64)), point)
