"""``compute_graphite_feature``: the drop-in for ``open3d.pipelines.registration.compute_fpfh_feature``."""

from __future__ import annotations

import functools
import os

import numpy as np
import open3d as o3d

from .config import NEAREST_NEIGHBOURS
from .errors import InvalidArgumentError
from .extractor import GraphiteExtractor
from .io.conversion import to_open3d_feature


@functools.lru_cache(maxsize=8)
def _cached_extractor(weights: str | None, radius: float | str | None, max_nn: int | None) -> GraphiteExtractor:
    """A cached extractor per (model, radius, max_nn); the last 8 are kept."""
    return GraphiteExtractor(weights, patch_radius=radius, patch_size=max_nn)


def search_param_to_patch(search_param) -> tuple[float | str, int | None]:
    """Map an Open3D KD-tree search parameter to the extractor's (patch_radius, patch_size).

    ``KDTreeSearchParamHybrid(radius, max_nn)`` -> (radius, max_nn); ``KDTreeSearchParamRadius``
    -> (radius, None), the model's own patch size; ``KDTreeSearchParamKNN(knn)`` -> ("knn", knn),
    nearest-neighbour patches.
    """
    g = o3d.geometry
    if isinstance(search_param, g.KDTreeSearchParamHybrid):
        return float(search_param.radius), int(search_param.max_nn)
    if isinstance(search_param, g.KDTreeSearchParamRadius):
        return float(search_param.radius), None
    if isinstance(search_param, g.KDTreeSearchParamKNN):
        return NEAREST_NEIGHBOURS, int(search_param.knn)
    raise InvalidArgumentError(
        "search_param must be None (the model's own patch radius and size), an open3d.geometry.KDTreeSearchParamHybrid, "
        f"...Radius or ...KNN, got {type(search_param).__name__}"
    )


def compute_graphite_feature(input, search_param=None, indices=None, *, extractor: GraphiteExtractor | None = None,
                             weights: str | os.PathLike | None = None, viewpoint=None):
    """Graphite descriptors in Open3D's ``Feature`` form: swap it for ``compute_fpfh_feature``.

    Args:
        input: the (usually voxel-downsampled) cloud; any type ``GraphiteExtractor`` accepts.
            Normals are used if present, estimated on a copy otherwise.
        search_param: None (recommended): the model's own patch radius, scaled by the cloud's
            point spacing, and its patch size. An Open3D KD-tree search parameter overrides them:
            radius -> patch radius, max_nn -> patch size (FPFH's radius is rarely the right
            one for the model: see docs/choosing_parameters.md).
        indices: optional point indices to describe (as Open3D 0.20's FPFH), integers in
            ``[0, N)``; default every point.
        extractor: optional extractor to use instead of a cached one for ``weights`` (with a
            ``search_param``, its radius and patch size are taken from it all the same).
        weights: a bundled model's name or a weights file (None: the default model); not with ``extractor``.
        viewpoint: the sensor position (3,) in the cloud's coordinates, e.g. ``(0, 0, 0)`` for a scan
            in its sensor's frame (see :class:`GraphiteExtractor`); None: the extractor's rule.

    Returns:
        ``open3d.pipelines.registration.Feature`` with ``dimension() == 32`` and one column per
        point of ``input`` (or per index), ready for ``registration_ransac_based_on_feature_matching``
        and ``registration_fgr_based_on_feature_matching``.

    Example:
        >>> feat = compute_graphite_feature(pcd_down, None)  # doctest: +SKIP
    """
    if extractor is not None and weights is not None:
        raise InvalidArgumentError("give extractor or weights, not both (the extractor carries its own weights)")
    if search_param is None:
        radius, max_nn = None, None
    else:
        radius, max_nn = search_param_to_patch(search_param)
        if max_nn is not None and max_nn < 2:
            raise InvalidArgumentError(f"search_param max_nn/knn must be >= 2, got {max_nn}")
        if radius != NEAREST_NEIGHBOURS and not radius > 0:
            raise InvalidArgumentError(f"search_param radius must be > 0, got {radius}")
    if extractor is None:
        ext = _cached_extractor(None if weights is None else str(weights), radius, max_nn)
    elif search_param is None:
        ext = extractor
    else:
        ext = extractor.replace(patch_radius=radius, patch_size=max_nn)
    if viewpoint is not None:
        ext = ext.replace(viewpoint=viewpoint)
    seeds = "all" if indices is None else np.asarray(indices)  # select_seeds refuses empty, float and out-of-range indices
    return to_open3d_feature(ext.compute_descriptors(input, seeds=seeds))

