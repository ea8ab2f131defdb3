"""Pure, batched, differentiable geometry for multi-view stereo (Kornia underneath).

Nothing here reads files or knows about models. Shapes are documented and checked at the door.
"""

from rmvsnet.geometry.cameras import (
    backproject,
    camera_centers,
    from_pinhole_camera,
    intrinsics_crop,
    intrinsics_scale,
    project,
    relative_pose,
    similarity_from_points,
    to_pinhole_camera,
)
from rmvsnet.geometry.homography import (
    homography_source_coords,
    plane_sweep_homographies,
    warp_to_plane,
    warp_to_planes,
)
from rmvsnet.geometry.hypotheses import (
    depth_hypotheses,
    nearest_hypothesis_index,
    num_depth_from_resolution,
)
from rmvsnet.geometry.photometric import image_gradients, window_mean, zncc
from rmvsnet.geometry.reprojection import (
    depth_to_points,
    geometric_consistency,
    reproject_depth,
    sample_map,
)
from rmvsnet.geometry.view_selection import select_source_views, view_selection_scores

__all__ = [
    "backproject",
    "camera_centers",
    "depth_hypotheses",
    "depth_to_points",
    "from_pinhole_camera",
    "geometric_consistency",
    "homography_source_coords",
    "image_gradients",
    "intrinsics_crop",
    "intrinsics_scale",
    "nearest_hypothesis_index",
    "num_depth_from_resolution",
    "plane_sweep_homographies",
    "project",
    "relative_pose",
    "similarity_from_points",
    "reproject_depth",
    "sample_map",
    "select_source_views",
    "view_selection_scores",
    "to_pinhole_camera",
    "warp_to_plane",
    "warp_to_planes",
    "window_mean",
    "zncc",
]
