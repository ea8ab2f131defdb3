"""Pure, batched, differentiable geometry for multi-view stereo (Kornia underneath: cameras are
``kornia.geometry.camera.PinholeCamera`` or (K, E) tensors, warps are Kornia's ``warp_perspective`` / ``remap``).

Nothing here reads files or knows about models. Shapes are documented and checked at the door.
"""

from rmvsnet.geometry.cameras import (
    backproject,
    camera_centers,
    from_pinhole_camera,
    intrinsics_crop,
    intrinsics_scale,
    project,
    quarter_turn,
    quarter_turns_to_match,
    relative_pose,
    similarity_from_points,
    take_cameras,
    to_pinhole_camera,
)
from rmvsnet.geometry.homography import (
    BEHIND_CAMERA_EPS,
    homography_source_coords,
    plane_sweep_homographies,
    plane_sweep_samples,
    remap_to_planes,
    warp_to_plane,
    warp_to_planes,
)
from rmvsnet.geometry.hypotheses import (
    depth_at_index,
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
    "BEHIND_CAMERA_EPS",
    "backproject",
    "camera_centers",
    "depth_at_index",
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
    "plane_sweep_samples",
    "project",
    "remap_to_planes",
    "quarter_turn",
    "quarter_turns_to_match",
    "relative_pose",
    "similarity_from_points",
    "reproject_depth",
    "sample_map",
    "select_source_views",
    "take_cameras",
    "view_selection_scores",
    "to_pinhole_camera",
    "warp_to_plane",
    "warp_to_planes",
    "window_mean",
    "zncc",
]
