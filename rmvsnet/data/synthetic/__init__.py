"""Synthetic multi-view scenes with exact ground truth (depth, masks, point cloud, view pairs).

Scenes of several kinds — ``ring`` (DTU-like inward ring), ``walk`` (street walk-through with a wide
depth range), ``stereo`` (rectified small-baseline views, Middlebury-like) and the families
``objects``, ``wide``, ``lowtex``, ``repeat`` (:mod:`.families`, :mod:`.scenes`) — are raycast on the
CPU with Open3D (Embree). Appearance is view-consistent: solid procedural textures and photo-like
procedural images projected onto the surfaces (no optional package or download changes them),
Lambertian shading with cast shadows from one light, a background at infinity. Per-view photometric
variation (exposure, gamma, white balance, noise, blur, JPEG) imitates real cameras.

Seeds: training ``0..39999`` (:func:`training_scene_options` draws one training scene per seed),
tuning ``40000..49999``, held-out benchmark scenes ``>= 50000``.

Entry points: :func:`generate_scene` writes the plain scene layout (:mod:`rmvsnet.data.scene`);
:func:`build_scene` / :func:`build_scene_meshes` give the meshes for independent checks;
:func:`make_cameras` and :func:`render_view` render single views in memory.

Convention: the project's (world→camera E, pixel centres at integers, z-depth, 0 = no surface).
"""

from rmvsnet.data.synthetic.families import (
    FAMILIES,
    HELDOUT_SEED_START,
    TRAINING_FAMILIES,
    TUNING_SEEDS,
    training_scene_options,
)
from rmvsnet.data.synthetic.generate import (
    DEFAULTS,
    depth_range,
    describe_scene,
    generate_scene,
    point_visibility,
    render_memory_bytes,
    surface_samples,
)
from rmvsnet.data.synthetic.render import (
    PhotometricParams,
    RenderedView,
    apply_photometric,
    pinhole_rays,
    render_rays,
    render_view,
    sample_photometric,
    shade_points,
)
from rmvsnet.data.synthetic.scenes import KINDS, SyntheticScene, build_scene, look_at, make_cameras
from rmvsnet.data.synthetic.textures import Material, ValueNoise, random_material


def build_scene_meshes(seed: int = 0, kind: str = "ring", unit_scale: float = 1.0) -> list:
    """The legacy Open3D meshes of scene ``(seed, kind)`` (those :func:`generate_scene` renders).

    Example:
        >>> ms = build_scene_meshes(0, "walk")
        >>> len(ms) > 10, type(ms[0]).__name__
        (True, 'TriangleMesh')
    """
    return build_scene(seed, kind, unit_scale).meshes


__all__ = [
    "DEFAULTS",
    "FAMILIES",
    "HELDOUT_SEED_START",
    "KINDS",
    "TRAINING_FAMILIES",
    "TUNING_SEEDS",
    "Material",
    "PhotometricParams",
    "RenderedView",
    "SyntheticScene",
    "ValueNoise",
    "apply_photometric",
    "build_scene",
    "build_scene_meshes",
    "depth_range",
    "describe_scene",
    "generate_scene",
    "render_memory_bytes",
    "look_at",
    "make_cameras",
    "pinhole_rays",
    "point_visibility",
    "random_material",
    "render_rays",
    "render_view",
    "sample_photometric",
    "shade_points",
    "surface_samples",
    "training_scene_options",
]
