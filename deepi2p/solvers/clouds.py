"""Point-cloud to point-cloud registration for the depth baselines of Table 1
(a predicted depth map back-projected to a cloud, registered to the lidar
cloud), on Open3D: ICP started at the true pose (the paper's "GT-ICP"), and
RANSAC on ISS keypoints with FPFH descriptors (a library stand-in for the
paper's USIP keypoints). Also the ISS keypoints that the 2D-3D matching
baseline describes.

Open3D is the optional dependency ``deepi2p[baselines]`` (``open3d-cpu``);
:func:`open3d` imports it.
"""

from __future__ import annotations

import ctypes
import functools
from dataclasses import dataclass
from types import ModuleType

import numpy as np
import torch
from scipy.spatial import cKDTree

from ..errors import SettingError
from ..geometry import frustum_labels


@functools.cache
def open3d() -> ModuleType:
    """The ``open3d`` module. Its Linux wheels link ``libusb-1.0`` (for
    RealSense cameras) that a bare machine may lack; the ``libusb-package``
    wheel of ``deepi2p[baselines]`` ships one, loaded first when the system
    has none."""
    try:
        import open3d as o3d
    except ImportError as error:
        if "libusb" not in str(error):
            raise ImportError(
                "the depth and keypoint baselines need Open3D: pip install 'deepi2p[baselines]'"
            ) from error
        try:
            import libusb_package
        except ImportError:
            raise ImportError(
                f"{error}: install libusb-1.0 (apt install libusb-1.0-0) or pip install libusb-package"
            ) from error
        ctypes.CDLL(str(libusb_package.get_library_path()), mode=ctypes.RTLD_GLOBAL)
        import open3d as o3d
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d


def point_cloud(points: np.ndarray):
    """An Open3D ``PointCloud`` of ``points (N, 3)``."""
    o3d = open3d()
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


def iss_keypoints(
    points: np.ndarray,
    salient_radius: float = 1.0,
    non_max_radius: float = 1.0,
    min_neighbors: int = 5,
    max_keypoints: int | None = None,
) -> np.ndarray:
    """Indices into ``points (N, 3)`` of Open3D's ISS keypoints (intrinsic
    shape signatures: points whose neighbourhood within ``salient_radius`` has
    three distinct principal axes, the most salient within
    ``non_max_radius``), at most ``max_keypoints`` (the most salient first:
    the smallest eigenvalue)."""
    if len(points) < min_neighbors + 1:
        return np.zeros(0, dtype=np.int64)
    o3d = open3d()
    keypoints = o3d.geometry.keypoint.compute_iss_keypoints(
        point_cloud(points), salient_radius=salient_radius, non_max_radius=non_max_radius, min_neighbors=min_neighbors
    )
    found = np.asarray(keypoints.points)
    if len(found) == 0:
        return np.zeros(0, dtype=np.int64)
    # Open3D returns the points, not their indices: find them again.
    tree = cKDTree(points)
    index = tree.query(found)[1].astype(np.int64)
    if max_keypoints is not None and len(index) > max_keypoints:
        index = index[_saliency(points, index, salient_radius, tree).argsort()[::-1][:max_keypoints]]
    return index


def _saliency(points: np.ndarray, index: np.ndarray, radius: float, tree: cKDTree) -> np.ndarray:
    """ISS's saliency of the points ``index``: the smallest eigenvalue of their
    neighbourhood's scatter matrix."""
    saliency = np.zeros(len(index))
    for k, near in enumerate(tree.query_ball_point(points[index], radius)):
        if len(near) >= 3:
            saliency[k] = np.linalg.eigvalsh(np.cov(points[np.asarray(near)].T))[0]
    return saliency


class CloudRegistration:
    """Base class (and LightningCLI registry) of cloud-to-cloud registrations.

    ``registration(source (N, 3), target (M, 3), init (4, 4), K (3, 3),
    image_size (H, W)) -> (pose (4, 4), fitness)``: the pose that maps
    ``source`` (the lidar cloud, in its perturbed frame) onto ``target`` (the
    cloud seen from the camera, in the camera frame), and the share of source
    points with a target point within the final inlier distance. ``init`` is
    the true pose; only methods that say so (:class:`GroundTruthICP`) use it,
    and the camera's ``K`` and ``image_size``. A registration that finds no
    correspondence, or one below :attr:`min_fitness`, has failed
    (:meth:`accepts`): its pose is the identity, never the start it was given.
    """

    # the least fitness of a registration that counts as solved (0: any correspondence)
    min_fitness: float = 0.0

    def accepts(self, fitness: float) -> bool:
        """Whether a registration of ``fitness`` counts as solved: some
        correspondence, and at least :attr:`min_fitness`."""
        return fitness > 0.0 and fitness >= self.min_fitness

    @property
    def name(self) -> str:
        """Short name used in log keys: ``test/<depth method>+<name>/rte``."""
        return type(self).__name__

    def __call__(
        self, source: np.ndarray, target: np.ndarray, init: np.ndarray, K: np.ndarray, image_size: tuple[int, int]
    ) -> tuple[np.ndarray, float]:
        raise NotImplementedError


class GroundTruthICP(CloudRegistration):
    """Point-to-point ICP (Open3D's) started at the true pose: the paper's
    "GT-ICP", an oracle bound for the depth-then-register family (a real
    registration would not know where to start). It uses the true pose twice:
    as the start, and (``visible_only``) to choose the lidar points in view.
    Too few points to register, no correspondence (fitness 0) or a fitness
    below ``min_fitness`` is a failed solve, and its pose is the identity:
    never the true start, which would score 0 m / 0 deg.

    Args:
        max_distances: correspondence distances (m) of the coarse-to-fine ICP
            stages, each started where the previous one ended.
        iterations: iterations per stage.
        visible_only: register only the lidar points that the true pose puts
            in the camera's view, the part the depth map can explain. Without
            it, the points around the frustum pair with its edges and drag the
            pose along the street, metres from the true one (benchmarks/RESULTS.md,
            "Table 1: the other families").
        min_fitness: the least share of the source points with a target
            point within the last stage's distance for a solved registration:
            0.45 classifies the most validation registrations rightly as
            solved or not (benchmarks/RESULTS.md, "GT-ICP's minimum fitness").
    """

    def __init__(
        self,
        max_distances: tuple[float, ...] = (1.0, 0.5),
        iterations: int = 30,
        visible_only: bool = True,
        min_fitness: float = 0.45,
    ) -> None:
        if not 0.0 <= min_fitness <= 1.0:
            raise SettingError(f"min_fitness is a share of points in [0, 1], got {min_fitness}", self)
        self.max_distances = tuple(max_distances)
        self.iterations = iterations
        self.visible_only = visible_only
        self.min_fitness = min_fitness

    @property
    def name(self) -> str:
        return "GT-ICP"

    def __call__(
        self, source: np.ndarray, target: np.ndarray, init: np.ndarray, K: np.ndarray, image_size: tuple[int, int]
    ) -> tuple[np.ndarray, float]:
        o3d = open3d()
        registration = o3d.pipelines.registration
        if self.visible_only:
            inside = frustum_labels(torch.from_numpy(source), torch.from_numpy(init), torch.from_numpy(K), image_size)
            source = source[inside.numpy()]
        if len(source) < 3 or len(target) < 3:
            # a failure, and not the true start it was given: the identity, as every solver fails
            return np.eye(4), 0.0
        src, dst = point_cloud(source), point_cloud(target)
        pose, fitness = np.asarray(init, dtype=np.float64), 0.0
        for distance in self.max_distances:
            result = registration.registration_icp(
                src,
                dst,
                distance,
                pose,
                registration.TransformationEstimationPointToPoint(),
                registration.ICPConvergenceCriteria(max_iteration=self.iterations),
            )
            pose, fitness = np.asarray(result.transformation), float(result.fitness)
        # Open3D returns its start when nothing corresponds: here that start is the truth
        return (pose if self.accepts(fitness) else np.eye(4)), fitness


@dataclass(frozen=True)
class FeatureSettings:
    """ISS keypoints and FPFH descriptors of one cloud: ``voxel_size`` (m) of
    the downsampling before both, ``normal_radius`` and ``feature_radius`` (m)
    of the normals and the FPFH histograms, ``salient_radius`` (m) of ISS."""

    voxel_size: float = 0.5
    normal_radius: float = 1.0
    feature_radius: float = 2.5
    salient_radius: float = 1.5


class FeatureRANSAC(CloudRegistration):
    """ISS keypoints with FPFH descriptors on both clouds, matched by
    descriptor and registered by Open3D's RANSAC (3-point samples, edge-length
    and distance checks), from the perturbed frame as given (``init`` is not
    used): the paper's "MonoDepth2 + USIP" family, with ISS + FPFH as the
    library stand-in for USIP's learned keypoints.

    Args:
        features: downsampling, normal, FPFH and ISS radii (:class:`FeatureSettings`).
        max_distance: RANSAC inlier distance (m).
        iterations: RANSAC iterations.
        confidence: RANSAC's early-stop confidence.
        mutual: keep only mutual nearest-descriptor matches.
        seed: Open3D's random seed, set before each registration.
    """

    def __init__(
        self,
        features: FeatureSettings = FeatureSettings(),
        max_distance: float = 1.0,
        iterations: int = 100_000,
        confidence: float = 0.999,
        mutual: bool = True,
        seed: int = 0,
    ) -> None:
        self.features = features if isinstance(features, FeatureSettings) else FeatureSettings(**features)
        self.max_distance = max_distance
        self.iterations = iterations
        self.confidence = confidence
        self.mutual = mutual
        self.seed = seed

    @property
    def name(self) -> str:
        return "ISS+FPFH-RANSAC"

    def describe(self, points: np.ndarray):
        """The ISS keypoints of ``points`` (after the voxel grid) as an Open3D
        cloud, and their FPFH descriptors (computed on the whole downsampled
        cloud, kept at the keypoints)."""
        o3d = open3d()
        f = self.features
        cloud = point_cloud(points).voxel_down_sample(f.voxel_size)
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=f.normal_radius, max_nn=30))
        fpfh = o3d.pipelines.registration.compute_fpfh_feature(
            cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=f.feature_radius, max_nn=100)
        )
        down = np.asarray(cloud.points)
        keep = iss_keypoints(down, f.salient_radius, f.salient_radius)
        descriptors = o3d.pipelines.registration.Feature()
        descriptors.data = np.ascontiguousarray(np.asarray(fpfh.data)[:, keep])
        return point_cloud(down[keep]), descriptors

    def __call__(
        self, source: np.ndarray, target: np.ndarray, init: np.ndarray, K: np.ndarray, image_size: tuple[int, int]
    ) -> tuple[np.ndarray, float]:
        o3d = open3d()
        registration = o3d.pipelines.registration
        (src, src_features), (dst, dst_features) = self.describe(source), self.describe(target)
        if len(src.points) < 3 or len(dst.points) < 3:
            return np.eye(4), 0.0
        o3d.utility.random.seed(self.seed)
        result = registration.registration_ransac_based_on_feature_matching(
            src,
            dst,
            src_features,
            dst_features,
            self.mutual,
            self.max_distance,
            registration.TransformationEstimationPointToPoint(False),
            3,
            [
                registration.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                registration.CorrespondenceCheckerBasedOnDistance(self.max_distance),
            ],
            registration.RANSACConvergenceCriteria(self.iterations, self.confidence),
        )
        fitness = float(result.fitness)
        return (np.asarray(result.transformation) if self.accepts(fitness) else np.eye(4)), fitness
