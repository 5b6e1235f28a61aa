"""Telling a registration that worked from one that only looks like it did.

Open3D reports a fitness, but a plane registered onto a plane or a sphere onto a sphere reaches
fitness 1 with an arbitrary in-plane shift or rotation. :func:`assess_registration` adds the
conditioning of the point-to-plane problem at the solution: the smallest over the largest
eigenvalue of its 6x6 Gauss-Newton matrix, with rotations scaled by the overlap's size so the
number has no units. Near 0 means some motion is not pinned down by the geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .errors import check_positive, check_transformation
from .io.conversion import as_point_set, estimate_normals

#: Defaults of :func:`assess_registration`, chosen on the cases in tests/test_assessment.py.
MIN_FITNESS = 0.1
MIN_CONDITIONING = 0.02
#: A motion is "near the identity" below this rotation (degrees) and this translation (in units
#: of the registration's distance scale, e.g. the voxel size).
IDENTITY_DEGREES = 1.0
IDENTITY_TRANSLATION = 1.0


def as_transformation(transformation) -> np.ndarray:
    """A (4, 4) float64 copy of ``transformation`` (an array or an Open3D ``RegistrationResult``).

    Raises:
        InvalidArgumentError: not a finite 4 x 4 matrix (see :func:`graphite_features.errors.check_transformation`).
    """
    return check_transformation(transformation)


def is_unregistered(transformation, fitness: float, scale: float, *, min_fitness: float = MIN_FITNESS) -> bool:
    """True for the signature of a registration that found nothing: fitness below ``min_fitness``
    with a motion near the identity (under ``IDENTITY_DEGREES`` and ``IDENTITY_TRANSLATION * scale``).

    Args:
        transformation: (4, 4) array or ``RegistrationResult``; fitness: its fitness in [0, 1];
        scale: distance scale in cloud units (``register``'s voxel size).
    """
    T = as_transformation(transformation)
    cos = np.clip((np.trace(T[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    near_identity = np.degrees(np.arccos(cos)) < IDENTITY_DEGREES and np.linalg.norm(T[:3, 3]) < IDENTITY_TRANSLATION * scale
    return bool(fitness < min_fitness and near_identity)


@dataclass(frozen=True)
class RegistrationAssessment:
    """Verdict on a registration.

    Attributes:
        success: fitness >= min_fitness, conditioning >= min_conditioning and >= 6 overlap points.
        fitness: share of source points with a target point within ``max_distance`` after the motion.
        inlier_rmse: RMS distance of those points (cloud units).
        conditioning: lambda_min / lambda_max of the scaled point-to-plane matrix, in [0, 1].
        reason: empty on success, else what failed.
    """

    success: bool
    fitness: float
    inlier_rmse: float
    conditioning: float
    reason: str


def assess_registration(source, target, transformation, max_distance: float, *, min_fitness: float = MIN_FITNESS,
                        min_conditioning: float = MIN_CONDITIONING) -> RegistrationAssessment:
    """Judge ``transformation`` (4, 4), mapping ``source`` into ``target``.

    Args:
        source, target: any supported clouds (use the ones given to ``register``).
        transformation: (4, 4) array, or an Open3D ``RegistrationResult``.
        max_distance: overlap distance in cloud units (``register``'s ICP distance: 1 voxel).
        min_fitness, min_conditioning: success thresholds.

    Returns:
        RegistrationAssessment; ``success`` is False for a failed ``register`` (its identity
        result with fitness near 0, whose ``reason`` then says so).

    Raises:
        InvalidPointCloudError: a bad cloud. InvalidArgumentError: a transformation that is not
            a finite (4, 4) matrix, or a bad ``max_distance``.
    """
    T = as_transformation(transformation)
    max_distance = check_positive("max_distance", max_distance)
    src = as_point_set(source, name="source").points
    tgt_set = as_point_set(target, name="target")
    tgt = tgt_set.points
    moved = src @ T[:3, :3].T + T[:3, 3]
    dist, nn = cKDTree(tgt).query(moved, k=1, distance_upper_bound=max_distance, workers=-1)
    inlier = np.isfinite(dist)
    count = int(inlier.sum())
    fitness = count / len(src)
    rmse = float(np.sqrt(np.mean(dist[inlier] ** 2))) if count else 0.0
    unregistered = " with a near-identity motion (nothing was registered: check the units and voxel_size)"
    if count < 6:
        return RegistrationAssessment(False, fitness, rmse, 0.0, f"only {count} source points overlap the target"
                                      + (unregistered if is_unregistered(T, fitness, max_distance, min_fitness=min_fitness) else ""))
    normals = tgt_set.normals if tgt_set.normals is not None else estimate_normals(tgt, radius=3 * max_distance, max_nn=30)
    p = moved[inlier]
    n = normals[nn[inlier]]
    centre = p.mean(axis=0)
    size = float(np.sqrt(np.mean(np.sum((p - centre) ** 2, axis=1)))) or 1.0
    jac = np.hstack([np.cross((p - centre) / size, n), n])  # (K, 6): rotation (unitless) | translation
    eig = np.linalg.eigvalsh(jac.T @ jac)
    conditioning = float(max(eig[0], 0.0) / eig[-1]) if eig[-1] > 0 else 0.0
    reasons = []
    if fitness < min_fitness:
        reasons.append(f"fitness {fitness:.3f} < {min_fitness}"
                       + (unregistered if is_unregistered(T, fitness, max_distance, min_fitness=min_fitness) else ""))
    if conditioning < min_conditioning:
        reasons.append(f"conditioning {conditioning:.2e} < {min_conditioning} (the overlap does not pin down every motion: "
                       "a plane, a sphere, a cylinder or another symmetric shape)")
    return RegistrationAssessment(not reasons, fitness, rmse, conditioning, "; ".join(reasons))


def failure_message(fitness: float, voxel: float, voxel_note: str = "") -> str:
    """The one-line diagnosis of a registration with the failure signature (:func:`is_unregistered`),
    as ``register`` warns it and ``graphite register`` prints it; ``voxel_note`` e.g. " (estimated)"."""
    return (f"registration failed: fitness {fitness:.4f} with a near-identity motion at voxel_size={voxel:.4g}{voxel_note}; "
            "check that the clouds overlap and are in the units of voxel_size")
