"""The ImageNet-initialised image encoder and the shipped weights: the wheel's weights, loaded right."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import cv2
import pytest
import torch
import torchvision

from deepi2p.build import checkpoint_config, load_checkpoint, read_checkpoint
from deepi2p.files import SHIPPED_WEIGHTS
from deepi2p.models import EfficientNetLiteEncoder
from deepi2p.models.image_encoders import EfficientNetLite0, efficientnet_lite0_weights_path, without_pretrained_weights

# ImageNet classes a street scene is made of
STREET = {
    "cab",
    "minivan",
    "police van",
    "limousine",
    "sports car",
    "convertible",
    "jeep",
    "beach wagon",
    "car wheel",
    "pickup",
    "moving van",
    "garbage truck",
    "tow truck",
    "trailer truck",
    "traffic light",
    "street sign",
    "parking meter",
    "streetcar",
    "trolleybus",
    "school bus",
    "minibus",
    "ambulance",
    "fire engine",
    "racer",
    "recreational vehicle",
    "snowplow",
    "passenger car",
    "grille",
    "moped",
    "motor scooter",
    "mountain bike",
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
    assert (
        not encoder.net._bn0.training
        and not encoder.net._blocks[4]._bn1.training
        and encoder.net._blocks[5]._bn1.training
    )
    torch.testing.assert_close(encoder.net._bn0.running_mean, reference["_bn0.running_mean"], rtol=0, atol=0)
    with pytest.raises(ValueError, match="frozen_blocks"):
        EfficientNetLiteEncoder(frozen_blocks=17)


def test_a_checkpoint_rebuild_does_not_read_the_imagenet_weights():
    with without_pretrained_weights():
        encoder = EfficientNetLiteEncoder()
    assert not torch.equal(encoder.net._conv_stem.weight, EfficientNetLiteEncoder().net._conv_stem.weight)


def readme_sample_iou() -> float:
    """The inside-class IoU that README's "Pretrained weights" section states for the shared sample."""
    text = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    found = re.search(r"shared sample: one street, 8 frames, 32 pairs \| ([\d.]+)% \|", text)
    assert found, "README states no shared-sample IoU for the shipped weights"
    return float(found.group(1))


def test_the_shipped_weights_label_the_shared_sample_at_the_readme_iou(kitti_sample, one_thread):
    from lightning.pytorch.cli import instantiate_class

    config = checkpoint_config(read_checkpoint(str(SHIPPED_WEIGHTS)), str(kitti_sample))
    assert config["data"]["class_path"] == "deepi2p.datasets.KittiDataModule"  # a real folder is read as KITTI
    config["data"]["init_args"].update(test_sequences=["00"], cameras=[2], eval_draws=4, num_workers=0)
    config["model"]["init_args"]["solvers"] = []
    with without_pretrained_weights():
        model = instantiate_class((), config["model"])
    load_checkpoint(model, str(SHIPPED_WEIGHTS))
    data = instantiate_class((), config["data"])
    data.setup("test")
    intersection = union = 0
    with torch.no_grad():
        for batch in data.test_dataloader():
            inside = model.eval()(batch)["frustum_logits"].argmax(1).bool()
            truth = batch["frustum_label"].bool()
            intersection += int((inside & truth).sum())
            union += int((inside | truth).sum())
    assert union and abs(100 * intersection / union - readme_sample_iou()) < 3.0


@pytest.mark.slow
def test_the_shipped_weights_score_real_places_without_poses_from_the_command_line(kitti_dev, tmp_path, capsys):
    # the README's command as written, with no checkpoint (the shipped one) and
    # no config (its settings), on five of the development places
    from deepi2p.cli import main

    out = tmp_path / "dev"
    assert (
        main(
            [
                "evaluate",
                "--data.init_args.root",
                str(kitti_dev),
                "--data.init_args.pairing",
                "same_frame",
                "--data.init_args.cameras",
                "[2]",
                "--data.init_args.test_sequences",
                "[00,05,10,15,20]",
                "--data.init_args.eval_draws",
                "4",
                "--data.init_args.augmentation.rotation_range",
                f"[0,{math.pi},0]",
                "--data.init_args.augmentation.translation_range",
                "[10,0,10]",
                "--data.init_args.num_workers",
                "0",
                "--output",
                str(out),
            ]
        )
        == 0
    )
    assert "the shipped weights" in capsys.readouterr().out
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["checkpoint"] == str(SHIPPED_WEIGHTS) and 0.5 < metrics["frustum_accuracy"] <= 1.0
    assert [entry["n"] for entry in metrics["solvers"].values()] == [20] * len(metrics["solvers"])


def test_the_finetuning_overlay_builds_the_network_the_shipped_weights_fit(capsys):
    # configs/shipped_finetune.yaml starts from the shipped file (InitWeights):
    # its model must be the one the file holds, key for key and shape for shape
    import yaml

    from deepi2p.build import build, check_checkpoint_fits
    from deepi2p.cli import main

    configs = Path(__file__).resolve().parents[2] / "configs"
    with pytest.raises(SystemExit):
        main(
            [
                "fit",
                "--config",
                str(configs / "synthetic_paper.yaml"),
                "--config",
                str(configs / "shipped_finetune.yaml"),
                "--print_config",
            ]
        )
    config = yaml.safe_load(capsys.readouterr().out)
    init = [
        c["init_args"]["checkpoint"] for c in config["trainer"]["callbacks"] if c["class_path"].endswith("InitWeights")
    ]
    assert init == ["shipped"] and config["data"]["class_path"].endswith("KittiDataModule")
    # built as `fit` builds it (the image size and node counts linked from the data)
    model = build(configs / "synthetic_paper.yaml", configs / "shipped_finetune.yaml", pretrained=False).model
    check_checkpoint_fits(model, read_checkpoint(str(SHIPPED_WEIGHTS)), str(SHIPPED_WEIGHTS))
    recipe = yaml.safe_load((configs / "synthetic_paper.yaml").read_text())["model"]["init_args"]["schedule"]
    assert config["model"]["init_args"]["schedule"]["lr"] == pytest.approx(recipe["lr"] / 10)
