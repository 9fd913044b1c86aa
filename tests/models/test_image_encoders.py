"""The ResNet image encoders: strides, channels, normalisation, ResNet-10, ImageNet weights offline and cached."""

from __future__ import annotations

import pytest
import torch

from deepi2p.models import ResNetEncoder, imagenet_state_dict

torch.set_num_threads(2)


def test_image_encoder_strides_channels_and_normalisation():
    encoder = ResNetEncoder("resnet18", channels=(32, 64, 48)).eval()
    out = encoder(torch.rand(2, 3, 64, 128))
    assert out.I1.shape == (2, 32, 4, 8) and out.I2.shape == (2, 64, 2, 4) and out.I3.shape == (2, 48)
    assert ResNetEncoder("resnet18").out_channels == (256, 512, 512)
    # ImageNet normalisation is inside: a mid-grey image is near zero input.
    assert torch.allclose(
        ((torch.full((1, 3, 1, 1), 0.45) - encoder.mean) / encoder.std).abs().max(), torch.tensor(0.2), atol=0.1
    )


def test_resnet10_has_one_block_per_stage():
    small, reference = (
        ResNetEncoder("resnet10", channels=(32, 64, 48)),
        ResNetEncoder("resnet18", channels=(32, 64, 48)),
    )
    out = small(torch.rand(2, 3, 64, 128))
    assert out.I1.shape == (2, 32, 4, 8) and out.I2.shape == (2, 64, 2, 4) and out.I3.shape == (2, 48)
    assert len(small.layer3) == len(small.layer4) == 1 and len(reference.layer3) == 2
    assert sum(p.numel() for p in small.parameters()) < 0.5 * sum(p.numel() for p in reference.parameters())
    with pytest.raises(ValueError, match="no ImageNet weights for resnet10"):
        ResNetEncoder("resnet10", pretrained=True)


def test_pretrained_fails_fast_offline(tmp_path, monkeypatch):
    # An empty hub cache on this offline machine: the download must fail, quickly.
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))
    with pytest.raises(RuntimeError, match="ImageNet weights of resnet18"):
        imagenet_state_dict("resnet18", timeout=2.0)


def test_pretrained_reads_the_hub_cache_and_local_files(tmp_path, monkeypatch):
    reference = ResNetEncoder("resnet18")
    import torchvision

    state = torchvision.models.resnet18().state_dict()
    (tmp_path / "checkpoints").mkdir()
    torch.save(state, tmp_path / "checkpoints" / "resnet18-f37072fd.pth")
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))
    cached = ResNetEncoder("resnet18", pretrained=True)
    local = ResNetEncoder("resnet18", weights_path=str(tmp_path / "checkpoints" / "resnet18-f37072fd.pth"))
    for encoder in (cached, local):
        assert torch.equal(encoder.stem[0].weight, state["conv1.weight"])
    assert not torch.equal(reference.stem[0].weight, state["conv1.weight"])
