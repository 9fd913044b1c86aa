"""Settings as configs and checkpoints record them, read as today's
constructors take them.

:func:`as_instance` is the one rule for a component (a solver, a fusion, a
settings group) given as an instance or as the mapping a config or a
checkpoint records it as.

Settings of configs and checkpoints written before the settings groups are
read into the groups of today's constructors, so that every checkpoint a
``deepi2p fit`` ever wrote (the shipped weights among them) and the
``config.yaml`` of its run still build their model.

A model's ``lr``, ``lr_step_epochs``, ``lr_decay`` and ``lr_min`` became its
``schedule`` (:class:`~deepi2p.tasks.Schedule`), its ``solve_every_n_epochs``
and ``max_solve_batches`` its ``solving`` (:class:`~deepi2p.tasks.Solving`); DeepI2P's ``frustum_loss``,
``focal_alpha``, ``focal_gamma``, ``frustum_weight`` and ``grid_weight`` its
``loss`` (:class:`~deepi2p.models.ClassifierLoss`); MatchNet2D3D's branch,
keypoint and loss settings its ``descriptors``, ``keypoints`` and ``triplets``.
A solver's grid cell size (``GridPnPSolver``'s ``cell``, ``FrustumCost``'s)
became the one :data:`~deepi2p.geometry.GRID_CELL` of the labels.
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from typing import Any, TypeVar

import torch

from .geometry import GRID_CELL

T = TypeVar("T")


def as_instance(value: T | Mapping[str, Any], kind: type[T]) -> T:
    """``value`` as a ``kind``: an instance as it is; a ``{"class_path",
    "init_args"}`` mapping (how LightningCLI writes a component and a
    checkpoint records it) built with Lightning's ``instantiate_class``; any
    other mapping (settings read from YAML in Python) unpacked into
    ``kind``. A TypeError for anything else, or a class that is not a ``kind``."""
    if isinstance(value, Mapping):
        if "class_path" in value:
            from lightning.pytorch.cli import instantiate_class

            value = instantiate_class((), {"init_args": {}, **value})
        else:
            value = kind(**value)
    if not isinstance(value, kind):
        raise TypeError(f"expected a {kind.__name__} or its mapping, got {type(value).__name__}")
    return value


# former setting -> its name in the group; no model has another setting of these names
SCHEDULE = {"lr": "lr", "lr_step_epochs": "step_epochs", "lr_decay": "decay", "lr_min": "min_lr"}
CLASSIFIER_LOSS = {
    "frustum_loss": "frustum",
    "focal_alpha": "focal_alpha",
    "focal_gamma": "focal_gamma",
    "frustum_weight": "frustum_weight",
    "grid_weight": "grid_weight",
}
MATCHNET_DESCRIPTORS = {
    "descriptor_dim": "dim",
    "patch_size": "patch_size",
    "image_channels": "image_channels",
    "point_channels": "point_channels",
    "neighbors": "neighbors",
    "patch_radius": "patch_radius",
    "use_intensity": "use_intensity",
}
MATCHNET_KEYPOINTS = {
    "salient_radius": "salient_radius",
    "non_max_radius": "non_max_radius",
    "max_keypoints_3d": "max_3d",
    "detector": "detector",
    "max_keypoints_2d": "max_2d",
    "border": "border",
    "min_depth": "min_depth",
}
MATCHNET_TRIPLETS = {
    "margin": "margin",
    "negative_radius": "negative_radius",
    "negative_temperature": "negative_temperature",
    "random_negatives": "random_negatives",
}
SOLVING = {"solve_every_n_epochs": "every_n_epochs", "max_solve_batches": "max_batches"}
GROUPS = {
    "schedule": SCHEDULE,
    "solving": SOLVING,
    "loss": CLASSIFIER_LOSS,
    "descriptors": MATCHNET_DESCRIPTORS,
    "keypoints": MATCHNET_KEYPOINTS,
    "triplets": MATCHNET_TRIPLETS,
}


def solver_settings(config: Any) -> Any:
    """A solver's ``{"class_path", "init_args"}`` without a grid cell size of
    :data:`GRID_CELL` (another size stays, for the solver to refuse); the same
    object when it has none."""
    init = config.get("init_args") if isinstance(config, dict) else None
    if not isinstance(init, dict):
        return config
    cost = init.get("frustum_cost")
    if init.get("cell") == GRID_CELL:
        init = {k: v for k, v in init.items() if k != "cell"}
    if isinstance(cost, dict) and cost.get("cell") == GRID_CELL:
        init = {**init, "frustum_cost": {k: v for k, v in cost.items() if k != "cell"}}
    return config if init is config["init_args"] else {**config, "init_args": init}


def model_settings(settings: dict[str, Any]) -> dict[str, Any]:
    """``settings`` (a model's constructor arguments by name) with the former
    settings moved into their groups and its solvers' cell sizes dropped
    (:func:`solver_settings`); the same mapping when there are none."""
    solvers = settings.get("solvers")
    if isinstance(solvers, list):
        upgraded = [solver_settings(solver) for solver in solvers]
        if any(new is not old for new, old in zip(upgraded, solvers)):
            settings = {**settings, "solvers": upgraded}
    if not any(old in settings for renames in GROUPS.values() for old in renames):
        return settings
    settings = dict(settings)
    for group, renames in GROUPS.items():
        moved = {new: settings.pop(old) for old, new in renames.items() if old in settings}
        if moved:
            settings[group] = {**moved, **(settings.get(group) or {})}
    return settings


def config(content: dict[str, Any]) -> dict[str, Any]:
    """A ``deepi2p fit`` config (``{"model": {"class_path", "init_args"}, ...}``)
    with its model's former settings in their groups."""
    model = content.get("model")
    if not (isinstance(model, dict) and isinstance(model.get("init_args"), dict)):
        return content
    init = model_settings(model["init_args"])
    return content if init is model["init_args"] else {**content, "model": {**model, "init_args": init}}


def checkpoint(content: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint's contents with its model's former settings in their
    groups, and the solvers it records (``deepi2p_solvers``) as today's; the
    same mapping when nothing changed."""
    parts = {}
    if isinstance(content.get("hyper_parameters"), dict):
        parts["hyper_parameters"] = model_settings(content["hyper_parameters"])
    if isinstance(content.get("deepi2p_solvers"), list):
        parts["deepi2p_solvers"] = [
            {**r, "config": solver_settings(r["config"])} if isinstance(r, dict) and "config" in r else r
            for r in content["deepi2p_solvers"]
        ]
    if all(value == content[key] for key, value in parts.items()):
        return content
    return {**content, **parts}


def upgraded_checkpoint(path, weights_only: bool | None = None):
    """``path``, or an in-memory copy of its checkpoint with the model's former
    settings in their groups (what Lightning's ``load_from_checkpoint`` reads)."""
    content = torch.load(path, map_location="cpu", weights_only=bool(weights_only))
    upgraded = checkpoint(content)
    if upgraded is content:
        return path
    buffer = io.BytesIO()
    torch.save(upgraded, buffer)
    buffer.seek(0)
    return buffer
