"""The DeepI2P network, its swappable parts, and the Direct Regression baseline."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from jsonargparse import ArgumentParser
from lightning.pytorch import Trainer, seed_everything
from torch.utils.data import DataLoader

from deepi2p.geometry import (
    frustum_labels,
    grid_labels,
    invert,
    pose_from_centre,
    random_yaw_pose,
    transform_points,
    yaw_translation_pose,
)
from deepi2p.models import (
    AttentionFusion,
    ClassifierLoss,
    Decoder,
    DeepI2P,
    DirectRegression,
    FrustumHead,
    GridHead,
    NoFusion,
    PairContext,
    ResNetEncoder,
    Schedule,
    SONetEncoder,
    farthest_point_sampling,
    frustum_loss,
    gather_points,
    grid_loss,
    imagenet_state_dict,
    interpolate,
)
from deepi2p.models.deepi2p_module import predicted_labels
from deepi2p.solvers import PoseSolver, Reclassified, SolverResult

torch.set_num_threads(2)

IMAGE_SIZE = (32, 64)


def make_batch(B: int = 2, N: int = 1024, seed: int = 0, image_size=IMAGE_SIZE) -> dict[str, torch.Tensor]:
    """Random points around a camera at a known pose, labelled by geometry."""
    g = torch.Generator().manual_seed(seed)
    H, W = image_size
    K = torch.tensor([[W / 2, 0.0, W / 2], [0.0, W / 2, H / 2], [0.0, 0.0, 1.0]]).expand(B, 3, 3).clone()
    G = random_yaw_pose(B, translation_range=(5.0, 0.0, 5.0), generator=g)
    cam = torch.stack(
        [
            torch.rand(B, N, generator=g) * 40 - 20,
            torch.rand(B, N, generator=g) * 4 - 2,
            torch.rand(B, N, generator=g) * 40 - 20,
        ],
        -1,
    )
    points = transform_points(invert(G), cam)
    return {
        "image": torch.rand(B, 3, H, W, generator=g),
        "points": points,
        "features": torch.rand(B, N, 1, generator=g),
        "K": K,
        "G_gt": G,
        "frustum_label": frustum_labels(points, G, K, image_size),
        "grid_label": grid_labels(points, G, K, image_size),
    }


def tiny_parts(fusion: str = "attention") -> dict:
    return {
        "point_encoder": SONetEncoder(num_nodes=(32, 16), k=8, channels=(16, 32, 64)),
        "image_encoder": ResNetEncoder("resnet18", channels=(32, 64, 64)),
        "fusion": AttentionFusion(IMAGE_SIZE, (16, 32), 64, hidden=32) if fusion == "attention" else NoFusion(),
        "decoder": Decoder((16, 32, 64), (32, 64, 64), channels=(64, 32, 32), k_interp=3),
    }


def tiny_model(**kwargs) -> DeepI2P:
    return DeepI2P(**tiny_parts(kwargs.pop("fusion", "attention")), image_size=IMAGE_SIZE, **kwargs)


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


def test_model_outputs_and_width_checks():
    model = tiny_model().eval()
    out = model(make_batch(N=300))
    assert out["frustum_logits"].shape == (2, 2, 300)
    assert out["grid_logits"].shape == (2, (32 // 32) * (64 // 32), 300)
    parts = tiny_parts()
    parts["decoder"] = Decoder((16, 32, 128), (32, 64, 64))
    with pytest.raises(ValueError, match="decoder.point_channels"):
        DeepI2P(**parts, image_size=IMAGE_SIZE)
    with pytest.raises(ValueError, match="AttentionFusion"):
        DeepI2P(**tiny_parts(), image_size=(64, 64))


def test_a_cloud_only_model_gives_the_same_labels_whatever_the_image():
    torch.manual_seed(0)
    batch, other = make_batch(), make_batch(seed=1)
    moved = batch | {"image": other["image"]}
    blind = tiny_model(blank_images=True).eval()
    with torch.no_grad():
        torch.testing.assert_close(blind(moved)["frustum_logits"], blind(batch)["frustum_logits"])
        torch.testing.assert_close(blind(moved)["grid_logits"], blind(batch)["grid_logits"])
        # the same weights reading the images tell the two apart
        seeing = tiny_model().eval()
        seeing.load_state_dict(blind.state_dict())
        assert not torch.allclose(seeing(moved)["frustum_logits"], seeing(batch)["frustum_logits"])
        blank = batch | {"image": torch.zeros_like(batch["image"])}
        torch.testing.assert_close(seeing(blank)["frustum_logits"], blind(batch)["frustum_logits"])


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


def test_swapping_components_from_yaml():
    parser = ArgumentParser(exit_on_error=False)
    parser.add_class_arguments(DeepI2P, "model")
    config = parser.parse_string(
        """
model:
  image_size: [64, 128]
  point_encoder:
    class_path: SONetEncoder
    init_args: {num_nodes: [32, 16], k: 8, channels: [16, 32, 64]}
  image_encoder:
    class_path: ResNetEncoder
    init_args: {arch: resnet18, channels: [32, 64, 64]}
  fusion: NoFusion
  decoder:
    class_path: Decoder
    init_args: {point_channels: [16, 32, 64], image_channels: [32, 64, 64], channels: [64, 32, 32]}
"""
    )
    model = parser.instantiate(config).model
    assert isinstance(model.fusion, NoFusion)
    assert model.image_encoder.out_channels == (32, 64, 64)
    with pytest.raises(Exception, match="NoSuchFusion"):
        parser.parse_string("model:\n  fusion: NoSuchFusion\n")


def test_tiny_model_overfits_one_batch():
    seed_everything(0)
    batch = make_batch(B=2, N=1024)
    inside = batch["frustum_label"].float().mean()
    assert 0.1 < inside < 0.5
    model = tiny_model()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    for _ in range(30):
        out = model(batch)
        loss = model.loss.frustum_scale * frustum_loss(out["frustum_logits"], batch["frustum_label"]) + grid_loss(
            out["grid_logits"], batch["grid_label"]
        )
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        prediction = model(batch)["frustum_logits"].argmax(1).bool()
    accuracy = (prediction == batch["frustum_label"]).float().mean()
    assert accuracy > 0.95, f"accuracy {accuracy:.3f}, base rate {1 - inside:.3f}"


class OracleSolver(PoseSolver):
    """Returns the true pose when given exactly the ground-truth labels."""

    def __init__(self, batch):
        self.batch = batch

    def __call__(self, points, labels, K, image_size):
        given = labels > 0.5 if labels.is_floating_point() else labels.bool()
        exact = (given == self.batch["frustum_label"]).all(1)
        eye = torch.eye(4).expand_as(self.batch["G_gt"])
        pose = torch.where(exact[:, None, None], self.batch["G_gt"], eye)
        return SolverResult(pose, torch.zeros(len(pose)), exact)


def _loader(batch, repeat=1):
    # batch_size=None: the loader yields the ready-made batch dicts as they are.
    return DataLoader([batch] * repeat, batch_size=None)


def ground_truth_forward(batch):
    """A network whose 'predictions' are the batch's ground-truth labels."""
    inside = batch["frustum_label"].float()
    return {
        "frustum_logits": torch.stack([1 - inside, inside], 1) * 8 - 4,
        "grid_logits": torch.zeros(len(inside), 2, inside.shape[1]),
    }


def test_validation_logs_classification_and_solver_metrics():
    batch = make_batch(B=2, N=256)
    solver = OracleSolver(batch)
    model = tiny_model(solvers=[solver])
    model.forward = ground_truth_forward
    trainer = Trainer(
        max_epochs=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        accelerator="cpu",
    )
    metrics = trainer.validate(model, _loader(batch, 2), verbose=False)[0]
    for key in (
        "val/loss",
        "val/frustum_acc",
        "val/frustum_precision",
        "val/frustum_recall",
        "val/frustum_iou",
        "val/grid_acc",
    ):
        assert key in metrics
    assert metrics["val/OracleSolver/rte"] == pytest.approx(0.0, abs=1e-4)
    assert metrics["val/OracleSolver/success"] == 1.0
    assert model.registration_errors["val"]["OracleSolver"]["rte"].shape == (4,)
    model = tiny_model(solvers=[solver], max_solve_batches=1)
    model.forward = ground_truth_forward
    trainer.validate(model, _loader(batch, 2), verbose=False)
    assert model.registration_errors["val"]["OracleSolver"]["rte"].shape == (2,)


def test_oracle_label_sources_reach_the_solvers():
    from deepi2p.solvers import OracleLabels

    batch = make_batch(B=2, N=256)
    model = tiny_model(solvers=[OracleSolver(batch)])
    out = {}  # the network's output is not read with a label source
    labels, results, _ = model.solve(batch, out, 0, labels=OracleLabels())
    assert results["OracleSolver"].success.all() and torch.equal(labels["frustum"], batch["frustum_label"].bool())
    # flipped oracle labels reach the solver: it no longer sees the exact labels
    _, results, _ = model.solve(batch, out, 0, labels=OracleLabels(flip_rate=0.2))
    assert not results["OracleSolver"].success.any()
    with pytest.raises(ValueError, match="flip_rate"):
        OracleLabels(flip_rate=1.5)


def test_predict_step():
    batch = make_batch(N=200)
    out = tiny_model().eval().predict_step(batch, 0)
    assert out["frustum_prob"].shape == (2, 200) and ((out["frustum_prob"] >= 0) & (out["frustum_prob"] <= 1)).all()
    assert ((out["grid_pred"] == -1) == (out["frustum_prob"] <= 0.5)).all()
    assert out["grid_pred"].max() < 2


def test_checkpoint_round_trip(tmp_path):
    batch = make_batch(N=256)
    model = tiny_model(fusion="none", loss=ClassifierLoss(frustum="ce"), schedule=Schedule(lr=5e-4), grid_context=8)
    trainer = Trainer(
        max_steps=2,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        accelerator="cpu",
    )
    trainer.fit(model, _loader(batch))
    path = tmp_path / "model.ckpt"
    trainer.save_checkpoint(path)
    # built in Python, the checkpoint holds no module (weights_only): the parts are given again
    parts = tiny_parts("none")
    loaded = DeepI2P.load_from_checkpoint(path, weights_only=True, **parts)
    assert isinstance(loaded.fusion, NoFusion) and loaded.schedule.lr == 5e-4 and loaded.loss.frustum == "ce"
    assert isinstance(loaded.grid_head.context, PairContext) and not isinstance(
        loaded.frustum_head.context, PairContext
    )
    model.eval(), loaded.eval()
    with torch.no_grad():
        a, b = model(batch), loaded(batch)
    assert torch.equal(a["frustum_logits"], b["frustum_logits"]) and torch.equal(a["grid_logits"], b["grid_logits"])


def test_a_cli_built_model_is_rebuilt_from_its_checkpoint_alone(tmp_path):
    # LightningCLI (`deepi2p fit`) saves its config as the hyperparameters: the
    # checkpoint alone rebuilds parts, solvers and options, and an image
    # encoder that started from pretrained weights does not read them again
    import torchvision
    from lightning.pytorch.cli import LightningCLI

    weights = tmp_path / "resnet18.pth"
    torch.save(torchvision.models.resnet18().state_dict(), weights)
    model_args = {
        "point_encoder": {
            "class_path": "deepi2p.models.SONetEncoder",
            "init_args": {"num_nodes": [32, 16], "k": 8, "channels": [16, 32, 64]},
        },
        "image_encoder": {
            "class_path": "deepi2p.models.ResNetEncoder",
            "init_args": {"arch": "resnet18", "weights_path": str(weights), "channels": [32, 64, 64]},
        },
        "fusion": {"class_path": "deepi2p.models.NoFusion"},
        "decoder": {
            "class_path": "deepi2p.models.Decoder",
            "init_args": {
                "point_channels": [16, 32, 64],
                "image_channels": [32, 64, 64],
                "channels": [64, 32, 32],
                "k_interp": 3,
            },
        },
        "image_size": list(IMAGE_SIZE),
        "solvers": [{"class_path": "deepi2p.solvers.GridPnPSolver", "init_args": {"iterations": 50}}],
        "grid_context": 8,
    }
    cli = LightningCLI(
        DeepI2P,
        run=False,
        save_config_callback=None,
        args={
            "model": model_args,
            "trainer": {
                "max_steps": 1,
                "logger": False,
                "enable_checkpointing": False,
                "enable_progress_bar": False,
                "accelerator": "cpu",
            },
        },
    )
    batch = make_batch(N=256)
    cli.trainer.fit(cli.model, _loader(batch))
    path = tmp_path / "model.ckpt"
    cli.trainer.save_checkpoint(path)
    weights.unlink()
    loaded = DeepI2P.load_from_checkpoint(path, weights_only=True)
    assert isinstance(loaded.fusion, NoFusion) and isinstance(loaded.grid_head.context, PairContext)
    assert [(s.name, s.iterations) for s in loaded.solvers] == [("GridPnPSolver", 50)]
    cli.model.eval(), loaded.eval()
    with torch.no_grad():
        assert torch.equal(cli.model(batch)["grid_logits"], loaded(batch)["grid_logits"])


def test_learning_rate_schedule():
    model = tiny_model(schedule=Schedule(lr=1e-3, step_epochs=2, min_lr=2e-4))
    config = model.configure_optimizers()
    scheduler = config["lr_scheduler"]["scheduler"]
    rates = []
    for _ in range(8):
        rates.append(scheduler.get_last_lr()[0])
        scheduler.optimizer.step()
        scheduler.step()
    assert rates == pytest.approx([1e-3, 1e-3, 5e-4, 5e-4, 2.5e-4, 2.5e-4, 2e-4, 2e-4])


def test_direct_regression_learns_a_fixed_batch(tmp_path):
    seed_everything(0)
    batch = make_batch(B=4, N=256)
    model = DirectRegression(
        SONetEncoder(num_nodes=(16, 8), k=4, channels=(16, 32, 64)),
        ResNetEncoder("resnet18", channels=(32, 64, 64)),
        hidden=(64,),
    )
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(20):
        loss = model.loss(model(batch), batch["G_gt"])["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]
    trainer = Trainer(
        max_epochs=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        accelerator="cpu",
    )
    metrics = trainer.validate(model, _loader(batch), verbose=False)[0]
    assert {"val/regression/rte", "val/regression/rre", "val/regression/rre_geodesic", "val/regression/success"} <= set(
        metrics
    )
    assert model.registration_errors["val"]["regression"]["rte"].shape == (4,)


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


def _halfway(G: torch.Tensor) -> torch.Tensor:
    """The 2D pose with half of ``G``'s yaw and half of its camera centre: a
    classifier whose labels are pulled towards the identity (the middle of its
    training perturbations)."""
    yaw = torch.atan2(G[:, 0, 2], G[:, 2, 2])
    centre = -(G[:, :3, :3].transpose(1, 2) @ G[:, :3, 3:])[..., 0]
    return pose_from_centre(yaw / 2, centre[:, [0, 2]] / 2)


def test_every_registration_model_solves_the_batches_the_base_rule_names():
    from deepi2p.models import DirectRegression, MatchNet2D3D
    from deepi2p.solvers import GridPnPSolver, InverseProjectionSolver

    model = tiny_model(
        solvers=[InverseProjectionSolver(), GridPnPSolver()], solve_every_n_epochs=2, max_solve_batches=1
    )
    # epoch 0 of every 2nd: no validation solve; every test batch is solved
    assert not model.should_solve("val", 0) and model.should_solve("test", 5)
    model.solve_every_n_epochs = 1
    assert model.should_solve("val", 0) and not model.should_solve("val", 1)
    assert not tiny_model(solvers=[]).should_solve("test", 0)  # nothing to solve with
    assert MatchNet2D3D(max_solve_batches=2).should_solve("val", 1) and not MatchNet2D3D(
        max_solve_batches=2
    ).should_solve("val", 2)
    parts = tiny_parts()
    assert DirectRegression(parts["point_encoder"], parts["image_encoder"]).should_solve("val", 100)
    with pytest.raises(ValueError, match="unique"):
        tiny_model(solvers=[GridPnPSolver(), GridPnPSolver()])


def test_reclassify_passes_undo_a_classifier_pulled_towards_the_identity(monkeypatch):
    from deepi2p.geometry import registration_errors
    from deepi2p.solvers import PAPER_COST, InverseProjectionSolver

    image_size = (64, 128)
    batch = make_batch(B=2, N=4096, seed=5, image_size=image_size)
    # a large true pose in the 2D family: yaw 0.5 rad, the camera 3-4 m from the origin
    G_gt = yaw_translation_pose(torch.tensor([0.5, -0.5]), torch.tensor([[3.0, 0.0, -2.0], [-2.0, 0.0, 3.0]]))
    batch["G_gt"] = G_gt
    batch["image"] = torch.rand(2, 3, *image_size)

    def biased_forward(b):
        # labels of the halfway pose of the batch's own G_gt (moved along by each pass)
        inside = frustum_labels(b["points"], _halfway(b["G_gt"]), b["K"], image_size).float()
        logits = torch.stack([1 - inside, inside], 1) * 8 - 4
        return {"frustum_logits": logits, "grid_logits": torch.zeros(len(inside), 2, inside.shape[1])}

    def solve(passes, radius=2.0):
        solver = InverseProjectionSolver(**PAPER_COST)
        model = tiny_model(solvers=[Reclassified(solver, passes, radius) if passes else solver])
        monkeypatch.setattr(model, "forward", biased_forward)
        _, results, _ = model.solve(batch, biased_forward(batch), 0)
        (result,) = results.values()
        assert result.success.all()
        return registration_errors(result.pose, G_gt)

    once = solve(0)
    assert (once["rre"] > 10).all() and (once["rte"] > 1.0).all()  # half of the pose is missing
    thrice = solve(3)  # each pass halves the error: 1/16 of it left
    assert (thrice["rre"] < 3).all() and (thrice["rte"] < 0.5).all(), thrice
    full = solve(3, radius=None)  # the passes' local search finds what the full one does
    assert (full["rte"] - thrice["rte"]).abs().max() < 0.05 and (full["rre"] - thrice["rre"]).abs().max() < 0.2
    # with a label source there is no classifier to ask again: one solve
    model = tiny_model(solvers=[Reclassified(InverseProjectionSolver(**PAPER_COST), 3)])
    model.forward = biased_forward
    (result,) = model.solve(batch, {}, 0, labels=lambda b, i: predicted_labels(biased_forward(b)))[1].values()
    assert torch.allclose(registration_errors(result.pose, G_gt)["rre"], once["rre"])
    # logged under the inner solver's name; its config rebuilds it
    wrapped = Reclassified(InverseProjectionSolver(dof="2d"), 2, None)
    assert wrapped.name == "InverseProjection2D" and wrapped.label_kind == "frustum"
    rebuilt = Reclassified(**wrapped.config["init_args"])
    assert rebuilt.config == wrapped.config and rebuilt.solver.dof == "2d"
    with pytest.raises(ValueError, match="passes"):
        Reclassified(InverseProjectionSolver(), 0)
    with pytest.raises(ValueError, match="radius"):
        Reclassified(InverseProjectionSolver(), 1, 0.0)


@pytest.mark.slow
def test_fit_learns_the_frustum_through_the_modules_own_step_and_optimiser(tiny_world, tmp_path, one_thread):
    # Trainer.fit of the real DeepI2P (the demo's parts, narrower): its
    # training_step, loss weights and configure_optimizers lower the loss
    # on the training frames and lift frustum accuracy well above labelling
    # every point outside. A step that returns loss * 0 fails here. One
    # thread, a rate of 2e-3 and margins that hold on AVX-512 and AVX2 CPUs
    # (60 steps at 3e-3 with two threads on an AVX2 CPU end on a loss spike,
    # the validation loss above its start).
    from deepi2p.datasets import Augmentation, Preprocessing, SyntheticDataModule

    seed_everything(0)
    settings = dict(
        pairing="same_frame",
        batch_size=3,
        num_workers=0,
        preprocessing=Preprocessing(
            num_points=1024, num_nodes1=32, num_nodes2=16, image_size=(64, 256), image_scale=0.25
        ),
        augmentation=Augmentation(rotation_range=(0.0, 0.3, 0.0), translation_range=(1.0, 0.0, 1.0)),
    )
    # trained on sequence 00 and scored on it: fit takes its own splits (no two share a place)
    train = SyntheticDataModule(str(tiny_world), num_sequences=3, **settings)
    data = SyntheticDataModule(str(tiny_world), num_sequences=3, val_sequences=["00"], **settings)
    model = DeepI2P(
        SONetEncoder(num_nodes=(32, 16), channels=(16, 32, 64)),
        ResNetEncoder("resnet10", channels=(32, 64, 64)),
        AttentionFusion((64, 256), node_channels=(16, 32), global_channels=64, hidden=32),
        Decoder(point_channels=(16, 32, 64), image_channels=(32, 64, 64), channels=(64, 32, 32)),
        image_size=(64, 256),
        schedule=Schedule(lr=2e-3),
    )
    quiet = dict(
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    before = Trainer(**quiet).validate(model, datamodule=data, verbose=False)[0]
    Trainer(max_steps=60, limit_val_batches=0, **quiet).fit(model, datamodule=train)
    after = Trainer(**quiet).validate(model, datamodule=data, verbose=False)[0]
    data.setup("validate")
    inside = torch.cat([b["frustum_label"].float() for b in data.val_dataloader()]).mean().item()
    # measured: 0.51-0.53 x the start, accuracy 94.4-95.9%, IoU 0.57-0.64
    assert after["val/loss"] < 0.7 * before["val/loss"], (before, after)
    assert after["val/frustum_acc"] > (1 - inside) + 0.25 * inside, (
        after,
        inside,
    )  # a quarter of the inside points won back
    assert after["val/frustum_iou"] > 0.3


def test_evaluate_runs_the_modules_own_test_loop(tiny_world):
    # `deepi2p evaluate` and the test hook are one loop: evaluate's summary is
    # what Trainer.test logs for the same model and labels, and its rows hold
    # every pair of every solver once.
    from deepi2p.datasets import Augmentation, Preprocessing, SyntheticDataModule
    from deepi2p.evaluate import evaluate
    from deepi2p.solvers import GridPnPSolver, InverseProjectionSolver, OracleLabels, SolverSchedule

    data = SyntheticDataModule(
        str(tiny_world),
        num_sequences=3,
        val_sequences=["01"],
        test_sequences=["02"],
        pairing="same_frame",
        preprocessing=Preprocessing(
            num_points=1024, num_nodes1=32, num_nodes2=16, image_size=(32, 64), image_scale=0.125
        ),
        augmentation=Augmentation(rotation_range=(0.0, 0.3, 0.0), translation_range=(1.0, 0.0, 1.0)),
        batch_size=4,
        num_workers=0,
    )
    schedule = SolverSchedule(grid_size=5, subsample=512, coarse_iterations=5, refine_top=2, iterations=5)
    model = tiny_model(solvers=[InverseProjectionSolver(num_inits=4, schedule=schedule), GridPnPSolver()])
    labels = OracleLabels(flip_rate=0.05)
    summary, rows, first = evaluate(model, data, "test", labels=labels)
    model.label_source = labels
    quiet = dict(
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    logged = Trainer(**quiet).test(model, datamodule=data, verbose=False)[0]
    pairs = len(data.test_dataloader().dataset)
    assert set(summary["solvers"]) == {solver.name for solver in model.solvers}
    for name, entry in summary["solvers"].items():
        assert entry["n"] == pairs
        for key, logged_key in (("success_rate", "success"), ("rte_mean", "rte"), ("rre_mean", "rre")):
            assert entry[key] == pytest.approx(float(logged[f"test/{name}/{logged_key}"]), rel=1e-5), (name, key)
    assert len(rows) == pairs * len(model.solvers)
    # each pair's errors recomputed here from its two poses, apart from deepi2p.geometry:
    # the rows and the summary agree with them (a wrong error formula fails here)
    for name, entry in summary["solvers"].items():
        mine = [row for row in rows if row["solver"] == name]
        own = np.array([_errors_from_poses(row) for row in mine])  # rte, rre, rre_geodesic
        assert own[:, 0].max() > 0.01 and own[:, 1].max() > 0.1, "nothing to tell a formula by"
        assert np.allclose([[row["rte"], row["rre"], row["rre_geodesic"]] for row in mine], own, rtol=1e-6, atol=1e-6)
        success = (own[:, 0] < 2.0) & (own[:, 1] < 5.0) & np.array([row["solver_success"] for row in mine])
        assert [row["success"] for row in mine] == success.tolist()
        assert entry["success_rate"] == pytest.approx(success.mean())
        assert entry["failure_rate"] == pytest.approx(sum(not row["solver_success"] for row in mine) / pairs)
        for column, key in enumerate(("rte", "rre", "rre_geodesic")):
            assert entry[f"{key}_mean"] == pytest.approx(own[:, column].mean(), rel=1e-6)
            assert entry[f"{key}_median"] == pytest.approx(np.sort(own[:, column])[(pairs - 1) // 2], rel=1e-6)
        assert entry["rte_std"] == pytest.approx(own[:, 0].std(), rel=1e-6)
    assert 0.9 < summary["frustum_accuracy"] < 1.0  # the oracle's labels after 5% flips
    assert first["frustum"].shape == first["batch"]["frustum_label"].shape


def test_the_per_pair_rows_and_the_summary_recompute_from_the_pairs_poses():
    # poses drawn here (scipy), solved by a stand-in model: the rows and the
    # summary must be what the published definitions give for them
    from scipy.spatial.transform import Rotation

    from deepi2p.models import Schedule
    from deepi2p.models.registration_module import RegistrationModule

    rng = np.random.default_rng(0)

    def poses(n: int, degrees: float, metres: float) -> torch.Tensor:
        G = np.tile(np.eye(4), (n, 1, 1))
        G[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, np.radians(degrees), (n, 3))).as_matrix()
        G[:, :3, 3] = rng.normal(0, metres, (n, 3))
        return torch.from_numpy(G)

    truth = poses(12, 60.0, 5.0)
    truth[11] = poses(1, 0.5, 0.3)[0]  # a failure whose identity lies within 2 m / 5 deg is still no success
    predicted = truth @ poses(12, 1.5, 0.8)  # some within 2 m / 5 deg, some not
    solved = torch.tensor([True] * 10 + [False] * 2)

    class Solved(RegistrationModule):
        def solve(self, batch, out, batch_idx, labels=None):
            return {}, {"s": SolverResult(predicted.float(), torch.zeros(12), solved)}, {"s": 0.0}

    model = Solved(["s"], Schedule())
    model.record_solve("test", {"G_gt": truth.float()}, None, 0)
    model._log_registration("test")
    rows = model.records["test"].rows(model.registration_errors["test"])
    own = np.array([_errors_from_poses(row) for row in rows])
    assert [row[f"G_gt_{i}{j}"] for row in rows for i in range(4) for j in range(4)] == pytest.approx(
        truth.float().flatten().tolist()
    )
    # a failed solve is scored at the identity: the truth's own offset
    assert own[10:, 0] == pytest.approx(truth[10:, :3, 3].norm(dim=-1).numpy(), rel=1e-6)
    assert np.allclose([[row["rte"], row["rre"], row["rre_geodesic"]] for row in rows], own, rtol=1e-5, atol=1e-4)
    success = (own[:, 0] < 2.0) & (own[:, 1] < 5.0) & solved.numpy()
    assert 0 < success.sum() < 10 and own[11, 0] < 2.0 and own[11, 1] < 5.0
    assert [row["success"] for row in rows] == success.tolist()
    summary = model.registration_results["test"]["s"]
    assert summary["success_rate"] == pytest.approx(success.mean()) and summary["failure_rate"] == pytest.approx(2 / 12)
    for column, key in enumerate(("rte", "rre", "rre_geodesic")):
        assert summary[f"{key}_mean"] == pytest.approx(own[:, column].mean(), rel=1e-5)
        assert summary[f"{key}_std"] == pytest.approx(own[:, column].std(), rel=1e-4)
        assert summary[f"{key}_median"] == pytest.approx(np.sort(own[:, column])[5], rel=1e-5)


def _errors_from_poses(row: dict) -> tuple[float, float, float]:
    """RTE, RRE (Euler-sum 'xzy') and the geodesic RRE of a per-pair row's
    ``G_pred_ij`` / ``G_gt_ij``, by the published definitions, in numpy."""
    from scipy.spatial.transform import Rotation

    pred, truth = (np.array([[row[f"{p}_{i}{j}"] for j in range(4)] for i in range(4)]) for p in ("G_pred", "G_gt"))
    # inv(G_pred) @ G_gt, with the rigid inverse written out
    rotation = pred[:3, :3].T @ truth[:3, :3]
    translation = pred[:3, :3].T @ (truth[:3, 3] - pred[:3, 3])
    euler = Rotation.from_matrix(rotation).as_euler("xzy", degrees=True)
    geodesic = math.degrees(math.acos(np.clip((np.trace(rotation) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(translation)), float(np.abs(euler).sum()), geodesic


def test_settings_written_before_the_groups_are_read_into_them():
    # a model's lr / loss / MatchNet branch settings became groups; old checkpoints and run configs read into them
    from deepi2p import upgrade
    from deepi2p.build import SHIPPED_WEIGHTS
    from deepi2p.components import as_instance
    from deepi2p.models import Descriptors, Keypoints, MatchNet2D3D, Triplets

    old = {"image_size": [32, 64], "lr": 5e-4, "lr_step_epochs": 3, "frustum_loss": "ce", "grid_weight": 2.0}
    new = upgrade.model_settings(old)
    assert new == {
        "image_size": [32, 64],
        "schedule": {"lr": 5e-4, "step_epochs": 3},
        "loss": {"frustum": "ce", "grid_weight": 2.0},
    }
    assert upgrade.model_settings(new) is new and "lr" in old  # today's settings untouched, the old mapping kept
    matchnet = MatchNet2D3D(
        **upgrade.model_settings({"descriptor_dim": 8, "max_keypoints_2d": 10, "margin": 0.3, "ratio": 0.9})
    )
    assert (matchnet.descriptors, matchnet.keypoints, matchnet.triplets, matchnet.ratio) == (
        Descriptors(dim=8),
        Keypoints(max_2d=10),
        Triplets(margin=0.3),
        0.9,
    )
    config = {"model": {"class_path": "deepi2p.models.DeepI2P", "init_args": {"lr": 0.002, "lr_step_epochs": 4}}}
    assert upgrade.config(config)["model"]["init_args"] == {"schedule": {"lr": 0.002, "step_epochs": 4}}
    # the shipped weights were written before the groups
    assert "lr_step_epochs" in torch.load(SHIPPED_WEIGHTS, map_location="cpu", weights_only=True)["hyper_parameters"]
    shipped = DeepI2P.load_from_checkpoint(SHIPPED_WEIGHTS, map_location="cpu", weights_only=True)
    assert shipped.schedule == Schedule(lr=0.002, step_epochs=4) and shipped.loss == ClassifierLoss()
    # the solvers it records had a grid cell option, now the one GRID_CELL: register still builds its best one
    from deepi2p.build import read_checkpoint
    from deepi2p.register import checkpoint_solver

    config, why = checkpoint_solver(read_checkpoint(str(SHIPPED_WEIGHTS)))
    assert (
        why.startswith("the checkpoint's best validated solver") and "cell" not in config["init_args"]["frustum_cost"]
    )
    assert shipped.solvers[0].name == "InverseProjectionCells2D"
    with pytest.raises(TypeError, match="cell"):  # another cell size is refused, not ignored
        as_instance(
            upgrade.solver_settings({"class_path": "deepi2p.solvers.GridPnPSolver", "init_args": {"cell": 16}}),
            PoseSolver,
        )


def test_a_model_scored_with_other_solvers_logs_theirs():
    from deepi2p.solvers import GridPnPSolver, InverseProjectionSolver

    # bench_paper_protocol scores one checkpoint with Table 1's solvers; register with the one it is given
    model = tiny_model(solvers=[InverseProjectionSolver(num_inits=2)])
    model.replace_solvers([GridPnPSolver(), InverseProjectionSolver(dof="3d", num_inits=2)])
    quiet = dict(
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    logged = Trainer(**quiet).test(model, _loader(make_batch(N=256)), verbose=False)[0]
    assert {key for key in logged if key.endswith("/success")} == {
        "test/success",
        "test/GridPnPSolver/success",
        "test/InverseProjection3D/success",
    }
    with pytest.raises(ValueError, match="unique"):
        model.replace_solvers([GridPnPSolver(), GridPnPSolver()])
    parts = tiny_parts("none")
    with pytest.raises(TypeError, match="takes no solvers"):
        DirectRegression(parts["point_encoder"], parts["image_encoder"]).replace_solvers([])
