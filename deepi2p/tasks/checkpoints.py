"""What a registration model's checkpoint holds beside its weights:
hyperparameters that rebuild the model from a ``deepi2p fit`` checkpoint
alone, and the process's random states (a resumed run continues the draws of
an uninterrupted one). :class:`CheckpointHooks` is the part of
:class:`~deepi2p.tasks.RegistrationModule` that writes and reads them."""

from __future__ import annotations

import inspect
import random
import warnings
from dataclasses import is_dataclass
from typing import Any

import numpy as np
import torch

from ..datasets.settings import as_dict
from ..models.image_encoders import without_pretrained_weights

# The checkpoint key of the random states (see on_save_checkpoint).
RNG_KEY = "deepi2p_rng_states"


def _is_config(value: Any) -> bool:
    """Plain configuration (what a checkpoint can hold without pickling)."""
    if isinstance(value, dict):
        return all(_is_config(v) for v in value.values())
    if isinstance(value, (list, tuple)):
        return all(_is_config(v) for v in value)
    return value is None or isinstance(value, (str, int, float, bool))


class CheckpointHooks:
    """Hyperparameters and random states in a LightningModule's checkpoint: a
    mixin placed before ``LightningModule`` among a module's bases."""

    def _save_hyperparameters(self, components: tuple[str, ...]) -> None:
        """``save_hyperparameters()`` of the subclass's ``__init__``, keeping the
        ``components`` arguments only as configuration. Built by LightningCLI
        (``deepi2p fit``), the hyperparameters are its config, components and
        solvers as ``{"class_path", "init_args"}``, and
        :meth:`load_from_checkpoint` rebuilds the model from them alone. Built
        in Python, the components are modules: they are left out (pass them to
        :meth:`load_from_checkpoint`), never pickled."""
        with warnings.catch_warnings():
            # a module component is dropped below, or kept as LightningCLI's config: no checkpoint holds it twice
            warnings.filterwarnings("ignore", message=r"Attribute '\w+' is an instance of `nn.Module`")
            self.save_hyperparameters(frame=inspect.currentframe().f_back)
        for name in components:
            if not _is_config(self.hparams.get(name)):
                self.hparams.pop(name, None)
                self._hparams_initial.pop(name, None)
        # settings groups as plain mappings: a checkpoint keeps them without pickling a class
        for name, value in list(self.hparams.items()):
            if is_dataclass(value):
                self.hparams[name] = self._hparams_initial[name] = as_dict(value)

    @classmethod
    def load_from_checkpoint(
        cls, checkpoint_path, map_location=None, hparams_file=None, strict=None, weights_only=None, **kwargs
    ):
        """Lightning's, with the image encoder's ImageNet weights not fetched
        (the checkpoint's replace them; a model trained with ``pretrained:
        true`` loads offline), and the settings of a checkpoint written before
        the settings groups read into them (:func:`deepi2p.upgrade.model_settings`)."""
        from ..upgrade import upgraded_checkpoint

        with without_pretrained_weights():
            return super().load_from_checkpoint(
                upgraded_checkpoint(checkpoint_path, weights_only),
                map_location,
                hparams_file,
                strict,
                weights_only,
                **kwargs,
            )

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        """Store the process's random states: training draws its augmentation
        and shuffling from them, so a run resumed from an epoch's end goes on
        exactly as the uninterrupted run would have."""
        _, keys, pos, has_gauss, gauss = np.random.get_state()
        # tensors and plain numbers only: the CLI reads checkpoints with weights_only
        numpy_state = {
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": pos,
            "has_gauss": has_gauss,
            "gauss": gauss,
        }
        checkpoint[RNG_KEY] = {"torch": torch.get_rng_state(), "numpy": numpy_state, "python": random.getstate()}

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        states = checkpoint.get(RNG_KEY)
        if states is None:
            return
        torch.set_rng_state(states["torch"])
        n = states["numpy"]
        np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
        random.setstate(states["python"])
