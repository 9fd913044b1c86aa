"""The network parts of the registration models: encoders, fusion, decoder,
heads, losses and the baselines' nets (their LightningModules are
:mod:`deepi2p.tasks`').

The base classes (:class:`PointEncoder`, :class:`ImageEncoder`, :class:`Fusion`,
:class:`Decoder`) are the registry LightningCLI resolves short class names
against (``fusion: NoFusion``); importing this package makes every
implementation visible.

``deepi2p.models.DeepI2P``, ``.DirectRegression``, ``.MatchNet2D3D``,
``.MonoDepthRegistration``, ``.RegistrationModule`` and ``.Schedule``, the
paths configs and checkpoints record, still import: this package hands them
on from :mod:`deepi2p.tasks` when asked (:mod:`deepi2p.tasks` imports this
package's parts, so it is not imported here up front).
"""

from .decoder import Decoder
from .depth import DepthNet
from .fusion import AttentionFusion, Fusion, NoFusion
from .heads import FrustumHead, GridHead, PairContext
from .image_encoders import (
    EfficientNetLiteEncoder,
    ImageEncoder,
    ImageFeatures,
    ResNetEncoder,
    WeightsUnavailableError,
    imagenet_state_dict,
    without_pretrained_weights,
)
from .layers import shared_mlp
from .losses import ClassifierLoss, frustum_loss, grid_loss
from .matchnet import (
    Descriptors,
    ImagePatchNet,
    Keypoints,
    PointPatchNet,
    Triplets,
    mutual_matches,
    triplet_loss,
)
from .point_encoders import PointEncoder, PointFeatures, SONetEncoder
from .point_ops import farthest_point_sampling, gather_features, gather_points, interpolate, knn

__all__ = [
    "AttentionFusion",
    "ClassifierLoss",
    "Decoder",
    "Descriptors",
    "DepthNet",
    "EfficientNetLiteEncoder",
    "FrustumHead",
    "Fusion",
    "GridHead",
    "ImageEncoder",
    "ImageFeatures",
    "ImagePatchNet",
    "Keypoints",
    "NoFusion",
    "PairContext",
    "PointEncoder",
    "PointFeatures",
    "PointPatchNet",
    "ResNetEncoder",
    "SONetEncoder",
    "Triplets",
    "farthest_point_sampling",
    "frustum_loss",
    "gather_features",
    "gather_points",
    "grid_loss",
    "imagenet_state_dict",
    "WeightsUnavailableError",
    "interpolate",
    "knn",
    "mutual_matches",
    "shared_mlp",
    "triplet_loss",
    "without_pretrained_weights",
]

# the LightningModules' paths of before deepi2p.tasks, as configs and checkpoints record them
_TASKS = ("DeepI2P", "DirectRegression", "MatchNet2D3D", "MonoDepthRegistration", "RegistrationModule", "Schedule")


def __getattr__(name: str):
    if name in _TASKS:
        from .. import tasks

        return getattr(tasks, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_TASKS])
