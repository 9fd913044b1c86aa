"""Objects that remember the arguments they were built with.

A LightningModule that takes its parts as arguments (LightningCLI injection)
saves them as configuration, not as pickled objects: :class:`RecordsConfig`
records ``{"class_path": ..., "init_args": ...}`` (the form LightningCLI
writes in YAML, defaults included) when an instance is constructed, and
:func:`build_from_config` turns that form back into an instance.
"""

from __future__ import annotations

import functools
import importlib
import inspect
from typing import Any, TypeVar

T = TypeVar("T")


class RecordsConfig:
    """Mixin: :attr:`config` is ``{"class_path", "init_args"}`` of the
    arguments the instance was constructed with (defaults included)."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "__init__" not in cls.__dict__:
            return
        init = cls.__init__
        signature = inspect.signature(init)

        @functools.wraps(init)
        def recording_init(self, *args: Any, **kwargs: Any) -> None:
            # The most derived __init__ runs first: its arguments are the config.
            if "_config" not in self.__dict__:
                bound = signature.bind(self, *args, **kwargs)
                bound.apply_defaults()
                init_args = {k: v for k, v in bound.arguments.items() if k != "self"}
                path = f"{type(self).__module__}.{type(self).__qualname__}"
                # object.__setattr__: an nn.Module's own __setattr__ is not ready yet
                object.__setattr__(self, "_config", {"class_path": path, "init_args": init_args})
            init(self, *args, **kwargs)

        cls.__init__ = recording_init

    @property
    def config(self) -> dict[str, Any]:
        """``{"class_path": "package.module.Class", "init_args": {...}}``."""
        # A class whose chain defines no __init__ of its own takes no arguments.
        recorded = self.__dict__.get("_config", {"class_path": f"{type(self).__module__}.{type(self).__qualname__}"})
        return {"class_path": recorded["class_path"], "init_args": dict(recorded.get("init_args", {}))}


def build_from_config(config: dict[str, Any], base: type[T]) -> T:
    """The ``base`` subclass that ``config`` (``{"class_path", "init_args"}``)
    names, constructed; a :class:`TypeError` if it names something else."""
    module_name, _, class_name = config["class_path"].rpartition(".")
    cls = getattr(importlib.import_module(module_name), class_name)
    if not (isinstance(cls, type) and issubclass(cls, base)):
        raise TypeError(f"{config['class_path']} is not a {base.__name__}")
    return cls(**config.get("init_args", {}))
