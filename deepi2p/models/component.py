"""Components that remember how they were built, and the layers they share.

A LightningModule that takes its parts as arguments (LightningCLI injection)
must save them as configuration, not as pickled modules, so that
``load_from_checkpoint`` rebuilds them. A :class:`Component` records
``{"class_path": ..., "init_args": ...}``, the form LightningCLI writes in YAML,
and :func:`build_component` turns that form back into a module.
"""

from __future__ import annotations

from typing import Any, TypeVar

from torch import nn

from ..configurable import RecordsConfig, build_from_config

T = TypeVar("T", bound=nn.Module)


class Component(RecordsConfig, nn.Module):
    """An ``nn.Module`` whose :attr:`config` is ``{"class_path", "init_args"}``
    of the arguments it was constructed with (defaults included)."""


def build_component(value: T | dict[str, Any], base: type[T]) -> T:
    """``value`` itself if it is a module, else the ``base`` subclass its
    ``{"class_path", "init_args"}`` config names, constructed."""
    if isinstance(value, nn.Module):
        return value
    return build_from_config(value, base)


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
