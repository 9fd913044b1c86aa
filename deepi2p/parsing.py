"""One line for a config mistake, found by reading the config itself.

When jsonargparse rejects a command line, :func:`one_line` reads the same
command line (:func:`given_config`) against the classes a setting can name
(its annotation's subclasses) and their constructors' signatures, and names
the first mistake: ``model.init_args.fusion: no Fusion 'NoFusoin'; choose one
of AttentionFusion, NoFusion``. The parsers of every subcommand use
:class:`OneLineErrors`; :func:`deepi2p.build.build` calls :func:`one_line`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import inspect
import sys
import types
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

import yaml
from jsonargparse import ArgumentParser
from lightning.pytorch import LightningDataModule, LightningModule

from .errors import user_error

# the values each scalar annotation takes; the classes of these packages a config names by class_path
_KINDS = {int: (int,), float: (int, float), bool: (bool,)}
_COMPONENTS = ("deepi2p", "lightning", "torch")
_LIBRARIES = ("lightning", "torch")  # their classes are no choices


def flag_value(argv: Sequence[str], name: str) -> str | None:
    """The value of ``name`` in ``argv`` (``--name V`` or ``--name=V``; the last wins), before parsing."""
    value = None
    for i, arg in enumerate(argv):
        if arg == name and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith(name + "="):
            value = arg.split("=", 1)[1]
    return value


def _merge(into: dict, new: dict) -> dict:
    """``new`` over ``into``, as a later config over an earlier one: mappings
    merged, anything else replaced, and a component of another class replaced whole."""
    for key, value in new.items():
        old = {"class_path": into[key]} if isinstance(into.get(key), str) else into.get(key)
        if type(old) is type(value) is dict and value.get("class_path") in (None, old.get("class_path")):
            value = _merge(dict(old), value)
        into[key] = value
    return into


def given_config(argv: Sequence[str]) -> dict:
    """The settings ``argv`` gives: its ``--config`` files (or YAML text)
    merged in order, then its ``--key value`` options over them (values read as YAML)."""
    config: dict = {}
    for i, arg in enumerate(argv):
        key, given, text = ("--config" if arg == "-c" else arg).partition("=")
        if not key.startswith("--") or not given and (i + 1 == len(argv) or argv[i + 1].startswith("--")):
            continue  # a subcommand, a value or a flag with no value
        text = text if given else argv[i + 1]
        with contextlib.suppress(OSError, ValueError):
            text = Path(text).read_text() if key == "--config" else text
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError:
            continue  # jsonargparse's to report
        for name in reversed(key[2:].split(".") if key != "--config" else []):
            value = {name: value}
        if isinstance(value, dict):
            _merge(config, value)
    return config


def _subclasses(base: type) -> list[type]:
    return [base, *(sub for cls in base.__subclasses__() for sub in _subclasses(cls))]


def _resolve(name: str, base: type) -> type | None:
    """The subclass of ``base`` that ``name`` (a short class name or an import path) names, or None."""
    module, _, short = name.rpartition(".")
    try:
        cls = getattr(importlib.import_module(module), short, None) if module else None
    except ImportError:
        return None
    cls = cls if module else next((c for c in _subclasses(base) if c.__name__ == short), None)
    return cls if isinstance(cls, type) and issubclass(cls, base) else None


def _init_hints(cls: type) -> dict | None:
    """The annotations of ``cls``'s constructor arguments by name (``Any``: none),
    its parents' included (a subclass's ``**kwargs`` go to them) and those of
    the class its ``**kwargs`` are passed on to (its ``settings_of``); None
    where they cannot be read."""
    hints = {}
    with contextlib.suppress(Exception):  # an annotation its module cannot resolve
        for owner in (*reversed(cls.__mro__), getattr(cls, "settings_of", None)):
            if owner is not None and "__init__" in vars(owner):
                annotations = typing.get_type_hints(owner.__init__)
                for name, parameter in list(inspect.signature(owner.__init__).parameters.items())[1:]:
                    if parameter.kind not in (parameter.VAR_POSITIONAL, parameter.VAR_KEYWORD):
                        hints[name] = annotations.get(name, typing.Any)
        return hints
    return None


def _members(hint) -> list:
    """The types of a Union (``X | None``: ``[X]``), or ``[hint]``."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return [member for arg in typing.get_args(hint) for member in _members(arg)]
    return [] if hint is type(None) else [hint]


def _fields(hint) -> list[str]:
    return [f.name for f in dataclasses.fields(hint)] if dataclasses.is_dataclass(hint) else []


def _first(found) -> str | None:
    return next(filter(None, found), None)


def _component(key: str, value, base: type) -> str | None:
    """What is wrong with component ``value`` (a class name, or a mapping with
    ``class_path`` and ``init_args``) given at ``key`` for a ``base``, or None."""
    name = value.get("class_path") if isinstance(value, dict) else value
    if not isinstance(name, str):
        return None  # init_args alone: of the class the default has
    cls = _resolve(name, base)
    if cls is None:
        choices = sorted({c.__name__ for c in _subclasses(base)[1:] if not c.__module__.startswith(_LIBRARIES)})
        return f"{key}: no {base.__name__} {name!r}" + (f"; choose one of {', '.join(choices)}" if choices else "")
    init, hints = value.get("init_args") if isinstance(value, dict) else None, _init_hints(cls)
    if not isinstance(init, dict) or hints is None:
        return None
    for arg in init:
        if arg not in hints:
            home = _first(
                f"; it is {key}.init_args.{k}.{arg}" for k, h in hints.items() for m in _members(h) if arg in _fields(m)
            )
            return f"{key}.init_args: {cls.__name__} takes no {arg!r}{home or ''}"
    return _first(_value(f"{key}.init_args.{arg}", given, hints[arg]) for arg, given in init.items())


def _value(key: str, value, hint) -> str | None:
    """What is wrong with ``value`` given at ``key`` for an argument annotated
    ``hint``, as far as this module reads types (components, dataclass groups,
    lists of them, ``int`` / ``float`` / ``bool``), or None."""
    members = [] if value is None else _members(hint)
    for member in members:
        if _fields(member) and isinstance(value, dict):  # a settings group: {num_points: 4096}
            if unknown := [name for name in value if name not in _fields(member)]:
                return f"{key}: {member.__name__} has no {unknown[0]!r}; choose from {', '.join(_fields(member))}"
            hints = _init_hints(member) or {}
            return _first(_value(f"{key}.{name}", given, hints.get(name)) for name, given in value.items())
        named = isinstance(value, dict) or isinstance(value, str) and str not in members
        if named and isinstance(member, type) and member.__module__.startswith(_COMPONENTS) and not _fields(member):
            return _component(key, value, member)
        if typing.get_origin(member) in (list, Sequence) and isinstance(value, list):
            return _first(_value(key, item, (*typing.get_args(member), typing.Any)[0]) for item in value)
    if len(members) == 1 and members[0] in _KINDS and not _fits(value, members[0]):
        return f"{key}: Expected a {members[0]}. Got value: {value}"
    return None


def _fits(value, kind: type) -> bool:
    if isinstance(value, str) and kind is not bool:
        with contextlib.suppress(ValueError):
            return kind(value) is not None  # YAML reads 1e-3 as text; jsonargparse as a number
        return False
    return type(value) in _KINDS[kind]


def one_line(argv: Sequence[str], error: BaseException | None) -> str | None:
    """One line for a command line ``argv`` that jsonargparse rejected with
    ``error``: the first class name that resolves to nothing (with the
    choices), argument a class does not take (with the settings group that
    holds it: ``preprocessing.num_points``) or value of the wrong type in its
    ``model``, ``data`` or ``solver``, else :func:`~deepi2p.errors.user_error`."""
    from .solvers import PoseSolver

    config = given_config(argv)
    bases = {"model": LightningModule, "data": LightningDataModule, "solver": PoseSolver}
    found = _first(_component(key, config[key], base) for key, base in bases.items() if key in config)
    return found or user_error(error)


class OneLineErrors:
    """Mixin for a jsonargparse parser: a mistyped class name, an argument a
    class does not take or a value of the wrong type exits 2 with one line
    (:func:`one_line`); every other error as jsonargparse reports it."""

    def parse_args(self, args: Sequence[str] | None = None, *more, **kwargs):
        self._deepi2p_argv = list(sys.argv[1:] if args is None else args)
        return super().parse_args(args, *more, **kwargs)

    def error(self, message: str, ex: Exception | None = None) -> NoReturn:
        line = one_line(getattr(self, "_deepi2p_argv", ()), ex) if self.exit_on_error else None
        if line is None:
            super().error(message, ex)
        sys.stderr.write(f"deepi2p: error: {line}\n")
        sys.exit(2)


class Parser(OneLineErrors, ArgumentParser):
    """jsonargparse's ``ArgumentParser`` with :class:`OneLineErrors`."""
