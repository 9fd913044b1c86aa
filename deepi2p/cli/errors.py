"""One line for a mistyped component name, instead of jsonargparse's report.

jsonargparse answers ``--model.init_args.fusion NoFusoin`` (or ``class_path:
NoFusoin`` in YAML) with every type it tried; :func:`unknown_class` turns that
report into ``model.init_args.fusion: no component 'NoFusoin'; choose one of
AttentionFusion, NoFusion``. The parsers of every subcommand use
:class:`OneLineErrors`.
"""

from __future__ import annotations

import importlib
import re
import sys
import typing
from typing import NoReturn

from jsonargparse import ArgumentParser
from lightning.pytorch import LightningDataModule, LightningModule

_KEY = re.compile(r'Parser key "([^"]+)"')
_OWNER = re.compile(r"Problem with given class_path '([^']+)'")
_NAME = re.compile(r"Expected a dot import path string: (\S+)")
# what a top-level key holds, for a typo in the class itself (--model DeepI2Q)
TOP_LEVEL = {"model": LightningModule, "data": LightningDataModule}


def _base(owner: str | None, key: str) -> type | None:
    """The class that argument ``key`` of ``owner`` (a class path; None: the
    top level) is annotated with, through Optional / list / Union."""
    if owner is None:
        if key in TOP_LEVEL:
            return TOP_LEVEL[key]
        from ..solvers import PoseSolver

        return PoseSolver if key == "solver" else None
    module, _, name = owner.rpartition(".")
    try:
        hints = typing.get_type_hints(getattr(importlib.import_module(module), name).__init__)
    except Exception:  # an owner we cannot inspect: jsonargparse's own report
        return None
    pending = [hints.get(key)]
    while pending:
        hint = pending.pop(0)
        if isinstance(hint, type):
            return hint
        pending += [arg for arg in typing.get_args(hint) if arg is not type(None)]
    return None


def _subclasses(base: type) -> list[str]:
    found, pending = set(), [base]
    while pending:
        cls = pending.pop()
        for sub in cls.__subclasses__():
            pending.append(sub)
            if sub.__module__.startswith("deepi2p") or not sub.__module__.startswith(("lightning", "torch")):
                found.add(sub.__name__)
    return sorted(found)


def unknown_class(message: str) -> str | None:
    """The one-line form of a jsonargparse error ``message`` about a class name
    that resolves to nothing, or None for any other error."""
    name = _NAME.search(message)
    if name is None:
        return None
    keys = _KEY.findall(message[: name.start()])
    owners = _OWNER.findall(message[: name.start()])
    if not keys:
        return None
    # the innermost key holds the name; it is an argument of the innermost owner
    key = keys[-1]
    owner = owners[-1] if len(keys) > 1 and owners else None
    where = ".init_args.".join(keys)
    base = _base(owner, key)
    choices = _subclasses(base) if base is not None else []
    if not choices:
        return f"{where}: no class {name.group(1)!r}"
    return f"{where}: no {base.__name__} {name.group(1)!r}; choose one of {', '.join(choices)}"


class OneLineErrors:
    """Mixin for a jsonargparse parser: a mistyped class name exits 2 with one
    line (:func:`unknown_class`); every other error as jsonargparse reports it."""

    def error(self, message: str, ex: Exception | None = None) -> NoReturn:
        short = unknown_class(message)
        if short is None or not self.exit_on_error:
            super().error(message, ex)
        sys.stderr.write(f"deepi2p: error: {short}\n")
        sys.exit(2)


class Parser(OneLineErrors, ArgumentParser):
    """jsonargparse's ``ArgumentParser`` with :class:`OneLineErrors`."""
