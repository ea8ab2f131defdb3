"""Scene layouts (meshes + materials + light + background) and camera rigs for the synthetic
generator.

World frame: z up, ground top at z = 0 (scene units before ``unit_scale``). Cameras use the
project convention: world→camera ``E = [[R, t], [0, 1]]``, x right, y down, z forward.

Kinds:
* ``ring``: objects on a table, cameras on rows of a hemisphere around them looking in (DTU-like,
  depth range about 1.5–2.5×);
* ``walk``: a street between buildings with objects, cameras walking along it (depths ~2–40);
* ``stereo``: objects in front of a back wall, cameras translated sideways with one orientation
  (rectified, small baseline, Middlebury-like);
* ``objects``: the ring rig around a table of objects of many sizes and texture scales, with thin
  rods, wires and hoops and an occluder in front;
* ``wide``: objects along a long ground strip seen from one end (depths ~2–60, wide depth range);
* ``lowtex``: floor, wall and objects mostly in flat or weakly textured materials;
* ``repeat``: tiled floor and wall, stripes, grids and checkers on the objects (repeated patterns),
  cameras translated along the wall.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from rmvsnet.data.synthetic.textures import Material, ValueNoise, random_material

__all__ = ["SceneObject", "Background", "SyntheticScene", "build_scene", "make_cameras", "look_at", "KINDS"]

KINDS = ("ring", "walk", "stereo", "objects", "wide", "lowtex", "repeat")
_KIND_CODE = {k: i for i, k in enumerate(KINDS)}
# Streams of the per-scene random generator (separate so that, e.g., more views do not change the meshes).
STREAM_LAYOUT, STREAM_CAMERAS, STREAM_PHOTOMETRIC, STREAM_GT = 0, 1, 2, 3
_SPHERE_RES = 24
_TORUS_RES = (48, 20)
_CYL_RES = 40


def scene_rng(seed: int, kind: str, stream: int) -> np.random.Generator:
    """Independent deterministic generator for one (seed, kind, stream)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), _KIND_CODE[kind], stream]))


@dataclass
class SceneObject:
    """A mesh with its material; ``R``/``t`` map the object's local texture frame to world."""

    name: str
    mesh: o3d.geometry.TriangleMesh
    material: Material
    smooth: bool
    R: np.ndarray
    t: np.ndarray
    casts_shadow: bool = True  # rooms: walls and ceiling must not put everything in shadow

    def __post_init__(self):
        self.mesh.compute_vertex_normals()
        self.triangles = np.asarray(self.mesh.triangles, dtype=np.int64)
        self.vertices = np.asarray(self.mesh.vertices, dtype=np.float64)
        self.vertex_normals = np.asarray(self.mesh.vertex_normals, dtype=np.float64)


@dataclass
class Background:
    """What rays that hit nothing see, as a function of direction only (at infinity, so view-consistent)."""

    kind: str  # "sky" (gradient + clouds), "noise" (textured backdrop) or "photo" (panorama)
    colors: np.ndarray  # (2, 3) horizon, zenith
    period: float = 0.5
    photo: str | None = None

    def color(self, d: np.ndarray, noise: ValueNoise, footprint: float | None = None) -> np.ndarray:
        """Colours (N, 3) for unit directions ``d`` (N, 3); ``footprint`` is a pixel's angle (radians)."""
        from rmvsnet.data.synthetic.textures import photo_pyramid, sample_mip

        up = np.clip(d[:, 2:3], -1, 1).astype(np.float32)
        base = self.colors[0] * (1 - np.abs(up)) + self.colors[1] * np.abs(up)
        if self.kind == "sky":
            clouds = noise.fbm(d / self.period + 50.0, 4, None if footprint is None else footprint / self.period)
            return (base + 0.35 * np.clip(clouds[:, None] - 0.45, 0, 1) * (up > 0)).astype(np.float32)
        if self.kind == "photo":
            levels = photo_pyramid(self.photo) if self.photo else None
            if levels is not None:
                lon = np.arctan2(d[:, 1], d[:, 0])
                lat = np.arcsin(np.clip(d[:, 2], -1, 1))
                s = max(levels[0].shape[:2]) / (2 * np.pi * self.period)  # texels per radian
                fp = None if footprint is None else np.full(d.shape[0], footprint * s)
                return (0.8 * sample_mip(levels, lon * s, -lat * s, fp)).astype(np.float32)
        cell = self.period / 4
        t = noise.fbm(d / cell + 80.0, 5, None if footprint is None else footprint / cell)[:, None]
        return (base * (0.6 + 0.8 * t)).astype(np.float32)


@dataclass
class SyntheticScene:
    """Meshes, materials, light and background of one synthetic scene.

    ``light_dir`` is the unit direction towards the light; shading is
    ``albedo·(ambient + (1 − ambient)·max(0, n·light_dir)·unshadowed)·light_color`` — it depends on the
    surface only, so it is the same in every view.
    """

    kind: str
    seed: int
    objects: list[SceneObject]
    light_dir: np.ndarray
    ambient: float
    light_color: np.ndarray
    background: Background
    noise: ValueNoise
    layout: dict = field(default_factory=dict)
    unit_scale: float = 1.0

    @property
    def meshes(self) -> list[o3d.geometry.TriangleMesh]:
        """The legacy Open3D meshes, in geometry-id order of :meth:`raycasting_scene`."""
        return [o.mesh for o in self.objects]

    def raycasting_scene(self) -> o3d.t.geometry.RaycastingScene:
        """A fresh :class:`open3d.t.geometry.RaycastingScene` holding every mesh (geometry id = index)."""
        rc = o3d.t.geometry.RaycastingScene()
        for o in self.objects:
            rc.add_triangles(
                o3d.core.Tensor(o.vertices.astype(np.float32)), o3d.core.Tensor(o.triangles.astype(np.uint32))
            )
        return rc

    def shadow_scene(self) -> o3d.t.geometry.RaycastingScene:
        """Raycasting scene of the shadow casters (cached; all objects unless some are marked otherwise)."""
        if getattr(self, "_shadow_rc", None) is None:
            rc = o3d.t.geometry.RaycastingScene()
            for o in self.objects:
                if o.casts_shadow:
                    rc.add_triangles(o3d.core.Tensor(o.vertices.astype(np.float32)),
                                     o3d.core.Tensor(o.triangles.astype(np.uint32)))
            self._shadow_rc = rc
        return self._shadow_rc

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds (min (3,), max (3,)) of all meshes."""
        vs = np.concatenate([o.vertices for o in self.objects])
        return vs.min(0), vs.max(0)


# ----------------------------------------------------------------------------- primitives


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _primitive(shape: str, dims: tuple[float, ...]) -> tuple[o3d.geometry.TriangleMesh, bool]:
    """Mesh centred at the origin in its local frame, and whether it is smooth-shaded."""
    M = o3d.geometry.TriangleMesh
    if shape == "box":
        w, d, h = dims
        m = M.create_box(w, d, h)
        m.translate((-w / 2, -d / 2, -h / 2))
        return m, False
    if shape == "sphere":
        return M.create_sphere(dims[0], _SPHERE_RES), True
    if shape == "torus":
        return M.create_torus(dims[0], dims[1], *_TORUS_RES), True
    if shape == "cylinder":
        m = M.create_cylinder(dims[0], dims[1], _CYL_RES, 1)
        return m, False
    if shape == "cone":
        m = M.create_cone(dims[0], dims[1], _CYL_RES, 1)
        m.translate((0, 0, -dims[1] / 2))
        return m, False
    raise ValueError(shape)


def _place(shape, dims, R, center, material, name, rest_on: float | None = None) -> SceneObject:
    """Rotate by R, translate to ``center``; with ``rest_on`` the lowest vertex is put at that height."""
    mesh, smooth = _primitive(shape, dims)
    mesh.rotate(R, center=(0, 0, 0))
    t = np.asarray(center, dtype=np.float64).copy()
    if rest_on is not None:
        t[2] = rest_on - np.asarray(mesh.vertices)[:, 2].min()
    mesh.translate(t)
    return SceneObject(name, mesh, material, smooth, R, t)


def _random_object(rng, feature_scale, size, weights=(0.35, 0.2, 0.15, 0.15, 0.15)):
    """Random shape with dims scaled by ``size``; returns (shape, dims, R, footprint radius)."""
    shape = ("box", "sphere", "torus", "cylinder", "cone")[rng.choice(5, p=np.asarray(weights) / np.sum(weights))]
    if shape == "box":
        dims = tuple(size * rng.uniform(0.3, 1.0, 3))
        R = _rot_z(rng.uniform(0, np.pi))
        if rng.random() < 0.2:
            R = _random_rotation(rng)
        rad = 0.5 * np.linalg.norm(dims[:2]) if rng.random() >= 0.2 else 0.5 * np.linalg.norm(dims)
    elif shape == "sphere":
        dims = (size * rng.uniform(0.2, 0.5),)
        R = _random_rotation(rng)
        rad = dims[0]
    elif shape == "torus":
        r0 = size * rng.uniform(0.25, 0.45)
        dims = (r0, r0 * rng.uniform(0.2, 0.45))
        R = _rot_z(rng.uniform(0, np.pi)) @ _rot_x(rng.choice([0.0, np.pi / 2, rng.uniform(0, np.pi)]))
        rad = dims[0] + dims[1]
    else:
        dims = (size * rng.uniform(0.12, 0.35), size * rng.uniform(0.4, 1.2))
        R = _rot_z(rng.uniform(0, np.pi))
        if shape == "cylinder" and rng.random() < 0.25:  # a log lying on its side
            R = R @ _rot_x(np.pi / 2)
            rad = max(dims[0], dims[1] / 2)
        else:
            rad = dims[0]
    return shape, dims, R, rad


def _scatter(rng, n, sample_xy, radii, min_gap=0.02, tries=60):
    """Place up to n discs without overlap; sample_xy() draws a candidate centre."""
    placed = []
    for r in radii[:n]:
        for _ in range(tries):
            xy = sample_xy(r)
            if xy is None:
                continue
            if all(p is None or np.hypot(*(xy - p)) >= r + q + min_gap for p, q in placed):
                placed.append((xy, r))
                break
        else:
            placed.append((None, r))
    return [p for p, _ in placed]


def _light(rng, elev_range=(25, 75)):
    el = np.deg2rad(rng.uniform(*elev_range))
    az = rng.uniform(0, 2 * np.pi)
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def _background(rng, feature_scale):
    from rmvsnet.data.synthetic.textures import PHOTO_NAMES, _random_color

    kind = ("sky", "noise", "photo")[rng.choice(3, p=[0.4, 0.3, 0.3])]
    if kind == "sky":
        horizon = rng.uniform([0.65, 0.7, 0.75], [0.9, 0.9, 0.95])
        colors = np.stack([horizon, rng.uniform([0.2, 0.35, 0.6], [0.45, 0.6, 0.9])])
    else:
        colors = np.stack([_random_color(rng, 0.2, 0.8), _random_color(rng, 0.2, 0.8)])
    return Background(kind, colors, period=rng.uniform(0.15, 0.6), photo=PHOTO_NAMES[rng.integers(len(PHOTO_NAMES))])


# ----------------------------------------------------------------------------- layouts


def _layout_ring(rng):
    fs = 1.0
    objects = []
    mat = random_material(rng, fs, weights=(0.4, 0.1, 0.15, 0.35, 0.0))
    table_r = rng.uniform(0.95, 1.2)
    if rng.random() < 0.5:
        objects.append(_place("cylinder", (table_r, 0.1), np.eye(3), (0, 0, -0.05), mat, "table"))
    else:
        s = 2 * table_r * 0.9
        objects.append(_place("box", (s, s, 0.1), _rot_z(rng.uniform(0, np.pi / 2)), (0, 0, -0.05), mat, "table"))
    n = int(rng.integers(5, 11))
    specs = [_random_object(rng, fs, rng.uniform(0.25, 0.6)) for _ in range(n)]
    area = 0.75 * table_r

    def sample_xy(r):
        xy = rng.uniform(-area, area, 2)
        return xy if np.hypot(*xy) + r < area + 0.1 else None

    spots = _scatter(rng, n, sample_xy, [s[3] for s in specs])
    for i, ((shape, dims, R, _), xy) in enumerate(zip(specs, spots, strict=True)):
        if xy is None:
            continue
        obj = _place(shape, dims, R, (xy[0], xy[1], 0), random_material(rng, fs), f"{shape}{i}", rest_on=0.0)
        objects.append(obj)
        if shape == "box" and np.allclose(R[2], [0, 0, 1]) and rng.random() < 0.4:  # stack a small object on top
            top = obj.vertices[:, 2].max()
            small = min(dims[0], dims[1]) * rng.uniform(0.4, 0.8)
            shape2, dims2, R2, _ = _random_object(rng, fs, small, weights=(0.4, 0.3, 0.0, 0.15, 0.15))
            objects.append(_place(shape2, dims2, R2 if shape2 != "cylinder" else np.eye(3), (xy[0], xy[1], 0),
                                  random_material(rng, fs), f"{shape2}{i}_top", rest_on=top))
    return objects, {"target": np.array([0.0, 0.0, 0.12]), "table_radius": table_r}, fs


def _layout_room(rng, fs):
    """An indoor walk-through: a long room with furniture; walls and ceiling cast no shadows."""
    objects = []
    half = rng.uniform(2.5, 4.0)
    end_y = rng.uniform(24.0, 30.0)
    height = rng.uniform(2.8, 4.0)
    wall_w = (0.3, 0.1, 0.15, 0.3, 0.15)
    floor_mat = random_material(rng, fs, weights=(0.3, 0.1, 0.25, 0.35, 0.0))
    objects.append(_place("box", (2 * half + 2, end_y + 8, 0.2), np.eye(3), (0, end_y / 2, -0.1), floor_mat, "floor"))
    ceiling = _place("box", (2 * half + 2, end_y + 8, 0.2), np.eye(3), (0, end_y / 2, height + 0.1),
                     random_material(rng, fs, weights=wall_w), "ceiling")
    ceiling.casts_shadow = False
    objects.append(ceiling)
    for side in (-1, 1):
        # wall segments with their own materials; wall boxes overlap the floor and ceiling edges
        y = -4.0
        k = 0
        while y < end_y + 4:
            length = rng.uniform(4.0, 12.0)
            center = (side * (half + 0.15), y + length / 2, height / 2)
            w = _place("box", (0.3, length, height + 0.4), np.eye(3), center,
                       random_material(rng, fs, weights=wall_w), f"wall{side:+d}_{k}")
            w.casts_shadow = False
            objects.append(w)
            y += length
            k += 1
    for name, y in (("end_wall", end_y + 0.15), ("back_wall", -4.15)):
        w = _place("box", (2 * half + 2, 0.3, height + 0.4), np.eye(3), (0, y, height / 2),
                   random_material(rng, fs, weights=wall_w), name)
        w.casts_shadow = False
        objects.append(w)
    n = int(rng.integers(8, 16))
    corridor = 1.1
    specs = []
    for _ in range(n):
        u = rng.random()
        if u < 0.3:  # shelf or cabinet against a wall
            dims = (rng.uniform(0.4, 0.8), rng.uniform(0.8, 2.5), rng.uniform(0.8, min(2.4, height - 0.2)))
            specs.append(("box", dims, np.eye(3), 0.5 * np.hypot(dims[0], dims[1]), "wall"))
        elif u < 0.45:  # column
            dims = (rng.uniform(0.12, 0.3), height + 0.1)
            specs.append(("cylinder", dims, np.eye(3), dims[0], "free"))
        elif u < 0.65:  # table
            dims = (rng.uniform(0.6, 1.2), rng.uniform(0.6, 1.6), rng.uniform(0.7, 0.8))
            specs.append(("box", dims, _rot_z(rng.normal(0, 0.2)), 0.5 * np.hypot(dims[0], dims[1]), "free"))
        else:
            shape, dims, R, rad = _random_object(rng, fs, rng.uniform(0.5, 1.0))
            specs.append((shape, dims, R, rad, "free"))

    def sample_xy_for(where):
        def sample_xy(r):
            if where == "wall":
                side = rng.choice([-1, 1])
                return np.array([side * (half - r - 0.02), rng.uniform(1.0, end_y - 1)])
            x = rng.uniform(-half + r, half - r)
            return None if abs(x) < corridor + r else np.array([x, rng.uniform(1.0, end_y - 1)])
        return sample_xy

    placed = []
    for i, (shape, dims, R, rad, where) in enumerate(specs):
        xy = _scatter(rng, 1, sample_xy_for(where), [rad], min_gap=0.1)[0]
        if xy is None or any(np.hypot(*(xy - p)) < rad + q + 0.1 for p, q in placed):
            continue
        placed.append((xy, rad))
        objects.append(_place(shape, dims, R, (xy[0], xy[1], 0), random_material(rng, fs), f"{shape}{i}", rest_on=0.0))
    return objects, {"half_width": half, "path_length": 20.0, "end_y": end_y, "room": 1.0}, fs


def _layout_walk(rng):
    fs = 4.0
    if rng.random() < 0.35:
        return _layout_room(rng, fs / 2)
    objects = []
    half = rng.uniform(3.0, 5.0)  # half street width
    end_y = rng.uniform(32.0, 38.0)
    path_len = 20.0
    ground_mat = random_material(rng, fs, weights=(0.4, 0.05, 0.1, 0.45, 0.0))
    # the ground reaches just past the buildings (y from -12 to behind the end building)
    objects.append(_place("box", (2 * half + 26.0, end_y + 20.0, 0.2), np.eye(3), (0, end_y / 2 - 3.0, -0.1),
                          ground_mat, "ground"))
    for side in (-1, 1):
        y = -12.0
        k = 0
        while y < end_y:
            length = rng.uniform(3.0, 10.0)
            gap = rng.choice([0.0, rng.uniform(0.5, 3.0)], p=[0.6, 0.4])
            depth = rng.uniform(4.0, 10.0)
            height = rng.uniform(3.0, 16.0)
            setback = rng.uniform(0.0, 1.5)
            cx = side * (half + setback + depth / 2)
            mat = random_material(rng, fs, weights=(0.25, 0.15, 0.2, 0.3, 0.1))
            objects.append(_place("box", (depth, length, height), np.eye(3), (cx, y + length / 2, height / 2), mat,
                                  f"building{side:+d}_{k}"))
            y += length + gap
            k += 1
    width = 2 * half + 30
    h_end = rng.uniform(8.0, 20.0)
    objects.append(_place("box", (width, 6.0, h_end), np.eye(3), (0, end_y + 3.0, h_end / 2),
                          random_material(rng, fs), "end_building"))
    if rng.random() < 0.5:  # a bridge over the street occludes part of the sky
        by = rng.uniform(8.0, end_y - 5)
        objects.append(_place("box", (2 * half + 2, rng.uniform(1.5, 3.0), 1.0), np.eye(3),
                              (0, by, rng.uniform(4.5, 7.0)), random_material(rng, fs), "bridge"))
    n = int(rng.integers(8, 17))
    corridor = 1.3  # keep the camera path free

    def sample_xy(r):
        x = rng.uniform(-half + r, half - r)
        if abs(x) < corridor + r:
            return None
        return np.array([x, rng.uniform(1.5, end_y - 1)])

    specs = []
    for _ in range(n):
        u = rng.random()
        if u < 0.25:  # car-like box
            dims = (rng.uniform(1.6, 2.0), rng.uniform(3.5, 4.6), rng.uniform(1.2, 1.7))
            specs.append(("box", dims, _rot_z(rng.choice([0, np.pi]) + rng.normal(0, 0.1)),
                          0.5 * np.hypot(dims[0], dims[1])))
        elif u < 0.45:  # pole
            dims = (rng.uniform(0.06, 0.15), rng.uniform(2.5, 5.0))
            specs.append(("cylinder", dims, np.eye(3), dims[0]))
        else:
            specs.append(_random_object(rng, fs, rng.uniform(0.8, 2.2)))
    spots = _scatter(rng, n, sample_xy, [s[3] for s in specs], min_gap=0.2)
    for i, ((shape, dims, R, _), xy) in enumerate(zip(specs, spots, strict=True)):
        if xy is None:
            continue
        objects.append(_place(shape, dims, R, (xy[0], xy[1], 0), random_material(rng, fs), f"{shape}{i}", rest_on=0.0))
    return objects, {"half_width": half, "path_length": path_len, "end_y": end_y}, fs


def _thin_structures(rng, fs, n, area, height, objects, ground=0.0):
    """``n`` thin rods, wires and hoops inside ``area`` ((x0, x1), (y0, y1)); radius 0.3–2 % of ``fs``."""
    for i in range(n):
        u = rng.random()
        x, y = rng.uniform(*area[0]), rng.uniform(*area[1])
        r = fs * rng.uniform(0.003, 0.02)
        mat = random_material(rng, fs, weights=(0.3, 0.2, 0.0, 0.0, 0.5))
        if u < 0.5:  # standing rod
            h = height * rng.uniform(0.4, 1.0)
            objects.append(_place("cylinder", (r, h), _rot_x(rng.normal(0, 0.08)), (x, y, 0), mat, f"rod{i}",
                                  rest_on=ground))
        elif u < 0.8:  # a wire stretched across, at some height
            L = fs * rng.uniform(0.8, 2.0)
            R = _rot_z(rng.uniform(0, np.pi)) @ _rot_x(np.pi / 2)
            objects.append(_place("cylinder", (r, L), R, (x, y, ground + height * rng.uniform(0.2, 0.9)), mat,
                                  f"wire{i}"))
        else:  # a thin hoop standing on its rim
            r0 = fs * rng.uniform(0.08, 0.25)
            R = _rot_z(rng.uniform(0, np.pi)) @ _rot_x(np.pi / 2)
            objects.append(_place("torus", (r0, r * 1.5), R, (x, y, 0), mat, f"hoop{i}", rest_on=ground))


def _scale_spread(rng, lo=0.25, hi=4.0):
    """A log-uniform texture scale factor: textures at many scales across objects."""
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def _layout_objects(rng):
    fs = 1.0
    objects = []
    table_r = rng.uniform(0.95, 1.25)
    s = 2 * table_r * 0.9
    objects.append(_place("box", (s, s, 0.1), _rot_z(rng.uniform(0, np.pi / 2)), (0, 0, -0.05),
                          random_material(rng, fs * _scale_spread(rng), weights=(0.3, 0.1, 0.15, 0.35, 0.0, 0.1)),
                          "table"))
    n = int(rng.integers(6, 15))
    specs = [_random_object(rng, fs, float(np.exp(rng.uniform(np.log(0.12), np.log(0.7))))) for _ in range(n)]
    area = 0.75 * table_r

    def sample_xy(r):
        xy = rng.uniform(-area, area, 2)
        return xy if np.hypot(*xy) + r < area + 0.1 else None

    spots = _scatter(rng, n, sample_xy, [q[3] for q in specs])
    weights = (0.28, 0.12, 0.1, 0.3, 0.1, 0.05, 0.05)
    for i, ((shape, dims, R, _), xy) in enumerate(zip(specs, spots, strict=True)):
        if xy is None:
            continue
        lift = 0.0 if rng.random() < 0.85 else rng.uniform(0.05, 0.3)  # a few float (hidden stands)
        objects.append(_place(shape, dims, R, (xy[0], xy[1], 0), random_material(rng, fs * _scale_spread(rng),
                                                                                  weights=weights),
                              f"{shape}{i}", rest_on=lift))
    _thin_structures(rng, 0.6, int(rng.integers(2, 6)), ((-area, area), (-area, area)), 0.6, objects)
    if rng.random() < 0.6:  # an occluder on the table's edge, between some cameras and the objects
        a = rng.uniform(0, 2 * np.pi)
        c = 0.85 * table_r * np.array([np.cos(a), np.sin(a)])
        dims = (rng.uniform(0.05, 0.15), rng.uniform(0.3, 0.6), rng.uniform(0.4, 0.9))
        objects.append(_place("box", dims, _rot_z(a), (c[0], c[1], 0), random_material(rng, fs), "occluder",
                              rest_on=0.0))
    return objects, {"target": np.array([0.0, 0.0, 0.12]), "table_radius": table_r}, fs


def _layout_wide(rng):
    fs = 3.0
    objects = []
    half = rng.uniform(2.0, 5.0)
    length = rng.uniform(45.0, 70.0)
    objects.append(_place("box", (2 * half, length + 6.0, 0.2), np.eye(3), (0, length / 2 - 3.0, -0.1),
                          random_material(rng, fs * _scale_spread(rng, 0.3, 2.0),
                                          weights=(0.35, 0.1, 0.1, 0.35, 0.0, 0.1)), "strip"))
    if rng.random() < 0.6:  # a far wall closes the strip (else the sky is behind the far end)
        h = rng.uniform(4.0, 15.0)
        objects.append(_place("box", (2 * half + 10, 1.0, h), np.eye(3), (0, length - 2.5, h / 2),
                              random_material(rng, fs * 2), "far_wall"))
    n = int(rng.integers(14, 28))
    specs, ys = [], []
    for _ in range(n):
        y = float(np.exp(rng.uniform(np.log(3.0), np.log(length - 4.0))))  # as many near as far objects
        size = rng.uniform(0.6, 1.6) * (1.0 + 0.06 * y)  # far objects larger, so they stay visible
        specs.append(_random_object(rng, fs, size))
        ys.append(y)
    for i, ((shape, dims, R, rad), y) in enumerate(zip(specs, ys, strict=True)):
        x = rng.uniform(-half + rad, half - rad) if half > rad else 0.0
        objects.append(_place(shape, dims, R, (x, y, 0), random_material(rng, fs * _scale_spread(rng)),
                              f"{shape}{i}", rest_on=0.0))
    # fence posts and wires: thin, repeated, at all distances
    if rng.random() < 0.7:
        side = rng.choice([-1, 1])
        y0, gap = rng.uniform(3.0, 8.0), rng.uniform(1.0, 3.0)
        mat = random_material(rng, fs, weights=(0.4, 0.0, 0.0, 0.0, 0.6))
        r = rng.uniform(0.03, 0.08)
        for k, y in enumerate(np.arange(y0, length - 4, gap)):
            objects.append(_place("cylinder", (r, 1.2), np.eye(3), (side * (half - 0.2), y, 0), mat, f"post{k}",
                                  rest_on=0.0))
    _thin_structures(rng, 3.0, int(rng.integers(1, 4)), ((-half, half), (4.0, 20.0)), 3.0, objects)
    return objects, {"half_width": half, "length": length}, fs


def _layout_flat(rng, weights, floor_weights, wall_weights, fs):
    """Floor, back wall and objects between them (the ``lowtex`` and ``repeat`` families)."""
    objects = []
    wall_y = rng.uniform(5.0, 8.0)
    objects.append(_place("box", (24.0, wall_y + 4.0, 0.2), np.eye(3), (0, (wall_y - 4.0) / 2, -0.1),
                          random_material(rng, fs * _scale_spread(rng, 0.5, 2.0), weights=floor_weights), "floor"))
    objects.append(_place("box", (24.0, 0.4, 9.0), np.eye(3), (0, wall_y + 0.2, 4.5),
                          random_material(rng, fs * _scale_spread(rng, 0.5, 2.0), weights=wall_weights), "wall"))
    n = int(rng.integers(5, 11))
    specs = [_random_object(rng, fs, rng.uniform(0.5, 1.4)) for _ in range(n)]

    def sample_xy(r):
        y = rng.uniform(2.0, wall_y - 0.5 - r)
        return np.array([rng.uniform(-0.6, 0.6) * y, y])

    spots = _scatter(rng, n, sample_xy, [q[3] for q in specs], min_gap=0.05)
    for i, ((shape, dims, R, _), xy) in enumerate(zip(specs, spots, strict=True)):
        if xy is None:
            continue
        lift = 0.0 if rng.random() < 0.75 else rng.uniform(0.3, 1.2)
        objects.append(_place(shape, dims, R, (xy[0], xy[1], 0), random_material(rng, fs * _scale_spread(rng, 0.5, 2),
                                                                                  weights=weights),
                              f"{shape}{i}", rest_on=lift))
    _thin_structures(rng, 2.0, int(rng.integers(0, 3)), ((-2.0, 2.0), (2.0, wall_y - 1.0)), 2.0, objects)
    return objects, {"wall_y": wall_y}, fs


def _layout_lowtex(rng):
    # mostly constant and low-contrast materials; a little texture remains (as on real walls and tables)
    return _layout_flat(rng, weights=(0.1, 0.0, 0.0, 0.05, 0.45, 0.0, 0.0, 0.4),
                        floor_weights=(0.1, 0.0, 0.0, 0.0, 0.4, 0.0, 0.0, 0.5),
                        wall_weights=(0.0, 0.0, 0.0, 0.0, 0.6, 0.0, 0.05, 0.35), fs=2.0)


def _layout_repeat(rng):
    return _layout_flat(rng, weights=(0.05, 0.35, 0.2, 0.05, 0.0, 0.2, 0.15),
                        floor_weights=(0.0, 0.1, 0.3, 0.0, 0.0, 0.4, 0.2),
                        wall_weights=(0.0, 0.25, 0.1, 0.0, 0.0, 0.45, 0.2), fs=2.0)


def _layout_stereo(rng):
    fs = 2.0
    objects = []
    wall_y = rng.uniform(6.0, 9.0)
    # floor and wall just cover what the cameras (hfov <= 60 deg, yaw <= 8 deg) can see
    objects.append(_place("box", (20.0, wall_y + 3.0, 0.2), np.eye(3), (0, (wall_y - 3.0) / 2, -0.1),
                          random_material(rng, fs, weights=(0.4, 0.05, 0.1, 0.3, 0.15)), "floor"))
    objects.append(_place("box", (20.0, 0.4, 8.0), np.eye(3), (0, wall_y + 0.2, 4.0),
                          random_material(rng, fs, weights=(0.35, 0.1, 0.1, 0.25, 0.2)), "wall"))
    n = int(rng.integers(5, 11))
    specs = [_random_object(rng, fs, rng.uniform(0.5, 1.3)) for _ in range(n)]
    # Middlebury scenes hold many textureless surfaces: raise the share of constant materials
    weights = (0.25, 0.1, 0.1, 0.3, 0.25)

    def sample_xy(r):
        y = rng.uniform(2.0, wall_y - 0.5 - r)
        x = rng.uniform(-0.55, 0.55) * y
        return np.array([x, y])

    spots = _scatter(rng, n, sample_xy, [s[3] for s in specs], min_gap=0.05)
    for i, ((shape, dims, R, _), xy) in enumerate(zip(specs, spots, strict=True)):
        if xy is None:
            continue
        lift = 0.0 if rng.random() < 0.7 else rng.uniform(0.3, 1.2)  # some objects sit on hidden stands
        objects.append(_place(shape, dims, R, (xy[0], xy[1], 0), random_material(rng, fs, weights=weights),
                              f"{shape}{i}", rest_on=lift))
    return objects, {"wall_y": wall_y}, fs


_LAYOUTS = {"ring": _layout_ring, "walk": _layout_walk, "stereo": _layout_stereo, "objects": _layout_objects,
            "wide": _layout_wide, "lowtex": _layout_lowtex, "repeat": _layout_repeat}


def build_scene(seed: int = 0, kind: str = "ring", unit_scale: float = 1.0,
                texture_scale: float = 1.0) -> SyntheticScene:
    """Build the meshes, materials, light and background of scene ``(seed, kind)``.

    ``texture_scale`` multiplies every material's texture wavelength (appearance only, not geometry).

    The layout does not depend on the number of views or the image size, so tests can rebuild it
    and raycast against exactly the surfaces :func:`rmvsnet.data.synthetic.generate_scene` rendered.

    Example:
        >>> s = build_scene(0, "ring")
        >>> s.kind, len(s.meshes) >= 3, s.objects[0].name
        ('ring', True, 'table')
    """
    if kind not in _LAYOUTS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    rng = scene_rng(seed, kind, STREAM_LAYOUT)
    noise = ValueNoise(rng)
    objects, layout, fs = _LAYOUTS[kind](rng)
    light = _light(rng, (35, 75) if kind in ("walk", "wide") else (25, 70))
    ambient = float(rng.uniform(0.25, 0.5))
    light_color = rng.uniform(0.9, 1.1, 3) * rng.uniform(0.9, 1.15)
    bg = _background(rng, fs)
    if kind in ("walk", "wide"):
        bg.kind = "sky"
    if texture_scale != 1.0:
        for o in objects:
            o.material.period *= float(texture_scale)
    if unit_scale != 1.0:
        for o in objects:
            o.mesh.scale(unit_scale, center=(0, 0, 0))
            o.t = o.t * unit_scale
            o.__post_init__()
        layout = {k: v * unit_scale for k, v in layout.items()}
    layout["feature_scale"] = fs
    return SyntheticScene(kind, int(seed), objects, light, ambient, light_color, bg, noise, layout, float(unit_scale))


# ----------------------------------------------------------------------------- cameras


def look_at(center: np.ndarray, target: np.ndarray, up: np.ndarray | None = None, roll: float = 0.0) -> np.ndarray:
    """World→camera E (4, 4) of a camera at ``center`` looking at ``target`` (x right, y down, z forward;
    ``up`` defaults to world +z).

    Example:
        >>> E = look_at(np.array([0.0, -2.0, 0.0]), np.zeros(3))
        >>> (E[:3, :3] @ np.zeros(3) + E[:3, 3]).round(6).tolist()  # target on the optical axis
        [0.0, 0.0, 2.0]
    """
    up = np.array([0.0, 0.0, 1.0]) if up is None else up
    f = target - center
    f = f / np.linalg.norm(f)
    r = np.cross(f, up)
    r = r / np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])
    if roll:
        c, s = np.cos(roll), np.sin(roll)
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ R
    E = np.eye(4)
    E[:3, :3] = R
    E[:3, 3] = -R @ center
    return E


def _intrinsics(rng, size, hfov_range):
    W, H = size
    hfov = np.deg2rad(rng.uniform(*hfov_range))
    f = (W / 2) / np.tan(hfov / 2)
    K = np.array([[f, 0, (W - 1) / 2 + rng.uniform(-0.02, 0.02) * W],
                  [0, f, (H - 1) / 2 + rng.uniform(-0.02, 0.02) * H],
                  [0, 0, 1.0]])
    return K


def make_cameras(scene: SyntheticScene, num_views: int, size: tuple[int, int],
                 baseline_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Intrinsics K (3, 3) (shared by all views) and world→camera extrinsics E (V, 4, 4).

    Deterministic in ``(scene.seed, scene.kind, num_views, size, baseline_scale)``; ``baseline_scale``
    multiplies the spacing of neighbouring cameras (angle steps on rings and arcs, translations elsewhere).

    Example:
        >>> K, E = make_cameras(build_scene(0, "stereo"), 3, (64, 48))
        >>> K.shape, E.shape, bool(np.allclose(E[0, :3, :3], E[2, :3, :3]))  # rectified: one orientation
        ((3, 3), (3, 4, 4), True)
    """
    rng = scene_rng(scene.seed, scene.kind, STREAM_CAMERAS)
    s = scene.unit_scale
    L = scene.layout
    V = int(num_views)
    bs = float(baseline_scale)
    Es = []
    if scene.kind in ("ring", "objects"):
        K = _intrinsics(rng, size, (38, 50))
        radius = rng.uniform(2.3, 2.8)
        per_row = max(2, min(V, int(rng.integers(7, 13))))
        rows = int(np.ceil(V / per_row))
        step = np.deg2rad(rng.uniform(9.0, 16.0)) * bs
        az0 = rng.uniform(0, 2 * np.pi)
        el0 = rng.uniform(25.0, 45.0) if rows == 1 else rng.uniform(20.0, 30.0)
        el_step = rng.uniform(8.0, 12.0)
        for v in range(V):
            row, k = divmod(v, per_row)
            k = k if row % 2 == 0 else per_row - 1 - k  # snake order keeps neighbours close
            az = az0 + (k - (per_row - 1) / 2) * step + (row % 2) * step / 2
            el = np.deg2rad(min(el0 + row * el_step, 75.0) + rng.normal(0, 1.0))
            r = radius * (1 + rng.normal(0, 0.03))
            c = L["target"] / s + r * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
            tgt = L["target"] / s + rng.normal(0, 0.04, 3)
            Es.append(look_at(c * s, tgt * s, roll=np.deg2rad(rng.normal(0, 2.0))))
    elif scene.kind == "walk":
        K = _intrinsics(rng, size, (60, 75))
        step = min(rng.uniform(0.4, 0.8) * bs, L["path_length"] / s / max(V - 1, 1))
        phase = rng.uniform(0, 2 * np.pi, 3)
        yaw_amp = np.deg2rad(rng.uniform(5, 20))
        pitch = np.deg2rad(rng.uniform(-10, -2))
        height = rng.uniform(1.5, 1.8)
        for v in range(V):
            y = v * step
            x = 0.4 * np.sin(phase[0] + 0.15 * y)
            yaw = yaw_amp * np.sin(phase[1] + 0.2 * y) + np.deg2rad(rng.normal(0, 1.5))
            p = pitch + np.deg2rad(rng.normal(0, 1.0))
            c = np.array([x, y, height + 0.03 * np.sin(phase[2] + 3 * y)])
            fwd = np.array([np.sin(yaw) * np.cos(p), np.cos(yaw) * np.cos(p), np.sin(p)])
            Es.append(look_at(c * s, (c + fwd) * s, roll=np.deg2rad(rng.normal(0, 1.0))))
    elif scene.kind == "wide":  # near one end of the strip, looking down it; sideways and forward steps
        K = _intrinsics(rng, size, (50, 70))
        spacing = rng.uniform(0.12, 0.4) * bs
        heading = rng.uniform(-0.7, 0.7)  # direction of the steps: 0 = sideways, ±0.7 rad towards forward
        height = rng.uniform(1.2, 2.2)
        pitch = np.deg2rad(rng.uniform(-12, -3))
        for v in range(V):
            k = v - (V - 1) / 2
            c = np.array([k * spacing * np.cos(heading), 1.0 + k * spacing * np.sin(heading),
                          height + rng.normal(0, 0.02)])
            yaw = np.deg2rad(rng.normal(0, 2.0))
            p = pitch + np.deg2rad(rng.normal(0, 1.0))
            fwd = np.array([np.sin(yaw) * np.cos(p), np.cos(yaw) * np.cos(p), np.sin(p)])
            Es.append(look_at(c * s, (c + fwd) * s, roll=np.deg2rad(rng.normal(0, 1.0))))
    elif scene.kind == "lowtex":  # an arc of cameras converging on the middle of the scene, two heights
        K = _intrinsics(rng, size, (45, 60))
        wall_y = L["wall_y"] / s
        target = np.array([rng.uniform(-0.5, 0.5), wall_y * rng.uniform(0.55, 0.75), rng.uniform(0.4, 1.0)])
        radius = rng.uniform(4.0, 6.0)
        step = np.deg2rad(rng.uniform(2.5, 5.0)) * bs
        el = np.deg2rad(rng.uniform(8, 20))
        dz = rng.uniform(0.1, 0.3) * bs
        for v in range(V):
            az = -np.pi / 2 + (v - (V - 1) / 2) * step
            c = target + radius * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
            c[2] += dz * (v % 2)
            Es.append(look_at(c * s, (target + rng.normal(0, 0.05, 3)) * s, roll=np.deg2rad(rng.normal(0, 1.5))))
    elif scene.kind == "repeat":  # translated along the wall (along the patterns), small rotations
        K = _intrinsics(rng, size, (45, 60))
        baseline = rng.uniform(0.12, 0.35) * bs
        height = rng.uniform(1.0, 1.8)
        pitch = np.deg2rad(rng.uniform(-14, -4))
        yaw0 = np.deg2rad(rng.uniform(-10, 10))
        for v in range(V):
            c = np.array([(v - (V - 1) / 2) * baseline, rng.normal(0, 0.02), height + rng.normal(0, 0.02)])
            yaw = yaw0 + np.deg2rad(rng.normal(0, 1.5))
            p = pitch + np.deg2rad(rng.normal(0, 1.0))
            fwd = np.array([np.sin(yaw) * np.cos(p), np.cos(yaw) * np.cos(p), np.sin(p)])
            Es.append(look_at(c * s, (c + fwd) * s, roll=np.deg2rad(rng.normal(0, 1.0))))
    else:  # stereo: one orientation, sideways translation
        K = _intrinsics(rng, size, (45, 60))
        baseline = rng.uniform(0.08, 0.2) * bs
        height = rng.uniform(0.8, 1.6)
        pitch = np.deg2rad(rng.uniform(-15, -5))
        yaw = np.deg2rad(rng.uniform(-8, 8))
        c0 = np.array([-(V - 1) / 2 * baseline, 0.0, height])
        fwd = np.array([np.sin(yaw) * np.cos(pitch), np.cos(yaw) * np.cos(pitch), np.sin(pitch)])
        E0 = look_at(c0, c0 + fwd)
        right = E0[0, :3]
        for v in range(V):
            c = c0 + v * baseline * right
            E = E0.copy()
            E[:3, 3] = -E0[:3, :3] @ (c * s)
            Es.append(E)
    return K, np.stack(Es)
