"""The classification heads and their pair context: the whole cloud seen, point order kept, a label learnt."""

from __future__ import annotations

import pytest
import torch

from deepi2p.models import FrustumHead, GridHead, PairContext

torch.set_num_threads(2)


def test_pair_context_heads_see_the_whole_cloud_and_keep_point_order():
    torch.manual_seed(0)
    features = torch.randn(2, 8, 50)
    order = torch.randperm(50)
    for head in (FrustumHead(8, context=16), GridHead(8, (64, 128), context=16)):
        head.eval()
        out = head(features)
        # equivariant: permuting the points permutes their logits
        torch.testing.assert_close(head(features[..., order]), out[..., order])
        # a point's logits depend on the other points of its own pair only
        changed = features.clone()
        changed[0, :, 1:] += 3.0
        moved = head(changed)
        assert not torch.allclose(moved[0, :, 0], out[0, :, 0])
        torch.testing.assert_close(moved[1], out[1])
    plain = FrustumHead(8).eval()
    torch.testing.assert_close(plain(changed)[0, :, 0], plain(features)[0, :, 0])
    # the paper's heads (context 0) keep the weight names of earlier checkpoints
    assert set(GridHead(8, (64, 128)).state_dict()) == {"classify.weight", "classify.bias"}
    with pytest.raises(ValueError, match="width"):
        PairContext(8, -1)


def test_pair_context_is_its_mix_of_each_point_with_the_clouds_max_and_mean():
    torch.manual_seed(0)
    context = PairContext(16, 8)
    features = torch.randn(3, 16, 50, requires_grad=True)
    out = context(features)
    x = context.embed(features)
    pooled = torch.cat([x.amax(2, keepdim=True), x.mean(2, keepdim=True)], 1).expand(-1, -1, 50)
    reference = context.mix(torch.cat([x, pooled], 1))
    torch.testing.assert_close(out, reference, atol=1e-5, rtol=1e-5)
    # and so are the gradients, of the input and of the mix's first weights
    grads = [torch.autograd.grad(y.square().sum(), (features, context.mix[0].weight)) for y in (out, reference)]
    for ours, theirs in zip(*grads):
        torch.testing.assert_close(ours, theirs, atol=1e-4, rtol=1e-4)
    assert set(context.state_dict()) >= {"mix.0.weight", "mix.1.weight", "mix.3.weight"}


def test_pair_context_learns_a_label_only_the_cloud_defines():
    """Each point is inside when its feature exceeds the median of its own
    pair's: the paper's per-point head cannot know that, the context head can."""
    torch.manual_seed(0)

    def draw(B=8, N=32):
        offset = torch.randn(B, 1, 1) * 2.0
        features = offset + torch.randn(B, 1, N)
        return features, (features > features.median(2, keepdim=True).values).squeeze(1).long()

    accuracy = {}
    for context in (0, 8):
        head = FrustumHead(1, context=context)
        optimiser = torch.optim.Adam(head.parameters(), lr=1e-2)
        for _ in range(200):
            features, labels = draw()
            loss = torch.nn.functional.cross_entropy(head(features), labels)
            optimiser.zero_grad(), loss.backward(), optimiser.step()
        head.eval()
        features, labels = draw(B=64)
        with torch.no_grad():
            accuracy[context] = (head(features).argmax(1) == labels).float().mean().item()
    assert accuracy[8] > 0.9 and accuracy[0] < 0.8, accuracy
