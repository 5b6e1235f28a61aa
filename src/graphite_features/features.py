"""``compute_graphite_feature``: the drop-in for ``open3d.pipelines.registration.compute_fpfh_feature``."""

from __future__ import annotations

import functools

import numpy as np
import open3d as o3d

from .errors import InvalidArgumentError
from .extractor import GraphiteExtractor
from .io.conversion import to_open3d_feature


@functools.lru_cache(maxsize=8)
def _default_extractor(radius: float | None, max_nn: int) -> GraphiteExtractor:
    """A cached extractor with the bundled weights per (radius, max_nn); the last 8 are kept."""
    return GraphiteExtractor(patch_radius=radius, patch_size=max_nn)


def search_param_to_patch(search_param) -> tuple[float | None, int]:
    """Map an Open3D KD-tree search parameter to (patch_radius, patch_size).

    ``KDTreeSearchParamHybrid(radius, max_nn)`` -> (radius, max_nn); ``KDTreeSearchParamRadius``
    -> (radius, 225); ``KDTreeSearchParamKNN(knn)`` -> (None, knn), i.e. kNN patches.
    """
    g = o3d.geometry
    if isinstance(search_param, g.KDTreeSearchParamHybrid):
        return float(search_param.radius), int(search_param.max_nn)
    if isinstance(search_param, g.KDTreeSearchParamRadius):
        return float(search_param.radius), 225
    if isinstance(search_param, g.KDTreeSearchParamKNN):
        return None, int(search_param.knn)
    raise InvalidArgumentError(
        "search_param must be an open3d.geometry.KDTreeSearchParamHybrid, ...Radius or ...KNN, "
        f"got {type(search_param).__name__}"
    )


def compute_graphite_feature(input, search_param, indices=None, *, extractor: GraphiteExtractor | None = None):
    """Graphite descriptors in Open3D's ``Feature`` form: swap it for ``compute_fpfh_feature``.

    Args:
        input: the (usually voxel-downsampled) cloud; any type ``GraphiteExtractor`` accepts.
            Normals are used if present, estimated on a copy otherwise.
        search_param: Open3D KD-tree search parameter; radius -> patch radius, max_nn -> patch size.
        indices: optional point indices to describe (as Open3D 0.20's FPFH); default every point.
        extractor: optional extractor to use instead of the cached default with bundled weights
            (its radius and patch size are then taken from ``search_param`` all the same).

    Returns:
        ``open3d.pipelines.registration.Feature`` with ``dimension() == 32`` and one column per
        point of ``input`` (or per index), ready for ``registration_ransac_based_on_feature_matching``
        and ``registration_fgr_based_on_feature_matching``.

    Example:
        >>> feat = compute_graphite_feature(pcd_down, o3d.geometry.KDTreeSearchParamHybrid(radius=0.25, max_nn=225))  # doctest: +SKIP
    """
    radius, max_nn = search_param_to_patch(search_param)
    if max_nn < 2:
        raise InvalidArgumentError(f"search_param max_nn/knn must be >= 2, got {max_nn}")
    if radius is not None and not radius > 0:
        raise InvalidArgumentError(f"search_param radius must be > 0, got {radius}")
    if extractor is None:
        ext = _default_extractor(radius, max_nn)
    else:
        ext = extractor.replace(patch_radius=radius, patch_size=max_nn)
    seeds = "all" if indices is None else np.asarray(indices, dtype=np.int64)
    return to_open3d_feature(ext.compute_descriptors(input, seeds=seeds))
