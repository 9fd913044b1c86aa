"""The LightningModules: what trains, validates, tests and predicts a
registration model (its losses, metrics, solver seat, optimiser schedule and
checkpoint contents), built from the network parts of :mod:`deepi2p.models`.

:class:`DeepI2P` is the paper's classifier; :class:`DirectRegression`,
:class:`MatchNet2D3D` and :class:`MonoDepthRegistration` are the baselines of
Table 1; :class:`RegistrationModule` is what they share. Configs and
checkpoints name them ``deepi2p.models.DeepI2P`` and so on as well: those paths
still import (:mod:`deepi2p.models` hands them on from here).
"""

from .base import RegistrationModule, Solved
from .checkpoints import CheckpointHooks
from .deepi2p_module import DeepI2P, predicted_labels
from .depth import MonoDepthRegistration
from .matchnet import MatchNet2D3D
from .regression import DirectRegression
from .schedule import Schedule, Solving

__all__ = [
    "CheckpointHooks",
    "DeepI2P",
    "DirectRegression",
    "MatchNet2D3D",
    "MonoDepthRegistration",
    "RegistrationModule",
    "Schedule",
    "Solved",
    "Solving",
    "predicted_labels",
]
