"""The ImageNet-initialised image encoder: the wheel's weights, loaded right."""

from __future__ import annotations

import cv2
import pytest
import torch
import torchvision

from deepi2p.models import EfficientNetLiteEncoder
from deepi2p.models.image_encoders import EfficientNetLite0, efficientnet_lite0_weights_path, without_pretrained_weights

# ImageNet classes a street scene is made of
STREET = {
    "cab", "minivan", "police van", "limousine", "sports car", "convertible", "jeep", "beach wagon", "car wheel",
    "pickup", "moving van", "garbage truck", "tow truck", "trailer truck", "traffic light", "street sign",
    "parking meter", "streetcar", "trolleybus", "school bus", "minibus", "ambulance", "fire engine", "racer",
    "recreational vehicle", "snowplow", "passenger car", "grille", "moped", "motor scooter", "mountain bike",
}
CATEGORIES = torchvision.models.ResNet18_Weights.IMAGENET1K_V1.meta["categories"]


@pytest.fixture(scope="module")
def imagenet_net() -> EfficientNetLite0:
    net = EfficientNetLite0()
    net.load_state_dict(torch.load(efficientnet_lite0_weights_path(), map_location="cpu", weights_only=True))
    return net.eval()


def top5(net: EfficientNetLite0, rgb: torch.Tensor) -> list[str]:
    """ImageNet's five best classes of ``rgb (3, H, W)`` in 0-255, normalised as the weights were trained."""
    with torch.no_grad():
        logits = net(((rgb - 127.0) / 128.0)[None])
    return [CATEGORIES[i] for i in logits.topk(5).indices[0]]


def test_the_imagenet_head_names_a_real_street_and_not_noise(imagenet_net, kitti_sample):
    image = cv2.imread(str(kitti_sample / "sequences" / "00" / "image_2" / "000000.png"))
    rgb = torch.from_numpy(cv2.cvtColor(image, cv2.COLOR_BGR2RGB)).permute(2, 0, 1).float()
    street = top5(imagenet_net, rgb)
    assert len(STREET.intersection(street)) >= 3, street
    noise = top5(imagenet_net, torch.rand(3, 224, 224, generator=torch.Generator().manual_seed(0)) * 255)
    assert not STREET.intersection(noise), noise


def test_the_encoder_gives_the_fusions_maps_and_keeps_frozen_blocks_frozen(imagenet_net):
    encoder = EfficientNetLiteEncoder(channels=(64, 128, 128), frozen_blocks=5)
    # the wheel's weights, all of them but the ImageNet classifier
    reference = imagenet_net.state_dict()
    for name, value in encoder.net.state_dict().items():
        torch.testing.assert_close(value, reference[name], rtol=0, atol=0)
    features = encoder.train()(torch.rand(2, 3, 64, 256))
    assert features.I1.shape == (2, 64, 4, 16) and features.I2.shape == (2, 128, 2, 8) and features.I3.shape == (2, 128)
    # the stem and the first five blocks neither learn nor move their batch-norm statistics
    assert not any(p.requires_grad for p in encoder.net._blocks[:5].parameters())
    assert all(p.requires_grad for p in encoder.net._blocks[5:].parameters())
    assert not encoder.net._bn0.training and not encoder.net._blocks[4]._bn1.training and encoder.net._blocks[5]._bn1.training
    torch.testing.assert_close(encoder.net._bn0.running_mean, reference["_bn0.running_mean"], rtol=0, atol=0)
    with pytest.raises(ValueError, match="frozen_blocks"):
        EfficientNetLiteEncoder(frozen_blocks=17)


def test_a_checkpoint_rebuild_does_not_read_the_imagenet_weights():
    with without_pretrained_weights():
        encoder = EfficientNetLiteEncoder()
    assert not torch.equal(encoder.net._conv_stem.weight, EfficientNetLiteEncoder().net._conv_stem.weight)
