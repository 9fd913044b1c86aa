"""The 2D3D-MatchNet baseline's network parts: descriptor matching."""

import torch

from deepi2p.models import mutual_matches


def test_mutual_matches_return_exactly_the_planted_pairs():
    # b holds a permutation of a's descriptors plus noise; a also holds noisier
    # copies of some of b's rows, whose nearest neighbour in b is a real pair's
    # (so not mutual), and b rows with no partner at all.
    generator = torch.Generator().manual_seed(0)
    D = 32
    a = torch.nn.functional.normalize(torch.randn(40, D, generator=generator), dim=1)
    permutation = torch.randperm(40, generator=generator)
    b = a[permutation] + 0.02 * torch.randn(40, D, generator=generator)
    lonely = torch.nn.functional.normalize(torch.randn(15, D, generator=generator), dim=1)
    b = torch.cat([b, lonely])
    copies = b[:10] + 0.15 * torch.randn(10, D, generator=generator)
    a = torch.cat([a, copies])
    matches = mutual_matches(a, b)
    planted = torch.stack([permutation, torch.arange(40)], 1)  # a[permutation[j]] ~ b[j]
    assert sorted(map(tuple, matches.tolist())) == sorted(map(tuple, planted.tolist()))
    # the ratio test keeps them (each pair is far nearer than anything else)
    assert len(mutual_matches(a[:40], b, ratio=0.8)) == 40
    assert len(mutual_matches(a[:0], b)) == 0
