"""Labels of a synthetic corner: its saliency score from the mesh, its keypoint in a rendered view."""

from __future__ import annotations

import numpy as np
import trimesh

_SCORE_OUTER_RADIUS = 0.3
_SCORE_INNER_RADIUS = 0.1
_SCORE_DEFICIT_SCALE = 1.0  # radians


def _deficit_within(mesh: trimesh.Trimesh, center: np.ndarray, radius: float) -> float:
    """Net angular deficit (integrated Gaussian curvature, radians) of the interior
    vertices of ``mesh`` closer than ``radius`` to ``center``."""
    defects = 2.0 * np.pi - np.bincount(
        mesh.faces.ravel(), weights=mesh.face_angles.ravel(), minlength=len(mesh.vertices)
    )
    boundary = np.zeros(len(mesh.vertices), dtype=bool)
    edges = mesh.edges_sorted
    key = edges[:, 0].astype(np.int64) * len(mesh.vertices) + edges[:, 1]  # one integer per undirected edge
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    boundary[edges[counts[inverse] == 1].ravel()] = True  # an edge of a single face lies on the boundary
    near = np.linalg.norm(mesh.vertices - center, axis=1) < radius
    return float(defects[near & ~boundary].sum())


def corner_score(mesh: trimesh.Trimesh, apex: np.ndarray) -> float:
    """Saliency target ``S`` of a corner, from the angular deficit around its apex.

    With ``D(r)`` the net angular deficit (discrete integrated Gaussian curvature,
    ``sum(2*pi - sum of incident face angles)`` over interior mesh vertices within distance
    ``r`` of the apex, radians)::

        S = (1 - exp(-|D(0.3)| / 1 rad)) * clip(|D(0.1)| / |D(0.3)|, 0, 1)

    The first factor grows with the taper/height of the corner: 0 for a plane, 0.79 for a
    box corner (deficit pi/2), 0.23 for a low 10-sided pyramid or cone of slope 0.3, -> 1
    for tall spikes (deficit -> 2 pi). Inner (concave) and saddle-like corners use the
    magnitude. The second factor is the fraction of that curvature concentrated within 0.1
    units (about two voxels) of the apex: 1 for a sharp corner, lower for a rounded tip;
    gently curved "flat" patches get ``S`` of about 1e-3.

    Args:
        mesh: Corner surface; vertices within 0.3 of ``apex`` must be interior vertices
            and the apex must be a mesh vertex.
        apex: (3,) apex position.

    Returns:
        Score in [0, 1].
    """
    apex = np.asarray(apex, dtype=np.float64)
    outer = abs(_deficit_within(mesh, apex, _SCORE_OUTER_RADIUS))
    inner = abs(_deficit_within(mesh, apex, _SCORE_INNER_RADIUS))
    if outer < 1e-12:
        return 0.0
    sharp = 1.0 - np.exp(-outer / _SCORE_DEFICIT_SCALE)
    concentration = min(max(inner / outer, 0.0), 1.0)
    return float(np.clip(sharp * concentration, 0.0, 1.0))


def apex_label(points: np.ndarray, apex: np.ndarray) -> int:
    """Keypoint label of a view: the index of the sampled point (P, 3) closest to the apex (3,)."""
    return int(np.argmin(np.linalg.norm(points - apex, axis=1)))
