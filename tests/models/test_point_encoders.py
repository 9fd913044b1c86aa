"""The point encoder and its point ops: farthest point sampling, interpolation, shapes, nodes from the loader."""

from __future__ import annotations

import torch

from deepi2p.models import SONetEncoder, farthest_point_sampling, gather_points, interpolate
from tests.models.helpers import make_batch

torch.set_num_threads(2)


def test_farthest_point_sampling_spreads_and_interpolation_is_exact_at_nodes():
    points = torch.tensor([[[0.0, 0, 0], [0.1, 0, 0], [5, 0, 0], [5.1, 0, 0], [10, 0, 0]]])
    assert farthest_point_sampling(points, 3).tolist() == [[0, 4, 2]]
    features = torch.tensor([[[1.0, 2.0, 3.0]]])
    nodes = points[:, [0, 2, 4]]
    assert torch.allclose(interpolate(features, nodes, nodes, k=2), features, atol=1e-5)


def test_point_encoder_shapes_and_loader_nodes():
    batch = make_batch(N=512)
    encoder = SONetEncoder(num_nodes=(32, 16), k=8, channels=(16, 32, 64))
    out = encoder(batch["points"], batch["features"])
    assert out.point_features.shape == (2, 16, 512)
    assert out.P1.shape == (2, 16, 32) and out.P2.shape == (2, 32, 16) and out.P3.shape == (2, 64)
    assert out.nodes1.shape == (2, 32, 3) and out.nodes2.shape == (2, 16, 3)
    assert torch.equal(out.nodes2, gather_points(out.nodes1, farthest_point_sampling(out.nodes1, 16)))
    # Loader nodes are used as given; a node no point chooses gets a zero feature.
    nodes1 = torch.cat([batch["points"][:, :31], torch.full((2, 1, 3), 1e4)], 1)
    out = encoder(batch["points"], batch["features"], nodes1, nodes1[:, :16])
    assert torch.equal(out.nodes1, nodes1)
    assert (out.P1[:, :, -1] == 0).all() and (out.P1[:, :, :-1].amax(1) > 0).all()
