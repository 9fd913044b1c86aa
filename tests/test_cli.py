import csv
import json
import math
import re
from pathlib import Path

import pytest
import torch
import yaml

from deepi2p.cli import main
from tests.conftest import tiny_fit_args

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
        ]
    )


def test_a_checkpoints_training_places_come_from_its_recorded_data_module():
    from deepi2p.datasets.datamodules import training_places

    recorded = {
        "_class_path": "deepi2p.datasets.KittiDataModule",
        "root": "/data/odometry",
        "train_sequences": ["00", "06"],
        "places": {"06": "01"},
    }
    assert training_places({"datamodule_hyper_parameters": recorded}) == ["odometry/00", "odometry/01"]
    assert training_places({}) is None  # not recorded: unknown
    assert training_places({"datamodule_hyper_parameters": {**recorded, "no_such_setting": 1}}) is None
    assert (
        training_places({"datamodule_hyper_parameters": {**recorded, "_class_path": "deepi2p.datasets.NoSuchModule"}})
        is None
    )


def test_the_dev_set_overlay_declares_its_one_intersection_a_place(capsys, kitti_dev):
    from lightning.pytorch.cli import instantiate_class

    from deepi2p.datasets import DatasetError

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
    from deepi2p.datasets import DatasetError, SyntheticDataModule

    module = SyntheticDataModule(
        str(wide_world), num_sequences=14, frames=2, world_seed=5, cameras=[2, 3], num_workers=0
    )
    with pytest.raises(
        DatasetError, match=r"no images of camera 3.*deepi2p synth --out .* --cameras 2 3 --sequences 14"
    ):
        module.setup("fit")


def test_fit_refuses_a_validation_split_that_shares_frames_with_test(tiny_world):
    from deepi2p.datasets import DatasetError, KittiDataModule

    module = KittiDataModule(
        str(tiny_world),
        pairing="same_frame",
        cameras=[2],
        train_sequences=["00"],
        val_sequences=["01:0-2"],
        test_sequences=["01:2-5"],
        num_workers=0,
    )
    with pytest.raises(DatasetError, match="val and test share frames of 01:0-2"):
        module.setup("fit")
    with pytest.warns(UserWarning, match="share"):
        module.setup("validate")


@pytest.mark.parametrize(
    ("splits", "shared"),
    [
        ((["00", "09"], ["01"], ["09", "10"]), "train and test share frames of 09"),
        ((["00:0-2"], ["01"], ["00:3-5"]), "train and test share the place of 00"),
        ((["00"], ["00:3-5"], ["02"]), "train and val share frames of 00"),
        ((["00"], ["01"], ["06"]), "val and test share the place of 01"),  # 06 declared the place of 01
    ],
)
def test_fit_refuses_any_two_splits_that_share_a_frame_or_a_declared_place(tiny_world, splits, shared):
    from deepi2p.datasets import DatasetError, KittiDataModule

    train, val, test = splits
    module = KittiDataModule(
        str(tiny_world),
        train_sequences=train,
        val_sequences=val,
        test_sequences=test,
        places={"06": "01"},
        num_workers=0,
    )
    with pytest.raises(DatasetError, match=shared):
        module.check_splits("fit")
    with pytest.warns(UserWarning, match=shared):
        module.check_splits("test")
    apart = KittiDataModule(
        str(tiny_world), train_sequences=["00"], val_sequences=["01"], test_sequences=["02:0-2"], places={"06": "01"}
    )
    apart.check_splits("fit")
    assert apart.places("test") == [f"{tiny_world.name}/02"] and apart.places("val") == [f"{tiny_world.name}/01"]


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
    schedule = ("schedule", "solve_every_n_epochs", "max_solve_batches")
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


def test_unknown_component_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", "--config", str(CONFIGS / "synthetic.yaml"), "--model.init_args.fusion", "NoFusoin"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    # one line naming the key, the name and the valid choices
    assert (
        err == "deepi2p: error: model.init_args.fusion: no Fusion 'NoFusoin'; choose one of AttentionFusion, NoFusion\n"
    )


def test_unknown_solver_in_yaml_is_one_line_with_the_choices(tmp_path, capsys):
    config = tmp_path / "typo.yaml"
    config.write_text("model:\n  init_args:\n    solvers:\n      - class_path: GridPnPSolvr\n")
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", "--config", str(CONFIGS / "synthetic.yaml"), "--config", str(config)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "GridPnPSolvr" in err[0] and "GridPnPSolver, InverseProjectionSolver" in err[0], err


@pytest.mark.parametrize(
    "given, line",
    [
        # a data setting given as the DataModule's own argument names the group that holds it
        (
            ["--data.init_args.num_points", "5"],
            "data.init_args: SyntheticDataModule takes no 'num_points'; it is data.init_args.preprocessing.num_points",
        ),
        (
            ["--data.init_args.preprocessing.num_pointz", "5"],
            "data.init_args.preprocessing: Preprocessing has no 'num_pointz'; choose from num_points, image_size",
        ),
        (["--data.init_args.bogus", "5"], "data.init_args: SyntheticDataModule takes no 'bogus'"),
    ],
)
def test_an_argument_a_class_does_not_take_is_one_line(capsys, given, line):
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", "--config", str(CONFIGS / "synthetic.yaml"), *given])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"deepi2p: error: {line}"), err


def test_no_library_module_imports_the_cli():
    # the CLI is the roof: deepi2p/cli/ imports the library, never the reverse
    import ast

    package = REPO / "deepi2p"
    offenders = []
    for path in package.rglob("*.py"):
        if (package / "cli") in path.parents:
            continue
        # the package a relative import starts from: deepi2p.models for deepi2p/models/x.py
        parts = list(path.relative_to(REPO).with_suffix("").parts[:-1])
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = parts[: len(parts) - node.level + 1] if node.level else []
                modules = [".".join([*base, *([node.module] if node.module else [])])]
                modules += [f"{modules[0]}.{alias.name}" for alias in node.names]
            elif isinstance(node, ast.Import):
                modules = [alias.name for alias in node.names]
            else:
                continue
            if any(m == "deepi2p.cli" or m.startswith("deepi2p.cli.") for m in modules):
                offenders.append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert not offenders, offenders


def offline(monkeypatch, hub):
    """An empty torch hub cache and no network: a weights download fails at once."""
    from urllib.error import URLError

    def refuse(*args, **kwargs):
        raise URLError("offline (test)")

    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(hub))
    monkeypatch.setattr(torch.hub, "urlopen", refuse)


@pytest.mark.parametrize("command", ["fit", "evaluate"])
def test_a_value_a_component_rejects_is_one_line_naming_it(command, tmp_path, capsys):
    # the constructor's own error, not jsonargparse's dump of the whole config
    args = [
        command,
        "--config",
        str(CONFIGS / "kitti.yaml"),
        "--data.init_args.root",
        str(tmp_path),
        "--data.init_args.preprocessing.num_points",
        "6",
        "--model.init_args.image_encoder.init_args.pretrained",
        "false",
    ]
    code = main([*args, *(["--oracle", "true", "--output", str(tmp_path / "out")] if command == "evaluate" else [])])
    # (the last line: before it Lightning may log "Seed set to 0", or an earlier test's closed stream a logging error)
    err = capsys.readouterr().err
    assert code == 2 and err.splitlines()[-1] == (
        f"deepi2p {command}: error: Preprocessing: num_points 6 / num_nodes1 128 / "
        "num_nodes2 64: 128 nodes requested from 6 points"
    ), err
    assert "Union subtypes" not in err and "Given value" not in err


def test_a_value_of_the_wrong_type_is_one_line_naming_the_setting(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", "--config", str(CONFIGS / "synthetic.yaml"), "--data.init_args.batch_size", "eight"])
    assert exit_info.value.code == 2
    assert (
        capsys.readouterr().err
        == "deepi2p: error: data.init_args.batch_size: Expected a <class 'int'>. Got value: eight\n"
    )


def test_build_makes_a_configs_model_and_data_and_raises_one_line(tmp_path):
    from deepi2p.build import UserError, build
    from deepi2p.datasets import SyntheticDataModule
    from deepi2p.models import DeepI2P

    # a fit config's trainer, optimiser and seed are not the model's: read and left
    built = build(CONFIGS / "synthetic.yaml", overrides=["--data.init_args.batch_size", "3"], pretrained=False)
    assert isinstance(built.model, DeepI2P) and isinstance(built.data, SyntheticDataModule)
    assert built.data.batch_size == 3 and built.source == str(CONFIGS / "synthetic.yaml")
    for overrides, line in [
        (["--data.init_args.preprocessing.num_points", "6"], "Preprocessing: num_points 6"),
        (["--model.init_args.fusion", "NoFusoin"], "model.init_args.fusion: no Fusion 'NoFusoin'"),
    ]:
        with pytest.raises(UserError) as error:
            build(CONFIGS / "synthetic.yaml", overrides=overrides, pretrained=False)
        assert str(error.value).startswith(line) and "\n" not in str(error.value)
    with pytest.raises(UserError, match="config file not found"):
        build(tmp_path / "missing.yaml")


def test_fit_offline_without_imagenet_weights_says_where_to_put_them(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # the config's loggers make runs/synthetic before the model fails
    offline(monkeypatch, tmp_path / "hub")
    encoder = "--model.init_args.image_encoder.init_args."
    code = main(
        [
            "fit",
            "--config",
            str(CONFIGS / "synthetic.yaml"),
            f"{encoder}arch",
            "resnet18",
            f"{encoder}pretrained",
            "true",
            "--trainer.default_root_dir",
            str(tmp_path / "runs"),
        ]
    )
    err = capsys.readouterr().err
    # one line from the encoder, not jsonargparse's dump of the whole config
    assert code == 2 and "deepi2p fit: error: could not download the ImageNet weights of resnet18" in err
    assert str(tmp_path / "hub" / "checkpoints" / "resnet18-f37072fd.pth") in err
    # (not "Traceback": run after other tests, Lightning's log handler may hold
    # an earlier test's closed stream and print a logging error here)
    assert "Does not validate against any of the Union subtypes" not in err and "During handling" not in err


def test_top_level_help_and_unknown_subcommand(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in ("fit", "evaluate", "register", "synth", "prepare-oxford", "report"):
        assert name in out
    assert main(["frobnicate"]) == 2
    assert "unknown subcommand 'frobnicate'" in capsys.readouterr().err


@pytest.mark.slow
def test_fit_writes_logs_config_checkpoints_figures_then_evaluate(tiny_world, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    main(["fit", "--config", str(CONFIGS / "synthetic.yaml"), *tiny_fit_args(tiny_world, tmp_path / "runs")])
    run = tmp_path / "runs" / "synthetic" / "csv" / "version_0"
    log = (run / "metrics.csv").read_text()
    assert "train/loss" in log and "val/InverseProjectionCells2D/success" in log and "val/success" in log
    saved = yaml.safe_load((run / "config.yaml").read_text())
    assert saved["data"]["init_args"]["root"] == str(tiny_world)
    checkpoints = sorted(p.name for p in (run / "checkpoints").glob("*.ckpt"))
    assert "last.ckpt" in checkpoints and any(name.startswith("best-") for name in checkpoints)
    # the checkpoint keeps its solvers and how they validated: register's default
    saved = torch.load(run / "checkpoints" / "last.ckpt", weights_only=False)["deepi2p_solvers"]
    assert [e["name"] for e in saved] == ["InverseProjectionCells2D", "GridPnPSolver"]
    assert (
        all(0.0 <= e["val_success"] <= 1.0 for e in saved)
        and saved[0]["config"]["init_args"]["solver"]["init_args"]["grid_cells"] is True
    )
    frame = tiny_world / "sequences" / "00"
    assert (
        main(
            [
                "register",
                "--image",
                str(frame / "image_2" / "000000.png"),
                "--points",
                str(frame / "velodyne" / "000000.bin"),
                "--calib",
                str(frame / "calib.txt"),
                "--ckpt",
                str(run / "checkpoints" / "last.ckpt"),
                "--output",
                str(tmp_path / "reg"),
            ]
        )
        == 0
    )
    best = max(saved, key=lambda e: e["val_success"])["name"]  # the first on a tie
    assert f"solver: {best} (the checkpoint's best validated solver" in capsys.readouterr().out
    figures = sorted(p.name for p in (run / "figures").glob("*.png"))
    assert figures == ["epoch_000_classification.png", "epoch_000_histograms.png", "epoch_000_iterations.png"]

    out = tmp_path / "eval"
    code = main(
        [
            "evaluate",
            "--config",
            str(run / "config.yaml"),
            "--ckpt_path",
            str(run / "checkpoints" / "last.ckpt"),
            "--output",
            str(out),
            "--split",
            "test",
        ]
    )
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["solvers"]) == {"InverseProjectionCells2D", "GridPnPSolver"}
    for entry in metrics["solvers"].values():
        assert entry["n"] == 6
        assert {
            "rte_mean",
            "rte_std",
            "rte_median",
            "rre_mean",
            "rre_std",
            "rre_median",
            "rre_geodesic_mean",
            "success_rate",
        } <= set(entry)
    assert 0.0 <= metrics["frustum_accuracy"] <= 1.0
    assert (out / "per_sample.csv").read_text().count("\n") == 1 + 2 * 6
    figures = ("histograms.png", "classification.png", "iterations.png", "yaw_errors.png", "accuracy_by_yaw.png")
    assert all((out / name).stat().st_size > 1000 for name in figures)
    assert "InverseProjectionCells2D" in capsys.readouterr().out
    rows = list(csv.DictReader((out / "per_sample.csv").open()))
    # the pairs' frustum accuracies average to the split's (equal point counts)
    pairs = [r for r in rows if r["solver"] == "GridPnPSolver"]
    assert sum(float(r["frustum_accuracy"]) for r in pairs) / len(pairs) == pytest.approx(metrics["frustum_accuracy"])
    for r in rows:
        assert -180 <= float(r["yaw_error_deg"]) <= 180 and abs(float(r["true_yaw_deg"])) <= math.degrees(0.5) + 1e-6
        # each row's two poses give its RTE (tests/test_models.py recomputes every error from them)
        pred, truth = (
            torch.tensor([[float(r[f"{p}_{i}{j}"]) for j in range(4)] for i in range(4)], dtype=torch.float64)
            for p in ("G_pred", "G_gt")
        )
        assert float(r["rte"]) == pytest.approx(
            float(torch.linalg.solve(pred, truth)[:3, 3].norm()), rel=1e-5, abs=1e-6
        )
        if r["solver"] == "InverseProjectionCells2D":  # a 2D pose against a yaw-only truth: the whole rotation error
            assert abs(float(r["yaw_error_deg"])) == pytest.approx(float(r["rre_geodesic"]), abs=1e-3)

    # the same output folder again is refused, not overwritten
    assert (
        main(
            [
                "evaluate",
                "--config",
                str(run / "config.yaml"),
                "--ckpt_path",
                str(run / "checkpoints" / "last.ckpt"),
                "--output",
                str(out),
            ]
        )
        == 2
    )
    assert "exists" in capsys.readouterr().err

    # a config asking for ImageNet weights: the checkpoint's replace them, so an
    # offline machine evaluates without them
    offline(monkeypatch, tmp_path / "hub")
    assert (
        main(
            [
                "evaluate",
                "--config",
                str(run / "config.yaml"),
                "--ckpt_path",
                str(run / "checkpoints" / "last.ckpt"),
                "--model.init_args.image_encoder.init_args.arch",
                "resnet18",
                "--model.init_args.image_encoder.init_args.pretrained",
                "true",
                "--max_batches",
                "1",
                "--output",
                str(tmp_path / "eval_offline"),
            ]
        )
        == 2
    )  # resnet18 is not the run's encoder
    assert "does not fit the configured DeepI2P" in capsys.readouterr().err
    assert (
        main(
            [
                "evaluate",
                "--config",
                str(run / "config.yaml"),
                "--ckpt_path",
                str(run / "checkpoints" / "last.ckpt"),
                "--model.init_args.image_encoder.init_args.pretrained",
                "true",
                "--max_batches",
                "1",
                "--output",
                str(tmp_path / "eval_offline"),
            ]
        )
        == 0
    )
    capsys.readouterr()

    # metrics.json says whether the scored places are ones the weights trained on
    world = tiny_world.name
    assert metrics["places"] == {"scored": [f"{world}/02"], "trained": [f"{world}/00"], "shared_with_training": []}
    assert (
        main(
            [
                "evaluate",
                "--config",
                str(run / "config.yaml"),
                "--ckpt_path",
                str(run / "checkpoints" / "last.ckpt"),
                "--data.init_args.test_sequences",
                "[00]",
                "--max_batches",
                "1",
                "--output",
                str(tmp_path / "eval_seen"),
            ]
        )
        == 0
    )
    assert f"was trained on {world}/00, which the test split scores" in capsys.readouterr().err
    assert json.loads((tmp_path / "eval_seen" / "metrics.json").read_text())["places"]["shared_with_training"] == [
        f"{world}/00"
    ]
    with pytest.warns(UserWarning, match=f"trained on {world}/00, which the test split scores"):
        assert (
            main(
                [
                    "test",
                    "--config",
                    str(run / "config.yaml"),
                    "--ckpt_path",
                    str(run / "checkpoints" / "last.ckpt"),
                    "--data.init_args.test_sequences",
                    "[00]",
                    "--trainer.limit_test_batches",
                    "1",
                    "--trainer.logger",
                    "false",
                    "--trainer.default_root_dir",
                    str(tmp_path / "test_seen"),
                ]
            )
            == 0
        )
    capsys.readouterr()

    # predict keeps its labels: one file per batch, with the points they label
    predicted = tmp_path / "predicted"
    assert (
        main(
            [
                "predict",
                "--config",
                str(run / "config.yaml"),
                "--ckpt_path",
                str(run / "checkpoints" / "last.ckpt"),
                "--trainer.limit_predict_batches",
                "2",
                "--trainer.logger",
                "false",
                "--trainer.default_root_dir",
                str(predicted),
            ]
        )
        == 0
    )
    assert f"wrote 2 batch file(s) of predictions to {predicted / 'predictions'}" in capsys.readouterr().out
    first = torch.load(predicted / "predictions" / "batch_00000.pt", weights_only=False)
    prob, cells = first["frustum_prob"], first["grid_pred"]
    assert prob.shape == cells.shape == first["points"].shape[:2] and ((prob >= 0) & (prob <= 1)).all()
    assert torch.equal(cells >= 0, prob > 0.5)
    # the saved points, pose and intrinsics belong together: they reproduce the data's labels
    from deepi2p.geometry import frustum_labels

    assert torch.equal(
        frustum_labels(first["points"], first["G_gt"], first["K"], (64, 256)), first["frustum_label"].bool()
    )
    assert len(first["sequence"]) == len(prob) and (predicted / "predictions" / "batch_00001.pt").is_file()
    # the same folder again: refused, the earlier files kept
    again_args = [
        "predict",
        "--config",
        str(run / "config.yaml"),
        "--ckpt_path",
        str(run / "checkpoints" / "last.ckpt"),
        "--trainer.limit_predict_batches",
        "1",
        "--trainer.logger",
        "false",
        "--trainer.default_root_dir",
        str(predicted),
    ]
    capsys.readouterr()
    assert main(again_args) == 2
    assert "2 prediction file(s) of an earlier run are there" in capsys.readouterr().err
    assert torch.equal(
        torch.load(predicted / "predictions" / "batch_00000.pt", weights_only=False)["frustum_prob"], prob
    )

    # without --config: the run's own config.yaml, beside the checkpoint's folder
    again = tmp_path / "eval_again"
    assert (
        main(
            [
                "evaluate",
                "--ckpt_path",
                str(run / "checkpoints" / "last.ckpt"),
                "--output",
                str(again),
                "--split",
                "test",
            ]
        )
        == 0
    )
    assert f"using the run's config {run / 'config.yaml'}" in capsys.readouterr().out
    repeated = json.loads((again / "metrics.json").read_text())
    # the same model, data and solvers as with the explicit config (only the timing differs)
    for name, entry in metrics["solvers"].items():
        assert (
            repeated["solvers"][name]["n"] == entry["n"]
            and repeated["solvers"][name]["success_rate"] == entry["success_rate"]
        )
        assert repeated["solvers"][name]["rte_mean"] == pytest.approx(entry["rte_mean"])


def test_evaluate_oracle_labels_register_the_pose(tiny_world, tmp_path, capsys):
    out = tmp_path / "oracle"
    args = [
        "evaluate",
        "--config",
        str(CONFIGS / "synthetic.yaml"),
        "--oracle",
        "true",
        "--output",
        str(out),
        "--data.init_args.root",
        str(tiny_world),
        "--data.init_args.num_sequences",
        "3",
        "--data.init_args.num_workers",
        "0",
        "--data.init_args.preprocessing.num_points",
        "4096",
    ]
    assert main(args) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frustum_accuracy"] == 1.0 and metrics["oracle"] is True
    # exact labels: the 2D inverse projection finds the pose of (nearly) every pair
    assert metrics["solvers"]["InverseProjectionCells2D"]["success_rate"] >= 5 / 6


def test_evaluate_without_checkpoint_or_oracle_is_a_usage_error(tmp_path, capsys):
    code = main(["evaluate", "--config", str(CONFIGS / "synthetic.yaml"), "--output", str(tmp_path / "x")])
    assert code == 2
    assert "--ckpt_path" in capsys.readouterr().err
    # a checkpoint outside a run folder and no --config: its own settings, or say what is missing
    (tmp_path / "loose.ckpt").write_bytes(b"")
    assert main(["evaluate", "--ckpt_path", str(tmp_path / "loose.ckpt"), "--output", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "not a readable checkpoint" in err and "loose.ckpt" in err
    torch.save({"state_dict": {}}, tmp_path / "bare.ckpt")
    assert main(["evaluate", "--ckpt_path", str(tmp_path / "bare.ckpt"), "--output", str(tmp_path / "x")]) == 2
    assert "give --config" in capsys.readouterr().err


def test_a_failed_solve_is_never_counted_as_a_success(kitti_sample, tmp_path, capsys):
    # 8 points a scan: every solver fails, and with no perturbation the pose it
    # falls back to (the identity) is the true one; still 0% success
    out = tmp_path / "failed"
    args = [
        "evaluate",
        "--config",
        str(CONFIGS / "kitti.yaml"),
        "--oracle",
        "true",
        "--output",
        str(out),
        "--data.init_args.root",
        str(kitti_sample),
        "--data.init_args.pairing",
        "same_frame",
        "--data.init_args.test_sequences",
        "[00]",
        "--data.init_args.cameras",
        "[2]",
        "--data.init_args.num_workers",
        "0",
        "--data.init_args.augmentation.rotation_range",
        "[0,0,0]",
        "--data.init_args.augmentation.translation_range",
        "[0,0,0]",
        "--data.init_args.preprocessing.num_points",
        "8",
        "--data.init_args.preprocessing.num_nodes1",
        "4",
        "--data.init_args.preprocessing.num_nodes2",
        "2",
    ]
    assert main(args) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert len(metrics["solvers"]) == 3
    for name, entry in metrics["solvers"].items():
        assert entry["rte_median"] < 1e-3, name  # the identity: the true pose
        assert entry["success_rate"] == 0.0 and entry["failure_rate"] == 1.0, name
    rows = list(csv.DictReader((out / "per_sample.csv").open()))
    assert rows and not any(row["success"] == "True" and row["solver_success"] == "False" for row in rows)
    assert "100.0%" in capsys.readouterr().out


def test_evaluate_names_a_device_it_cannot_use(tmp_path, capsys):
    # before any data or model is built: one line naming the flag
    code = main(
        [
            "evaluate",
            "--config",
            str(CONFIGS / "synthetic.yaml"),
            "--oracle",
            "true",
            "--device",
            "gpu",
            "--output",
            str(tmp_path / "x"),
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and "--device gpu: not a torch device" in err and "Traceback" not in err
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_demo_trains_evaluates_and_writes_metrics_into_the_run_folder(tiny_world, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["demo", *tiny_fit_args(tiny_world, tmp_path / "runs")]) == 0
    run = tmp_path / "runs" / "synthetic" / "csv" / "version_0"
    metrics = json.loads((run / "metrics.json").read_text())
    assert {"InverseProjectionCells2D", "GridPnPSolver"} == set(metrics["solvers"])
    baselines = metrics["baselines"]
    assert 0.5 < baselines["all_outside_accuracy"] < 1.0
    assert abs(baselines["all_outside_accuracy"] + baselines["inside_fraction"] - 1) < 1e-9
    assert 0.0 <= baselines["identity_success_rate"] <= 1.0
    out = capsys.readouterr().out
    assert "trivial answers" in out and "synthetic/csv/version_0" in out
    # the checkpoint named in metrics.json holds the weights the demo evaluated
    final = Path(metrics["checkpoint"])
    assert final.name == "final.ckpt" and final.is_file()
    # the weights scored are those of the last step, chosen by no metric, on a
    # test sequence that validation never saw
    assert torch.load(final, weights_only=False)["global_step"] == 3  # tiny_fit_args' max_steps
    assert metrics["sequences"] == {"train": ["00"], "val": ["01"], "test": ["02"]} and metrics["split"] == "test"
    assert (
        main(
            [
                "evaluate",
                "--config",
                str(run / "config.yaml"),
                "--ckpt_path",
                str(final),
                "--output",
                str(tmp_path / "again"),
            ]
        )
        == 0
    )
    again = json.loads((tmp_path / "again" / "metrics.json").read_text())
    for name, entry in metrics["solvers"].items():
        assert {k: v for k, v in again["solvers"][name].items() if k != "time_per_frame"} == {
            k: v for k, v in entry.items() if k != "time_per_frame"
        }


def test_bf16_on_a_cpu_without_native_bf16_trains_in_float32(monkeypatch, caplog):
    # configs/synthetic.yaml trains in bf16-mixed; where the CPU lacks AVX512-BF16 / AMX, oneDNN
    # emulates it (the config's steps 10x slower), so the trainer falls back to 32-true and says so
    from deepi2p import trainer as lightning_cli

    quiet = dict(accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False)
    monkeypatch.setattr(lightning_cli, "cpu_has_bf16", lambda: False)
    with caplog.at_level("WARNING", logger="deepi2p.trainer"):
        trainer = lightning_cli.DeepI2PTrainer(precision="bf16-mixed", **quiet)
    assert trainer.precision == "32-true"
    assert "no native bf16" in caplog.text and "--trainer.bf16_fallback false" in caplog.text
    assert lightning_cli.DeepI2PTrainer(precision="bf16-mixed", bf16_fallback=False, **quiet).precision == "bf16-mixed"
    assert lightning_cli.DeepI2PTrainer(precision="64-true", **quiet).precision == "64-true"
    monkeypatch.setattr(lightning_cli, "cpu_has_bf16", lambda: True)
    assert lightning_cli.DeepI2PTrainer(precision="bf16-mixed", **quiet).precision == "bf16-mixed"


def test_every_model_and_data_module_takes_at_most_12_settings():
    # groups (schedule, loss, preprocessing, ...) count as one; a data module's **dataset goes to its dataset
    import inspect

    from deepi2p.datasets import KittiDataModule, OxfordDataModule, SyntheticDataModule
    from deepi2p.models import DeepI2P, DirectRegression, MatchNet2D3D, MonoDepthRegistration

    counts = {}
    for cls in (
        DeepI2P,
        MatchNet2D3D,
        DirectRegression,
        MonoDepthRegistration,
        KittiDataModule,
        SyntheticDataModule,
        OxfordDataModule,
    ):
        parameters = inspect.signature(cls).parameters.values()
        counts[cls.__name__] = sum(p.kind is not inspect.Parameter.VAR_KEYWORD for p in parameters)
    assert max(counts.values()) <= 12, counts


@pytest.mark.parametrize(
    "config", ["kitti.yaml", "oxford.yaml", "synthetic.yaml", "synthetic_paper.yaml", "kitti_sample_finetune.yaml"]
)
def test_a_config_states_its_image_size_and_node_counts_once(capsys, config):
    text = (CONFIGS / config).read_text()
    assert len(re.findall(r"image_size: &image_size \[", text)) == 1 and "image_size: [" not in text
    assert "num_nodes: [&nodes1" in text and not re.search(r"num_nodes[12]: \d", text)
    resolved = print_config(capsys, config)
    model, data = resolved["model"]["init_args"], resolved["data"]["init_args"]["preprocessing"]
    assert model["image_size"] == model["fusion"]["init_args"]["image_size"] == data["image_size"]
    assert model["point_encoder"]["init_args"]["num_nodes"] == [data["num_nodes1"], data["num_nodes2"]]
