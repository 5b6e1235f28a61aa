"""graphite_features: learned Graphite keypoints and descriptors for point-cloud registration."""

from .assessment import RegistrationAssessment, assess_registration
from .batch import BatchItem, describe_many, register_many
from .config import GraphConfig, GraphiteConfig, ModelConfig, PatchConfig, RegistrationConfig
from .errors import (
    GraphiteError,
    GraphiteWarning,
    InputError,
    InvalidArgumentError,
    InvalidPointCloudError,
    WeightsError,
)
from .extractor import GraphiteExtractor, GraphiteFeatures
from .features import compute_graphite_feature
from .io import PointSet, read_point_cloud, to_open3d_feature
from .matching import match
from .model import GraphiteNet
from .models import DEFAULT_MODEL, ModelSettings, list_models
from .pipeline import describe_cloud, filter_consistent, match_correspondences, pick_seeds, prepare_cloud, refine_icp, solve_ransac
from .registration import default_extractor, estimate_voxel_size, register
from .weights import load_weights, save_weights

__version__ = "0.1.0"

__all__ = [
    "BatchItem",
    "DEFAULT_MODEL",
    "ModelSettings",
    "list_models",
    "GraphConfig",
    "GraphiteConfig",
    "GraphiteError",
    "GraphiteExtractor",
    "GraphiteFeatures",
    "GraphiteNet",
    "GraphiteWarning",
    "InputError",
    "InvalidArgumentError",
    "InvalidPointCloudError",
    "ModelConfig",
    "PatchConfig",
    "PointSet",
    "RegistrationConfig",
    "WeightsError",
    "__version__",
    "assess_registration",
    "RegistrationAssessment",
    "compute_graphite_feature",
    "default_extractor",
    "describe_cloud",
    "describe_many",
    "estimate_voxel_size",
    "filter_consistent",
    "match",
    "match_correspondences",
    "pick_seeds",
    "prepare_cloud",
    "refine_icp",
    "register",
    "register_many",
    "load_weights",
    "read_point_cloud",
    "save_weights",
    "solve_ransac",
    "to_open3d_feature",
]
