"""The files in configs/: each parses, the overlays compose, the splits share no frame or place."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest
import yaml

from deepi2p.cli import main
from deepi2p.datasets import SyntheticDataModule

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
BASE_CONFIGS = ["kitti.yaml", "kitti_sample_finetune.yaml", "oxford.yaml", "synthetic.yaml", "synthetic_paper.yaml"]
OVERLAYS = ["no_attention.yaml", "grid_pnp.yaml", "solver_3d.yaml", "regression.yaml"]

# Table 1's other families, overlaid on the protocol's config (in this order)
BASELINE_OVERLAYS = {
    "monodepth.yaml": ("monodepth.yaml",),
    "monodepth_self_supervised.yaml": ("monodepth.yaml", "monodepth_self_supervised.yaml"),
    "matchnet.yaml": ("matchnet.yaml",),
}


def print_config(capsys, *configs: str, extra: tuple[str, ...] = ()) -> dict:
    args = ["fit"]
    for config in configs:
        args += ["--config", str(CONFIGS / config)]
    with pytest.raises(SystemExit) as exit_info:
        main([*args, *extra, "--print_config"])
    assert exit_info.value.code in (0, None)
    return yaml.safe_load(capsys.readouterr().out)


def test_every_config_file_is_covered():
    assert sorted(p.name for p in CONFIGS.glob("*.yaml")) == sorted(
        BASE_CONFIGS
        + OVERLAYS
        + list(BASELINE_OVERLAYS)
        + [
            "synthetic_to_real.yaml",
            "synthetic_paper_to_real.yaml",
            "pretrained.yaml",
            "shipped_finetune.yaml",
            "synthetic_paper_nearby.yaml",
            "kitti_real_dev.yaml",
            "kitti_raw.yaml",
            "synthetic_winding.yaml",
            "cloud_only.yaml",
            "mixed_real.yaml",
        ]
    )


def test_the_dev_set_overlay_declares_its_one_intersection_a_place(capsys, kitti_dev):
    from lightning.pytorch.cli import instantiate_class

    from deepi2p.errors import DatasetError

    data = print_config(capsys, "synthetic_paper.yaml", "shipped_finetune.yaml", "kitti_real_dev.yaml")["data"]
    assert data["init_args"]["root"] == "../shared/data/kitti_real_dev"
    init = dict(
        data["init_args"],
        root=str(kitti_dev),
        train_sequences=["00", "01"],
        val_sequences=["06"],
        test_sequences=["07"],
    )
    module = instantiate_class((), {"class_path": data["class_path"], "init_args": init})
    with pytest.raises(DatasetError, match="train and val share the place of 01"):
        module.check_splits("fit")
    assert module.places("val") == module.places("train")[1:] == ["kitti_real_dev/01"]


def test_the_mixed_recipe_trains_on_the_winding_world_and_every_shared_real_frame(capsys):
    resolved = print_config(capsys, "synthetic_paper.yaml", "mixed_real.yaml")
    data = resolved["data"]
    assert data["class_path"] == "deepi2p.datasets.MixedDataModule"
    parts = {Path(part["init_args"]["root"]).name: part["init_args"] for part in data["init_args"]["parts"]}
    assert list(parts) == ["synthetic_winding", "kitti_real_dev", "kitti_real_sample", "kitti_raw_drive"]
    assert parts["synthetic_winding"]["layout"] == "winding" and parts["kitti_real_dev"]["places"] == {"06": "01"}
    assert len(parts["kitti_real_dev"]["train_sequences"]) == 21
    first = parts["synthetic_winding"]["preprocessing"]
    for name, part in parts.items():
        # one network input for every part (the model's is the first part's, linked)
        assert part["preprocessing"] == first, name
        assert part["augmentation"]["mirror"] == 0.5 and part["pairing"] == "same_frame"
        # the real frames all train: nothing is chosen or scored on them
        assert name == "synthetic_winding" or part["val_sequences"] == part["test_sequences"] == []
    shares = data["init_args"]["shares"]
    # half the world's, the rest by the real parts' places (20, 1, 1)
    assert abs(sum(shares) - 1) < 1e-3 and shares[0] == 0.5 and abs(shares[1] / shares[2] - 20) < 0.05
    assert resolved["trainer"]["callbacks"][-1]["init_args"]["checkpoint"].startswith("runs/synthetic_winding/")


def test_the_shipped_recipe_changes_the_world_and_schedule_and_pretrained_the_encoder_only(capsys):
    paper = print_config(capsys, "synthetic_paper.yaml")
    recipe = print_config(capsys, "synthetic_paper.yaml", "synthetic_paper_to_real.yaml")
    assert recipe["model"]["init_args"]["schedule"].pop("step_epochs") < paper["model"]["init_args"]["schedule"].pop(
        "step_epochs"
    )
    assert recipe["model"] == paper["model"]
    data, base = recipe["data"]["init_args"], paper["data"]["init_args"]
    assert data["realism"] is True and data["photometric"] is not None and data["root"] != base["root"]
    changed = ("root", "realism", "clutter_density", "photometric")
    assert {k: v for k, v in data.items() if k not in changed} == {k: v for k, v in base.items() if k not in changed}
    pretrained = print_config(capsys, "synthetic_paper.yaml", "synthetic_paper_to_real.yaml", "pretrained.yaml")
    encoder = pretrained["model"]["init_args"].pop("image_encoder")
    assert encoder["class_path"] == "deepi2p.models.EfficientNetLiteEncoder" and encoder["init_args"]["pretrained"]
    recipe["model"]["init_args"].pop("image_encoder")
    pretrained["model"]["init_args"]["schedule"].pop("step_epochs")
    assert pretrained["model"] == recipe["model"] and pretrained["data"] == recipe["data"]


# every config's data module (overlays that change the data on their base), and the root it is tried on
SPLIT_CONFIGS = {
    ("kitti.yaml",): "world",
    ("synthetic.yaml",): "world",
    ("synthetic_paper.yaml",): "world",
    ("synthetic.yaml", "synthetic_to_real.yaml"): "world",
    ("synthetic_paper.yaml", "synthetic_paper_to_real.yaml"): "world",
    ("kitti_sample_finetune.yaml",): "sample",
    ("synthetic_paper.yaml", "shipped_finetune.yaml"): "sample",
    ("synthetic_paper.yaml", "synthetic_paper_nearby.yaml"): "world",
    ("synthetic_paper.yaml", "synthetic_winding.yaml"): "world",
}


@pytest.fixture(scope="module")
def wide_world(tmp_path_factory) -> Path:
    """14 sequences of 2 frames: every sequence a config names (KITTI's 00-10, the paper world's 00-13)."""
    from deepi2p.synth import generate

    root = tmp_path_factory.mktemp("wide") / "world"
    generate(root, sequences=14, frames=2, seed=5, progress=False)
    return root


@pytest.mark.parametrize("configs", list(SPLIT_CONFIGS), ids="+".join)
def test_every_configs_splits_share_no_frame_and_no_place(configs, wide_world, kitti_sample, capsys):
    from lightning.pytorch.cli import instantiate_class

    data = print_config(capsys, *configs)["data"]
    init = dict(
        data["init_args"], root=str(wide_world if SPLIT_CONFIGS[configs] == "world" else kitti_sample), num_workers=0
    )
    if "realism" in init:  # the same splits on the one generated world
        init.update(realism=False, clutter_density=0.0)
    if "layout" in init:
        init["layout"] = "grid"
    if SPLIT_CONFIGS[configs] == "world":
        init["cameras"] = [2]  # the generated world renders camera 2 only
    module = instantiate_class((), {"class_path": data["class_path"], "init_args": init})
    module.setup("fit")  # refuses splits that share a frame or a place
    module.setup("test")

    def frames(loader) -> set[tuple[str, int]]:  # a split of none is no loader
        sequences = loader.dataset.sequences if loader != [] else []
        return {(sequence.name, int(frame)) for sequence in sequences for frame in sequence.frames}

    train, val, test = (
        frames(module.train_dataloader()),
        frames(module.val_dataloader()),
        frames(module.test_dataloader()),
    )
    assert train and not (train & val or train & test or val & test)
    # the sample is one street: its fine-tuning configs validate and test on none of it
    assert (val and test) if SPLIT_CONFIGS[configs] == "world" else not (val or test)


def test_the_nearby_overlay_changes_the_pairing_and_keeps_the_same_frame_models_steps(capsys):
    paper = print_config(capsys, "synthetic_paper.yaml")
    nearby = print_config(capsys, "synthetic_paper.yaml", "synthetic_paper_nearby.yaml")
    data, base = nearby["data"]["init_args"], paper["data"]["init_args"]
    assert (data["pairing"], data["cameras"], data["max_translation"], data["max_frame_gap"]) == (
        "nearby",
        [2, 3],
        10.0,
        40,
    )
    assert data["augmentation"].pop("translation_range") == [0.0, 0.0, 0.0]
    base["augmentation"].pop("translation_range")
    changed = ("pairing", "cameras")
    assert {k: v for k, v in data.items() if k not in changed} == {k: v for k, v in base.items() if k not in changed}
    # Two cameras double an epoch's pairs: the same steps in all and per rate step, the same network.
    cameras = len(data["cameras"]) / len(base["cameras"])
    assert nearby["trainer"]["max_epochs"] * cameras == paper["trainer"]["max_epochs"]
    steps = [config["model"]["init_args"]["schedule"].pop("step_epochs") for config in (nearby, paper)]
    assert steps[0] * cameras == steps[1]
    assert nearby["model"] == paper["model"]


def test_a_two_camera_config_on_a_world_of_camera_2_says_how_to_render_camera_3(wide_world):
    from deepi2p.datasets import SyntheticDataModule
    from deepi2p.errors import DatasetError

    module = SyntheticDataModule(
        str(wide_world), num_sequences=14, frames=2, world_seed=5, cameras=[2, 3], num_workers=0
    )
    with pytest.raises(
        DatasetError, match=r"no images of camera 3.*deepi2p synth --out .* --cameras 2 3 --sequences 14"
    ):
        module.setup("fit")


def test_the_synthetic_to_real_overlay_changes_the_world_and_the_images_only(capsys):
    demo, real = (
        print_config(capsys, "synthetic.yaml"),
        print_config(capsys, "synthetic.yaml", "synthetic_to_real.yaml"),
    )
    assert real["model"] == demo["model"]
    data = real["data"]["init_args"]
    assert (
        data["realism"] is True and data["clutter_density"] == 0.5 and data["root"] != demo["data"]["init_args"]["root"]
    )
    assert data["photometric"]["class_path"] == "deepi2p.datasets.PhotometricAugmentation"
    assert {k: v for k, v in data.items() if k not in ("root", "realism", "clutter_density", "photometric")} == {
        k: v
        for k, v in demo["data"]["init_args"].items()
        if k not in ("root", "realism", "clutter_density", "photometric")
    }


@pytest.mark.parametrize("overlay", BASELINE_OVERLAYS)
def test_baseline_overlays_compose_on_the_protocol(capsys, overlay):
    resolved = print_config(capsys, "synthetic_paper.yaml", *BASELINE_OVERLAYS[overlay])
    model, data = resolved["model"], resolved["data"]["init_args"]
    assert data["augmentation"]["translation_range"] == [10.0, 0.0, 10.0]  # the protocol's data, kept
    if overlay == "matchnet.yaml":
        assert model["class_path"] == "deepi2p.models.MatchNet2D3D"
        assert data["augmentation"]["rotation_range"] == [0.0, 0.0, 0.0]  # trained as the original, without rotation
        # its solver seat holds RANSAC EPnP on the matches, not the base config's inverse projection
        assert [s["class_path"] for s in model["init_args"]["solvers"]] == ["deepi2p.solvers.MatchPnPSolver"]
        return
    assert model["class_path"] == "deepi2p.models.MonoDepthRegistration" and data["depth"] is True
    assert [r["class_path"] for r in model["init_args"]["registrations"]] == [
        "deepi2p.solvers.GroundTruthICP",
        "deepi2p.solvers.FeatureRANSAC",
    ]
    if overlay == "monodepth_self_supervised.yaml":
        assert model["init_args"]["supervised_weight"] == 0.0 and data["context_offsets"] == [-1, 1]


def test_batch_limits_of_1_mean_one_batch(capsys, tmp_path):
    # Lightning types limit_*_batches float-first, so the parser used to read
    # `1` as 1.0 (every batch); int 1 is one batch, 1.0 still all of them
    overlay = tmp_path / "limits.yaml"
    overlay.write_text("trainer:\n  limit_test_batches: 1\n  limit_predict_batches: 3\n")
    resolved = print_config(
        capsys,
        "synthetic.yaml",
        str(overlay),
        extra=("--trainer.limit_val_batches", "1", "--trainer.limit_train_batches", "1.0"),
    )["trainer"]
    assert resolved["limit_val_batches"] == 1 and isinstance(resolved["limit_val_batches"], int)
    assert resolved["limit_test_batches"] == 1 and isinstance(resolved["limit_test_batches"], int)
    assert resolved["limit_predict_batches"] == 3 and isinstance(resolved["limit_predict_batches"], int)
    assert resolved["limit_train_batches"] == 1.0 and isinstance(resolved["limit_train_batches"], float)
    assert resolved["max_epochs"] == 44  # the rest of the Trainer's arguments pass through


@pytest.mark.parametrize("config", BASE_CONFIGS)
def test_base_configs_parse(capsys, config):
    resolved = print_config(capsys, config)
    assert resolved["model"]["class_path"] == "deepi2p.models.DeepI2P"
    assert resolved["data"]["class_path"].startswith("deepi2p.datasets.")


def test_the_fine_tuning_config_takes_the_demos_network_and_scores_nothing_of_its_street(capsys):
    demo, tune = print_config(capsys, "synthetic.yaml"), print_config(capsys, "kitti_sample_finetune.yaml")
    schedule = ("schedule", "solving")
    drop = lambda model: {k: v for k, v in model["init_args"].items() if k not in schedule}  # noqa: E731
    assert drop(tune["model"]) == drop(demo["model"])  # the demo's weights fit it
    data = tune["data"]["init_args"]
    assert data["preprocessing"] == demo["data"]["init_args"]["preprocessing"] | {
        "image_cache_mb": data["preprocessing"]["image_cache_mb"]
    }
    assert data["train_sequences"] == ["00"] and data["val_sequences"] == data["test_sequences"] == []
    # InitWeights last: the command line's `--trainer.callbacks.init_args.checkpoint` reaches it
    tune = print_config(
        capsys, "kitti_sample_finetune.yaml", extra=("--trainer.callbacks.init_args.checkpoint", "other.ckpt")
    )
    callbacks = {c["class_path"]: c.get("init_args", {}) for c in tune["trainer"]["callbacks"]}
    assert callbacks["deepi2p.callbacks.InitWeights"] == {"checkpoint": "other.ckpt"}


@pytest.mark.parametrize("config", ["kitti.yaml", "oxford.yaml"])
def test_real_data_configs_use_the_robust_solver_options(capsys, config):
    # the solver's defaults, what `deepi2p register` takes for a checkpoint without a validated solver
    from deepi2p.solvers import ROBUST_OPTIONS

    solvers = print_config(capsys, config)["model"]["init_args"]["solvers"]
    assert [s["class_path"].rsplit(".", 1)[1] for s in solvers] == ["InverseProjectionSolver"] * 2 + ["GridPnPSolver"]
    # the same options on grid labels, logged beside it
    for solver, grid in zip(solvers, (False, True)):
        assert {k: solver["init_args"][k] for k in ROBUST_OPTIONS} == ROBUST_OPTIONS
        assert solver["init_args"]["grid_cells"] is grid and solver["init_args"]["dof"] == "2d"


@pytest.mark.parametrize("overlay", OVERLAYS)
def test_overlays_compose_on_kitti(capsys, overlay):
    resolved = print_config(capsys, "kitti.yaml", overlay)
    model = resolved["model"]
    if overlay == "no_attention.yaml":
        assert model["init_args"]["fusion"]["class_path"] == "deepi2p.models.NoFusion"
    elif overlay == "grid_pnp.yaml":
        assert [s["class_path"] for s in model["init_args"]["solvers"]] == ["deepi2p.solvers.GridPnPSolver"]
    elif overlay == "solver_3d.yaml":
        solvers = model["init_args"]["solvers"]
        assert [s["init_args"]["dof"] for s in solvers] == ["2d", "3d"]
        assert all(s["init_args"]["grid_cells"] for s in solvers)  # 3D on frustum labels alone loses pitch and roll
    else:
        assert model["class_path"] == "deepi2p.models.DirectRegression"
        assert model["init_args"]["image_encoder"]["init_args"]["arch"] == "resnet34"


def test_component_swapped_from_the_command_line_by_short_name(capsys):
    resolved = print_config(capsys, "synthetic.yaml", extra=("--model.init_args.fusion", "NoFusion"))
    assert resolved["model"]["init_args"]["fusion"]["class_path"] == "deepi2p.models.NoFusion"


@pytest.mark.parametrize(
    "config", ["kitti.yaml", "oxford.yaml", "synthetic.yaml", "synthetic_paper.yaml", "kitti_sample_finetune.yaml"]
)
def test_a_config_states_its_image_size_and_node_counts_once_in_its_data(config):
    # the data's preprocessing states them; the model, its point encoder and
    # fusion take them from it, the fusion and decoder their widths from the encoders
    from deepi2p.build import build

    text = (CONFIGS / config).read_text()
    assert text.count("image_size:") == text.count("num_nodes1:") == 1 and "num_nodes:" not in text
    assert not re.search(r"(node_channels|global_channels|point_channels|image_channels):|&|\*\w", text)
    built = build(CONFIGS / config, pretrained=False)
    model, data = built.model, built.data.options["preprocessing"]
    assert model.image_size == model.fusion.image_size == tuple(data.image_size)
    assert model.point_encoder.num_nodes == (data.num_nodes1, data.num_nodes2)
    assert model.decoder.point_channels == model.point_encoder.out_channels


@pytest.mark.parametrize("config", ["synthetic.yaml", "synthetic_paper.yaml"])
def test_synthetic_configs_validate_and_test_on_different_sequences(config):
    import yaml

    init = yaml.safe_load((REPO / "configs" / config).read_text())["data"]["init_args"]
    module = SyntheticDataModule(**init)
    train, val, test = (set(module.sequences[split]) for split in ("train", "val", "test"))
    assert val and test and not val & test and not (val | test) & train, module.sequences


@pytest.mark.parametrize("config", sorted(p.name for p in (REPO / "configs").glob("*.yaml")))
def test_no_config_chooses_a_checkpoint_by_a_test_metric(config):
    # checkpoints are chosen on validation (or not at all: the demo scores its
    # final weights); a monitor on test/ would select on the test split
    import yaml

    text = (REPO / "configs" / config).read_text()
    monitors = []

    def walk(node):
        if isinstance(node, dict):
            monitors.extend(v for k, v in node.items() if k == "monitor")
            for value in node.values():
                walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)

    walk(yaml.safe_load(text))
    assert all(isinstance(m, str) and m.startswith(("val/", "train/")) for m in monitors), monitors
    assert "test/" not in text


def test_the_documented_nearby_override_parses_into_the_paper_pairs():
    # configs/synthetic_paper.yaml's header: the nearby pairing with no shift
    # beyond the frames' own offset, given on the command line
    from deepi2p.build import build

    data = build(
        REPO / "configs" / "synthetic_paper.yaml",
        overrides=["--data.init_args.pairing", "nearby", "--data.init_args.augmentation.translation_range", "[0,0,0]"],
        pretrained=False,
    ).data
    assert data.options["pairing"] == "nearby"
    assert data.options["augmentation"].translation_range == (0.0, 0.0, 0.0)
    assert data.options["augmentation"].rotation_range == (
        0.0,
        math.pi,
        0.0,
    )  # the rest of the config's augmentation kept
