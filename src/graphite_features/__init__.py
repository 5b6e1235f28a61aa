"""graphite_features: learned Graphite keypoints and descriptors for point clouds, and registration with them.

The jobs, each one call::

    extractor = GraphiteExtractor(voxel_size=0.025, viewpoint=(0, 0, 0))
    keypoints, descriptors, scores = extractor.compute(cloud)
    feature = compute_graphite_feature(cloud, None)          # in place of compute_fpfh_feature
    result = register(source, target, voxel_size=0.025)      # an Open3D RegistrationResult
    scene = reconstruct(scan_paths, 0.025, out_dir="out")    # many scans in one frame: poses, components
    verdict = assess_registration(source, target, result, max_distance=0.025)

The stages of ``register`` are in :mod:`graphite_features.pipeline`, the network and its
configurations in :mod:`graphite_features.network`, weights files in :mod:`graphite_features.weights`,
the errors in :mod:`graphite_features.errors`.
"""

from .assessment import RegistrationAssessment, assess_registration
from .batch import describe_many, register_many
from .bundled import list_models
from .config import ExtractorOptions, RegistrationConfig
from .errors import GraphiteError, GraphiteWarning
from .extractor import GraphiteExtractor, GraphiteFeatures
from .features import compute_graphite_feature
from .io import read_point_cloud
from .multiway import Reconstruction, ReconstructionConfig, reconstruct
from .registration import register

__version__ = "0.4.0"

__all__ = [
    "ExtractorOptions",
    "GraphiteError",
    "GraphiteExtractor",
    "GraphiteFeatures",
    "GraphiteWarning",
    "Reconstruction",
    "ReconstructionConfig",
    "RegistrationAssessment",
    "RegistrationConfig",
    "__version__",
    "assess_registration",
    "compute_graphite_feature",
    "describe_many",
    "list_models",
    "read_point_cloud",
    "reconstruct",
    "register",
    "register_many",
]
