"""Conversion between the point-cloud types users hold and the (N, 3) arrays the core uses."""

from .conversion import (
    PointSet,
    as_point_set,
    estimate_normals,
    orient_normals,
    read_point_cloud,
    to_legacy_point_cloud,
    to_open3d_feature,
)

__all__ = [
    "PointSet",
    "as_point_set",
    "estimate_normals",
    "orient_normals",
    "read_point_cloud",
    "to_legacy_point_cloud",
    "to_open3d_feature",
]
