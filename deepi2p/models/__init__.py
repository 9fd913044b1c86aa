"""LightningModules and their swappable components.

The base classes (:class:`PointEncoder`, :class:`ImageEncoder`, :class:`Fusion`,
:class:`Decoder`) are the registry LightningCLI resolves short class names
against (``fusion: NoFusion``); importing this package makes every
implementation visible.
"""

from .decoder import Decoder
from .deepi2p_module import DeepI2P
from .depth import DepthNet, MonoDepthRegistration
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
    MatchNet2D3D,
    PointPatchNet,
    Triplets,
    mutual_matches,
    triplet_loss,
)
from .point_encoders import PointEncoder, PointFeatures, SONetEncoder
from .point_ops import farthest_point_sampling, gather_features, gather_points, interpolate, knn
from .registration_module import RegistrationModule
from .regression import DirectRegression
from .schedule import Schedule

__all__ = [
    "AttentionFusion",
    "ClassifierLoss",
    "Decoder",
    "DeepI2P",
    "Descriptors",
    "DepthNet",
    "MonoDepthRegistration",
    "DirectRegression",
    "EfficientNetLiteEncoder",
    "FrustumHead",
    "Fusion",
    "GridHead",
    "ImageEncoder",
    "ImageFeatures",
    "ImagePatchNet",
    "Keypoints",
    "MatchNet2D3D",
    "NoFusion",
    "PairContext",
    "PointEncoder",
    "PointFeatures",
    "PointPatchNet",
    "RegistrationModule",
    "ResNetEncoder",
    "SONetEncoder",
    "Schedule",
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
