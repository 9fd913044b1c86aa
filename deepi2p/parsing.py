"""One line for a config mistake, instead of jsonargparse's report.

jsonargparse answers ``--model.init_args.fusion NoFusoin`` (or ``class_path:
NoFusoin`` in YAML) with every type it tried; :func:`unknown_class` turns that
report into ``model.init_args.fusion: no component 'NoFusoin'; choose one of
AttentionFusion, NoFusion``; :class:`~deepi2p.errors.SettingError` names a
value a component's constructor rejected. The parsers of every subcommand use
:class:`OneLineErrors`, :func:`deepi2p.build.build` the same messages.
"""

from __future__ import annotations

import dataclasses
import importlib
import re
import sys
import typing
from collections.abc import Sequence
from typing import NoReturn

from jsonargparse import ArgumentParser
from lightning.pytorch import LightningDataModule, LightningModule

_KEY = re.compile(r'Parser key "([^"]+)"')
_OWNER = re.compile(r"Problem with given class_path '([^']+)'")
_NAME = re.compile(r"Expected a dot import path string: (\S+)")
# what a top-level key holds, for a typo in the class itself (--model DeepI2Q)
TOP_LEVEL = {"model": LightningModule, "data": LightningDataModule}


def _init_hints(owner: str) -> dict | None:
    """The annotations of the constructor arguments of class ``owner`` (a
    class path), its parents' included (a subclass's ``**kwargs`` go to
    them) and those of the class its ``**kwargs`` are passed on to (its
    ``settings_of``), or None for an owner that cannot be inspected."""
    module, _, name = owner.rpartition(".")
    try:
        cls = getattr(importlib.import_module(module), name)
        hints = {}
        for base in (*reversed(cls.__mro__), getattr(cls, "settings_of", None)):
            if base is not None and "__init__" in vars(base):
                hints.update(typing.get_type_hints(base.__init__))
    except Exception:
        return None
    return hints


def _base(owner: str | None, key: str) -> type | None:
    """The class that argument ``key`` of ``owner`` (a class path; None: the
    top level) is annotated with, through Optional / list / Union."""
    if owner is None:
        if key in TOP_LEVEL:
            return TOP_LEVEL[key]
        from .solvers import PoseSolver

        return PoseSolver if key == "solver" else None
    hints = _init_hints(owner)
    if hints is None:  # an owner we cannot inspect: jsonargparse's own report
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


_OPTION = re.compile(
    r"Problem with given class_path '([^']+)':\s+"
    r"(?:Option '([^']+)' is not accepted|unrecognized arguments: --([^=\s]+))"
)


def unknown_option(message: str) -> str | None:
    """The one-line form of a jsonargparse error ``message`` about an argument
    a class does not take, naming the settings group that holds it where one
    does (``num_points`` is ``preprocessing.num_points``); None for any other
    error."""
    found = _OPTION.search(message)
    if found is None:
        return None
    owner, option = found.group(1), found.group(2) or found.group(3)
    keys = _KEY.findall(message[: found.start()])
    where = ".init_args.".join(keys) + ".init_args" if keys else "init_args"
    name = owner.rpartition(".")[2]
    hints = _init_hints(owner)
    if hints is None:  # an owner we cannot inspect: jsonargparse's own report
        return None
    group, _, field = option.rpartition(".")
    if dataclasses.is_dataclass(hints.get(group)):
        names = [f.name for f in dataclasses.fields(hints[group])]
        return f"{where}.{group}: {hints[group].__name__} has no {field!r}; choose from {', '.join(names)}"
    homes = [
        key
        for key, hint in hints.items()
        if dataclasses.is_dataclass(hint) and option in {f.name for f in dataclasses.fields(hint)}
    ]
    return f"{where}: {name} takes no {option!r}" + (f"; it is {where}.{homes[0]}.{option}" if homes else "")


def flag_value(argv: Sequence[str], name: str) -> str | None:
    """The value of ``name`` in ``argv`` (``--name V`` or ``--name=V``; the last wins), before parsing."""
    value = None
    for i, arg in enumerate(argv):
        if arg == name and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith(name + "="):
            value = arg.split("=", 1)[1]
    return value


def bad_value(message: str) -> str | None:
    """The one-line form of a jsonargparse error ``message`` about a value of
    the wrong type (``data.init_args.batch_size: Expected a <class 'int'>.
    Got value: x``): the innermost key and its complaint; None without a key."""
    keys = _KEY.findall(message)
    if not keys:
        return None
    lines = message[message.rindex(f'Parser key "{keys[-1]}"') :].splitlines()[1:]
    detail = next((line.strip(" -") for line in lines if line.strip() and "NoneType" not in line), None)
    return f"{'.init_args.'.join(keys)}: {detail}" if detail else None


def one_line(message: str) -> str:
    """jsonargparse's error ``message`` in one line where it is about a class
    name, an argument or a value (:func:`unknown_class`, :func:`unknown_option`,
    :func:`bad_value`), else as it is."""
    return unknown_class(message) or unknown_option(message) or bad_value(message) or message.strip()


class OneLineErrors:
    """Mixin for a jsonargparse parser: a mistyped class name, an argument a
    class does not take or a value of the wrong type exits 2 with one line
    (:func:`unknown_class`, :func:`unknown_option`, :func:`bad_value`); every
    other error as jsonargparse reports it."""

    def error(self, message: str, ex: Exception | None = None) -> NoReturn:
        short = unknown_class(message) or unknown_option(message) or bad_value(message)
        if short is None or not self.exit_on_error:
            super().error(message, ex)
        sys.stderr.write(f"deepi2p: error: {short}\n")
        sys.exit(2)


class Parser(OneLineErrors, ArgumentParser):
    """jsonargparse's ``ArgumentParser`` with :class:`OneLineErrors`."""
