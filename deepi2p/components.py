"""A component given as an instance or as the mapping a config or a
checkpoint records it as: one rule for every constructor that takes one."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, TypeVar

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
