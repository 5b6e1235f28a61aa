"""Stage-1 synthetic data: random primitive corners (shapes), their labels (labels), depth
cameras (render) and the two-view data set (dataset)."""

from .dataset import CornerViews, generate_corner_views, render_corner_pair, voxel_subsample
from .labels import apex_label, corner_score
from .render import MeshCaster, backproject, look_at, make_intrinsics, pixel_rays, render_depth, render_depth_and_faces
from .shapes import CORNER_KINDS, Corner, box_corner, cone_corner, flat_patch, make_corner, prism_corner, pyramid_corner

__all__ = [
    "CORNER_KINDS", "Corner", "CornerViews", "MeshCaster", "apex_label", "backproject", "box_corner", "cone_corner",
    "corner_score", "flat_patch", "generate_corner_views", "look_at", "make_corner", "make_intrinsics", "pixel_rays",
    "prism_corner", "pyramid_corner", "render_corner_pair", "render_depth", "render_depth_and_faces", "voxel_subsample",
]
