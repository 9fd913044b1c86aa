"""The decoder: its MLPs on interpolated features, written out."""

from __future__ import annotations

import torch

from deepi2p.models import Decoder, interpolate

torch.set_num_threads(2)


def test_decoder_is_its_mlps_on_interpolated_features():
    # the written-out forward of the docstring: node2_net, interpolation to the
    # M1 nodes, node1_net, interpolation to every point, point_net
    from deepi2p.models.image_encoders import ImageFeatures
    from deepi2p.models.point_encoders import PointFeatures

    torch.manual_seed(0)
    decoder = Decoder((16, 32, 64), (32, 64, 64), channels=(64, 32, 32), k_interp=3)
    B, N, M1, M2 = 2, 300, 32, 16
    points = torch.randn(B, N, 3) * 10
    point = PointFeatures(
        torch.rand(B, 16, N),
        torch.rand(B, 16, M1),
        torch.rand(B, 32, M2),
        torch.rand(B, 64),
        points[:, :M1],
        points[:, :M2],
    )
    image = ImageFeatures(torch.rand(B, 32, 2, 4), torch.rand(B, 64, 1, 2), torch.rand(B, 64))
    fused = (torch.rand(B, 32, M1, requires_grad=True), torch.rand(B, 64, M2))
    out = decoder(points, point, image, fused)
    x = torch.cat(
        [image.I3[..., None].expand(-1, -1, M2), fused[1], point.P3[..., None].expand(-1, -1, M2), point.P2], 1
    )
    x = interpolate(decoder.node2_net(x), point.nodes2, point.nodes1, 3)
    x = interpolate(decoder.node1_net(torch.cat([x, fused[0], point.P1], 1)), point.nodes1, points, 3)
    reference = decoder.point_net(torch.cat([x, point.point_features], 1))
    assert out.shape == (B, 32, N)
    torch.testing.assert_close(out, reference, atol=1e-5, rtol=1e-5)
    grads = [torch.autograd.grad(y.square().sum(), (fused[0], decoder.point_net[0].weight)) for y in (out, reference)]
    for ours, theirs in zip(*grads):
        torch.testing.assert_close(ours, theirs, atol=1e-4, rtol=1e-4)
