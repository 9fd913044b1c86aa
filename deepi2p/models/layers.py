"""Layers the components share."""

from __future__ import annotations

from torch import nn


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
