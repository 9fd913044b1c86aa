"""The package's structure: the CLI sits on top of the library; no model or data module takes over 12 settings."""

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def imported_modules(path: Path, node: ast.AST) -> list[str]:
    """The absolute modules an import ``node`` of the file ``path`` names
    (``deepi2p.models.x`` for ``from .x import`` in deepi2p/models/), its
    imported names' too; none for any other node."""
    if isinstance(node, ast.ImportFrom):
        # the package a relative import starts from: deepi2p.models for deepi2p/models/x.py
        parts = list(path.relative_to(REPO).with_suffix("").parts[:-1])
        base = parts[: len(parts) - node.level + 1] if node.level else []
        module = ".".join([*base, *([node.module] if node.module else [])])
        return [module, *(f"{module}.{alias.name}" for alias in node.names)]
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    return []


def test_no_library_module_imports_the_cli():
    # the CLI is the roof: deepi2p/cli/ imports the library, never the reverse
    package = REPO / "deepi2p"
    offenders = []
    for path in package.rglob("*.py"):
        if (package / "cli") in path.parents:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if any(m == "deepi2p.cli" or m.startswith("deepi2p.cli.") for m in imported_modules(path, node)):
                offenders.append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert not offenders, offenders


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


def test_the_error_types_live_in_deepi2p_errors_alone():
    # one module holds the project's exceptions, and it imports nothing of the project (every floor may use it)
    import builtins

    exceptions = {
        name for name, value in vars(builtins).items() if isinstance(value, type) and issubclass(value, BaseException)
    }
    elsewhere, own = [], []
    for path in (REPO / "deepi2p").rglob("*.py"):
        tree = ast.parse(path.read_text())
        for node in tree.body:
            bases = {getattr(base, "id", getattr(base, "attr", "")) for base in getattr(node, "bases", [])}
            if isinstance(node, ast.ClassDef) and (bases & exceptions or any(b.endswith("Error") for b in bases)):
                (own if path.name == "errors.py" else elsewhere).append(f"{path.relative_to(REPO)}:{node.name}")
    assert not elsewhere and len(own) >= 3, (elsewhere, own)
    imports = [
        n for n in ast.walk(ast.parse((REPO / "deepi2p" / "errors.py").read_text())) if isinstance(n, ast.ImportFrom)
    ]
    assert all(n.level == 0 and n.module == "__future__" for n in imports), [n.module for n in imports]


def test_the_network_parts_import_no_lightning_module_up_front():
    # deepi2p/tasks/ (the LightningModules) builds on deepi2p/models/ (the nets), never the reverse at import time
    offenders = []
    for path in (REPO / "deepi2p" / "models").rglob("*.py"):
        # module-level imports only: deepi2p.models hands the LightningModules on lazily, from a function
        for node in ast.parse(path.read_text()).body:
            if any(m == "deepi2p.tasks" or m.startswith("deepi2p.tasks.") for m in imported_modules(path, node)):
                offenders.append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert not offenders, offenders


def test_the_class_paths_configs_and_checkpoints_record_still_import():
    # the LightningModules moved to deepi2p.tasks; deepi2p.models.X, as configs and checkpoints name them, still works
    import importlib

    import deepi2p.models
    import deepi2p.tasks

    for name in ("DeepI2P", "DirectRegression", "MatchNet2D3D", "MonoDepthRegistration", "RegistrationModule"):
        assert getattr(deepi2p.models, name) is getattr(deepi2p.tasks, name), name
    assert deepi2p.models.Schedule is deepi2p.tasks.Schedule and "DeepI2P" in dir(deepi2p.models)
    module, _, name = "deepi2p.models.DeepI2P".rpartition(".")
    assert getattr(importlib.import_module(module), name) is deepi2p.tasks.DeepI2P
