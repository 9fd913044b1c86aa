"""Components that remember how they were built, and the layers they share.

A LightningModule that takes its parts as arguments (LightningCLI injection)
must save them as configuration, not as pickled modules, so that
``load_from_checkpoint`` rebuilds them. A :class:`Component` records
``{"class_path": ..., "init_args": ...}``, the form LightningCLI writes in YAML,
and :func:`build_component` turns that form back into a module.
"""

from __future__ import annotations

import functools
import importlib
import inspect
from typing import Any, TypeVar

from torch import nn

T = TypeVar("T", bound=nn.Module)


class Component(nn.Module):
    """An ``nn.Module`` whose :attr:`config` is ``{"class_path", "init_args"}``
    of the arguments it was constructed with (defaults included)."""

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
                object.__setattr__(self, "_config", {"class_path": path, "init_args": init_args})
            init(self, *args, **kwargs)

        cls.__init__ = recording_init

    @property
    def config(self) -> dict[str, Any]:
        """``{"class_path": "package.module.Class", "init_args": {...}}``."""
        # A class whose chain defines no __init__ of its own takes no arguments.
        recorded = self.__dict__.get("_config", {"class_path": f"{type(self).__module__}.{type(self).__qualname__}"})
        return {"class_path": recorded["class_path"], "init_args": dict(recorded.get("init_args", {}))}


def build_component(value: T | dict[str, Any], base: type[T]) -> T:
    """``value`` itself if it is a module, else the ``base`` subclass its
    ``{"class_path", "init_args"}`` config names, constructed."""
    if isinstance(value, nn.Module):
        return value
    module_name, _, class_name = value["class_path"].rpartition(".")
    cls = getattr(importlib.import_module(module_name), class_name)
    if not (isinstance(cls, type) and issubclass(cls, base)):
        raise TypeError(f"{value['class_path']} is not a {base.__name__}")
    return cls(**value.get("init_args", {}))


def shared_mlp(channels: list[int] | tuple[int, ...], last_activation: bool = True) -> nn.Sequential:
    """PointNet's shared MLP on ``(B, C, L)``: 1x1 convolutions, batch norm, ReLU.

    ``channels = [C_in, C_1, ..., C_out]``. With ``last_activation=False`` the
    last layer is a plain convolution (scores, logits).
    """
    layers: list[nn.Module] = []
    for i, (c_in, c_out) in enumerate(zip(channels[:-1], channels[1:])):
        last = i == len(channels) - 2
        if last and not last_activation:
            layers.append(nn.Conv1d(c_in, c_out, 1))
        else:
            layers += [nn.Conv1d(c_in, c_out, 1, bias=False), nn.BatchNorm1d(c_out), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)
