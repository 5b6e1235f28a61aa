"""Evaluation metrics and protocols for graphite_features.

* :mod:`.metrics`: RRE/RTE, DCP Euler-angle MSE/RMSE/MAE, inlier ratio,
  feature-match recall and registration success (3DMatch conventions).
* :mod:`.protocols`: the DCP-style object-registration protocol on real meshes,
  3DMatch pair loading and a deterministic train/held-out mesh split.

Pure NumPy / SciPy / trimesh; importing this package does not import torch.
"""

from .metrics import (
    euler_errors,
    feature_match_recall,
    inlier_ratio,
    registration_success,
    relative_pose_errors,
    rotation_error_deg,
    summarize_object_registration,
    translation_error,
    translation_errors,
)
from .protocols import (
    MESH_EXTENSIONS,
    ObjectPair,
    crop_by_plane,
    dcp_pose,
    iter_object_pairs,
    list_mesh_files,
    load_3dmatch_pair,
    load_meshes,
    load_unit_mesh,
    make_object_pair,
    split_meshes,
)

__all__ = [
    "euler_errors",
    "feature_match_recall",
    "inlier_ratio",
    "registration_success",
    "relative_pose_errors",
    "rotation_error_deg",
    "summarize_object_registration",
    "translation_error",
    "translation_errors",
    "MESH_EXTENSIONS",
    "ObjectPair",
    "crop_by_plane",
    "dcp_pose",
    "iter_object_pairs",
    "list_mesh_files",
    "load_3dmatch_pair",
    "load_meshes",
    "load_unit_mesh",
    "make_object_pair",
    "split_meshes",
]
