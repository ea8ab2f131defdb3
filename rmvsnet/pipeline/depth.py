"""Per-view depth estimation: load the reference and its best source views, build the depth
hypotheses, run the model (streaming), optionally refine, and write MVSNet-compatible outputs.

Outputs in ``OUT/depths/``: ``{v:08d}_init.pfm`` and ``{v:08d}_prob.pfm`` at 1/4 of the image
resolution (the network's), ``{v:08d}_refined.pfm`` (1/4 × upsample) when refining, colour-mapped
PNGs of each, ``OUT/cams/{v:08d}_cam.txt`` with K at the ``_init`` resolution, and last
``OUT/depths/{v:08d}_record.json``, what produced them (:mod:`rmvsnet.pipeline.provenance`).
Every file is written atomically. A re-run reuses a view only when its record matches the inputs, the
model and the options of the run (resume); otherwise it recomputes it, saying why. An output folder
that would write over or around the scene is refused first (:func:`check_depth_output`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from rmvsnet.data.io import CamFile, read_pfm, write_cam, write_pfm
from rmvsnet.data.scene import LoadedView, Scene
from rmvsnet.errors import InputError
from rmvsnet.geometry import (
    depth_hypotheses,
    intrinsics_scale,
    num_depth_from_resolution,
    quarter_turn,
    quarter_turns_to_match,
)
from rmvsnet.inference.engine import DEFAULT_DIRECTION
from rmvsnet.models.streaming import DEFAULT_SUBPLANE
from rmvsnet.pipeline.provenance import (
    PINNED_WARN_FRACTION,
    model_identity,
    notice,
    notice_plans,
    pinned_fraction,
    plan_view,
    record_path,
    view_identity,
    write_record,
)
from rmvsnet.pipeline.refine import RefinementConfig, RefinementInputs, padded_sources, refine

__all__ = ["DEPTH_WRITES", "DepthOptions", "ViewDepth", "check_depth_output", "check_finite_output", "check_memory",
           "check_views", "choose_num_depth", "estimate_view_depth", "planned_num_depth", "planned_size",
           "recorded_outputs", "run_depth", "view_outputs"]

FEATURE_SCALE = 0.25  # the network predicts at 1/4 resolution
#: what ``run_depth`` writes in its output folder
DEPTH_WRITES = ("depths", "cams")


@dataclass
class DepthOptions:
    """How ``rmvsnet depth`` / ``reconstruct`` estimate each view's depth.

    num_depth: D; None takes DEPTH_NUM from the cam file, else the resolution formula.
    auto_depth: always use the resolution formula (paper supplementary).
    inverse_depth: inverse-depth hypotheses (default at test time) or uniform.
    chunk: depth planes warped per streaming step (memory stays independent of D).
    scale: resize images by this factor before everything (K follows).
    refine / refinement: the variational refinement and its parameters (upsample in it).
    max_memory_gb: memory budget of the network's inference; the image is swept in overlapping tiles
        whose size :func:`rmvsnet.inference.choose_tile` picks to fit (None: one tile, after a check
        that the estimate fits the memory the device has). Streaming regularizers only (gru, spatial, wta).
    tile: tile side in full-resolution pixels (overrides ``max_memory_gb``).
    backend: the engine's backend, ``auto`` | ``torch`` | ``native`` (:func:`rmvsnet.inference.choose_backend`).
    direction: the sweep, ``both`` (default: a recurrent regularizer swept both ways, each plane scored by the
        mean of its two scores; twice the sweep's time, and D score planes per tile kept) | ``forward`` |
        ``backward`` (one sweep: memory independent of D).
    subplane: K: each pixel's depth at the softmax-weighted mean plane index over its winner ± K planes
        (default :data:`~rmvsnet.models.streaming.DEFAULT_SUBPLANE`); 0: the winning plane's depth.
    device: ``auto`` (CUDA when available) | ``cpu`` | ``cuda``; the model is moved there.
    """

    num_views: int = 5
    num_depth: int | None = None
    auto_depth: bool = False
    inverse_depth: bool = True
    chunk: int = 4
    scale: float = 1.0
    refine: bool = False
    refinement: RefinementConfig = field(default_factory=RefinementConfig)
    max_num_depth: int = 4096
    max_memory_gb: float | None = None
    tile: int | None = None
    backend: str = "auto"
    device: str = "auto"
    direction: str = DEFAULT_DIRECTION
    subplane: int = DEFAULT_SUBPLANE


@dataclass
class ViewDepth:
    """Depth results of one reference view (numpy, (h, w))."""

    view: int
    depth: np.ndarray
    prob: np.ndarray
    K: np.ndarray  # intrinsics at the depth resolution
    E: np.ndarray
    depth_min: float
    depth_max: float
    num_depth: int
    refined: np.ndarray | None = None
    pinned: float | None = None  # fraction of pixels won by the first or last plane (provenance.pinned_fraction)


def choose_num_depth(scene: Scene, view: LoadedView, opts: DepthOptions) -> int:
    """D from the flag, the cam file's DEPTH_NUM, or the resolution formula (in that order)."""
    return _num_depth(scene, view.id, view.K, view.E, view.depth_min, view.depth_max, opts)


def _num_depth(scene: Scene, vid: int, K: np.ndarray, E: np.ndarray, dmin: float, dmax: float,
               opts: DepthOptions) -> int:
    """:func:`choose_num_depth` for K (3, 3) at the image resolution the network sees, E (4, 4)."""
    cam = scene.views[vid].cam
    if opts.num_depth is not None and not opts.auto_depth:
        d = int(opts.num_depth)
    elif cam.depth_num is not None and not opts.auto_depth:
        d = int(cam.depth_num)
    else:
        Kf = intrinsics_scale(torch.from_numpy(np.asarray(K, dtype=np.float64)), FEATURE_SCALE)[None]
        d = int(num_depth_from_resolution(Kf, torch.from_numpy(np.asarray(E, dtype=np.float64))[None],
                                          torch.tensor([dmin], dtype=torch.float64),
                                          torch.tensor([dmax], dtype=torch.float64))[0])
    where = None if opts.num_depth is not None and not opts.auto_depth else scene.views[vid].cam_path
    if d < 2:
        raise InputError(f"number of depth planes must be >= 2, got {d}", where)
    if d > opts.max_num_depth:
        raise InputError(f"D={d} depth planes exceed the limit of {opts.max_num_depth} (time grows with D; memory "
                         "does not); pass a smaller --num-depth", where)
    return d


#: the smallest image side the network takes (after --scale)
MIN_IMAGE_SIDE = 16


def planned_size(scene: Scene, vid: int, scale: float) -> tuple[int, int]:
    """(H, W) that view ``vid`` will have once loaded (resized by ``scale``, cropped to multiples of 4), from
    the image's header alone; an InputError naming the image and ``--scale`` when that leaves less than
    16×16 pixels, or when ``scale`` is not a finite positive number."""
    from rmvsnet.data.io import image_size

    path = scene.views[vid].image_path
    if not (math.isfinite(scale) and scale > 0):
        raise InputError(f"--scale must be a finite number > 0, got {scale}")
    W0, H0 = image_size(path, decode=False)
    W, H = (round(W0 * scale), round(H0 * scale)) if scale != 1.0 else (W0, H0)
    H, W = H - H % 4, W - W % 4
    if min(H, W) < MIN_IMAGE_SIDE:
        least = MIN_IMAGE_SIDE / min(W0, H0)
        raise InputError(f"--scale {scale:g} makes this {W0}x{H0} image {max(W, 0)}x{max(H, 0)}; at least "
                         f"{MIN_IMAGE_SIDE}x{MIN_IMAGE_SIDE} is needed (expected --scale >= {least:.3g})", path)
    return H, W


def planned_num_depth(scene: Scene, vid: int, opts: DepthOptions) -> int:
    """The D that :func:`estimate_view_depth` will use for reference ``vid``, from its cam file alone."""
    v = scene.views[vid]
    H, W = planned_size(scene, vid, opts.scale)
    from rmvsnet.data.io import image_size

    W0, H0 = image_size(v.image_path, decode=False)
    K = np.asarray(v.cam.intrinsic, dtype=np.float64) * np.array([[v.intrinsic_scale] * 3] * 2 + [[1, 1, 1]])
    if opts.scale != 1.0:
        K = intrinsics_scale(torch.from_numpy(K), round(W0 * opts.scale) / W0, round(H0 * opts.scale) / H0).numpy()
    try:
        dmin, dmax = v.cam.depth_range(opts.num_depth)
    except InputError as e:
        raise InputError(e.message, v.cam_path) from None
    return _num_depth(scene, vid, K, v.cam.extrinsic, float(dmin), float(dmax), opts)


def view_outputs(out: Path, vid: int, refine: bool) -> list[Path]:
    """The maps and the cam of a view (what :func:`read_view_depth` reads)."""
    d = out / "depths"
    names = [f"{vid:08d}_init.pfm", f"{vid:08d}_prob.pfm"] + ([f"{vid:08d}_refined.pfm"] if refine else [])
    return [d / n for n in names] + [out / "cams" / f"{vid:08d}_cam.txt"]


def recorded_outputs(out: Path, vid: int, refine: bool) -> list[Path]:
    """Every file :func:`write_view_depth` writes for a view: its maps, their PNGs and the cam."""
    d, stem = out / "depths", f"{vid:08d}"
    pngs = [d / f"{stem}_init.png", d / f"{stem}_prob.png"] + ([d / f"{stem}_refined.png"] if refine else [])
    return view_outputs(out, vid, refine) + pngs


def check_depth_output(scene: Scene | str | Path, out: str | Path, writes: tuple[str, ...] = DEPTH_WRITES,
                       own_scene: bool = False) -> None:
    """Refuse an output folder that would write over or around the scene's inputs
    (:func:`rmvsnet.data.outputs.check_output_folder`): the scene folder itself, a parent of it, a folder
    inside its images/, cams/, depths/ ..., or one whose ``writes`` lead onto its files. ``scene`` is a
    :class:`Scene` or, before it is read, its folder. ``own_scene``: the scene was made by this same run
    inside ``out`` (structure from motion into ``OUT/scene``).

    Raises:
        InputError: naming ``out`` and the input it would write over.
    """
    from rmvsnet.data.outputs import check_output_folder, scene_inputs

    roots, inputs = scene_inputs(scene)
    root = scene.root if isinstance(scene, Scene) else Path(scene)
    check_output_folder(out, roots, inputs, writes, own=[root] if own_scene else ())


def check_views(scene: Scene, views: list[LoadedView], ids: list[int]) -> None:
    """The loaded views of one sample (reference first) are finite and at least 16×16. Their sizes may
    differ (portrait and landscape photos): each view keeps its own size and intrinsics."""
    for v in views:
        if not np.isfinite(v.image).all():
            raise InputError("image contains non-finite values", scene.views[v.id].image_path)
        H, W = v.image.shape[:2]
        if H < 16 or W < 16:
            raise InputError(f"image is {W}x{H}; at least 16x16 is needed", scene.views[v.id].image_path)


def turn_to_majority(views: list[LoadedView], scene_E: list[np.ndarray] | None = None, turn: bool = True
                     ) -> tuple[list[torch.Tensor], list[torch.Tensor], list[torch.Tensor], int]:
    """Images (3, H_v, W_v), K and E (float64) of a sample's views, each turned by quarter turns
    (:func:`rmvsnet.geometry.quarter_turn`) so that all share the roll most of the scene's cameras
    ``scene_E`` (world→camera; default: the sample's) have, and the reference's turns. Learned features
    and ZNCC windows are not rotation invariant: an image stored sideways (pixels rotated) among upright
    ones is matched only once turned like them (:func:`rmvsnet.geometry.quarter_turns_to_match`); ties keep
    the reference's orientation. The turns permute pixels exactly; K and E follow. ``turn=False`` turns
    nothing (the views as stored)."""
    E_ref = torch.from_numpy(views[0].E).double()
    turns_to = lambda E: int(quarter_turns_to_match(E_ref, torch.from_numpy(np.asarray(E)).double()))  # noqa: E731
    to_ref = [0] + [turns_to(v.E) if turn else 0 for v in views[1:]]
    votes = (to_ref if scene_E is None else [turns_to(E) for E in scene_E]) if turn else [0]
    counts = [votes.count(k) for k in range(4)]
    major = max(range(4), key=lambda k: (counts[k], k == 0))
    imgs, Ks, Es = [], [], []
    for v, t in zip(views, to_ref, strict=True):
        img = torch.from_numpy(v.image).permute(2, 0, 1)
        K, E = torch.from_numpy(v.K).double(), torch.from_numpy(v.E).double()
        turns = (t - major) % 4
        if turns:
            K, E = quarter_turn(K, E, img.shape[-2], img.shape[-1], turns)
            img = torch.rot90(img, -turns, (-2, -1)).contiguous()
        imgs.append(img)
        Ks.append(K)
        Es.append(E)
    return imgs, Ks, Es, (-major) % 4


def estimate_view_depth(scene: Scene, ref: int, model: torch.nn.Module, opts: DepthOptions) -> ViewDepth:
    """Run the model (and the refinement) for one reference view."""
    src = scene.source_ids(ref, opts.num_views)
    ids = [ref] + src
    for v in ids:  # a --scale that shrinks an image to nothing fails before it is read
        planned_size(scene, v, opts.scale)
    views = [scene.load_view(v, scale=opts.scale, with_depth=False, num_depth=opts.num_depth) for v in ids]
    check_views(scene, views, ids)
    D = choose_num_depth(scene, views[0], opts)
    dmin, dmax = views[0].depth_min, views[0].depth_max
    param = next(iter(model.parameters()), None)
    dtype = param.dtype if param is not None else torch.float32
    device = param.device if param is not None else torch.device("cpu")
    # (1, 3, H_v, W_v) per view: views of different sizes are passed to the engine one by one
    # a non-streaming model stacks the views: one size in, so none is turned (a turn changes a size)
    turn = _is_streaming(model) or len({v.image.shape for v in views}) > 1
    per_view, Ks, Es, ref_turns = turn_to_majority(views, [scene.views[v].cam.extrinsic for v in scene.ids], turn)
    same_size = len({tuple(t.shape) for t in per_view}) == 1
    per_view = [t[None].to(device, dtype) for t in per_view]
    imgs = torch.stack(per_view, 1) if same_size else per_view
    K = torch.stack(Ks)[None].to(device, dtype)
    E = torch.stack(Es)[None].to(device, dtype)
    hyp = depth_hypotheses(dmin, dmax, D, inverse=opts.inverse_depth).to(device, dtype)
    with torch.no_grad():
        res = _infer(model, imgs, K, E, hyp, opts, scene.views[ref].image_path)
    depth = res["depth"][0]
    prob = res["prob"][0]
    H, W = per_view[0].shape[-2:]
    Kd = intrinsics_scale(K[0, 0].double(), depth.shape[1] / W, depth.shape[0] / H)  # the turned reference's
    refined = None
    if opts.refine:
        if opts.inverse_depth:  # plane spacing at each pixel: d² · Δ(1/d)
            interval = depth.double() ** 2 * (1 / dmin - 1 / dmax) / (D - 1)
        else:
            interval = torch.full_like(depth, (dmax - dmin) / (D - 1)).double()
        # the refinement works in float32 (analytic gradient); K and E stay float64 for the projection
        src_images, src_sizes = padded_sources(per_view[1:])
        refined = refine(RefinementInputs(
            ref_image=per_view[0].float(), src_images=src_images.float(), K_ref=K[:, 0].double(),
            E_ref=E[:, 0].double(), K_src=K[:, 1:].double(), E_src=E[:, 1:].double(), depth=depth[None].float(),
            interval=interval[None].float(), valid=(depth > 0)[None], src_sizes=src_sizes), opts.refinement)[0]
    if ref_turns:  # back to the reference's own orientation, and its K at the depth resolution
        h, w = depth.shape
        Kd, _ = quarter_turn(Kd, E[0, 0].double().cpu(), h, w, -ref_turns)
        unturn = lambda t: None if t is None else torch.rot90(t, ref_turns, (-2, -1))  # noqa: E731
        depth, prob, refined = unturn(depth), unturn(prob), unturn(refined)
        if res.get("index") is not None:
            res = {**res, "index": unturn(res["index"])}
    where = scene.views[ref].image_path
    out = {}
    for name, t in (("depth", depth), ("probability", prob), ("refined depth", refined)):
        if t is not None:
            out[name] = t.float().cpu().numpy()
            check_finite_output(f"view {ref}'s {name} map", out[name], where)
    index = res.get("index")
    if index is None:  # a model that returns no plane index: the first hypothesis at or beyond the depth
        index = torch.searchsorted(hyp[0].contiguous(), depth.contiguous()).clamp_max(D - 1)
    pinned = pinned_fraction(index[0] if index.dim() == 3 else index, D, depth > 0)
    return ViewDepth(ref, out["depth"], out["probability"].clip(0, 1), Kd.cpu().numpy(), views[0].E, dmin, dmax, D,
                     out.get("refined depth"), pinned)


def check_finite_output(what: str, values: np.ndarray | torch.Tensor, where=None) -> None:
    """Fail loudly instead of writing an output (a depth, probability or refined map, fused points) that holds
    NaN or inf: such values come from broken weights or cameras, and a map "cleaned" of them looks plausible.

    Raises:
        InputError: one line naming ``what`` (e.g. "view 3's depth map"), how many values are bad, and ``where``.

    Example:
        >>> check_finite_output("view 0's depth map", np.array([1.0, np.nan]))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        rmvsnet.errors.InputError: view 0's depth map has 1 non-finite values (NaN or inf) of 2; nothing was ...
    """
    values = values.detach().cpu().numpy() if isinstance(values, torch.Tensor) else np.asarray(values)
    finite = np.isfinite(values)
    if not finite.all():
        raise InputError(f"{what} has {int((~finite).sum())} non-finite values (NaN or inf) of {finite.size}; "
                         "nothing was written for it; expected finite results (check the weights and the "
                         "cameras)", where)


def available_memory_bytes(device: torch.device | str = "cpu") -> int | None:
    """Memory the device has free (:func:`rmvsnet.inference.device_memory_bytes`), None when unknown."""
    from rmvsnet.inference import device_memory_bytes

    return device_memory_bytes(device)


def check_memory(H: int, W: int, N: int, D: int, opts: DepthOptions, where=None, model: torch.nn.Module | None = None,
                 device: torch.device | str = "cpu") -> None:
    """Refuse, before anything is allocated, a view of H×W with N views and D planes whose inference or
    refinement is estimated (:func:`rmvsnet.inference.estimate_model_memory_bytes`,
    :func:`~rmvsnet.inference.refinement_memory_bytes`; the backend's that will run) not to fit: more than
    90 % of the memory the device has (CUDA's free memory, or the CPU's available memory), or, with
    ``--max-memory``, a budget that even the smallest tile exceeds. The one-line message names the options
    that make it fit (``--max-memory``, ``--scale``, ``--views``, ``--num-depth``, ``--upsample``) with values."""
    from rmvsnet.inference import (
        DEFAULT_OVERLAP,
        choose_backend,
        choose_tile,
        estimate_model_memory_bytes,
        memory_kw,
        refinement_memory_bytes,
        sweepable,
    )

    chunk = max(1, min(opts.chunk, D))
    avail = available_memory_bytes(device)
    limit = None if avail is None else 0.9 * avail
    on = "" if torch.device(device).type == "cpu" else f" on {device}"
    have = "" if avail is None else f" but {avail / 1e9:.1f} GB are available{on}"
    tiled = opts.tile is not None or opts.max_memory_gb is not None
    if model is None:
        from rmvsnet.models import build_model

        model = build_model("gru")
    streaming = sweepable(model)
    tileable = streaming and bool(getattr(model, "tileable", True))
    name = getattr(model, "regularizer_name", type(model).__name__)
    if tiled and not streaming:
        raise InputError(f"tiled inference (--max-memory/--tile) needs a streaming regularizer (gru, spatial, wta), "
                         f"not {name}")
    if tiled and not tileable:
        raise InputError(f"the {name} model cannot be tiled (--max-memory/--tile): its scores depend on whole planes")
    native = streaming and choose_backend(model, device, _dtype(model), opts.backend) == "native"

    def smaller_scale(estimate, need: float, room: float) -> str:
        """The largest --scale (two significant digits) whose ``estimate(H, W)`` fits in ``room``."""
        s = opts.scale * math.sqrt(max(room, 1.0) / need)  # memory grows with the pixels: the first guess
        for _ in range(100):
            s = float(f"{s:.2g}")
            h, w = (int(n / opts.scale * s) // 4 * 4 for n in (H, W))
            if min(h, w) < MIN_IMAGE_SIDE:
                break
            if estimate(h, w) <= room:
                return f"--scale {s:g}"
            s *= 0.9
        return "a smaller --scale"

    tile = opts.tile
    if opts.max_memory_gb is not None and tile is None:
        try:
            tile = choose_tile(H, W, N, D, chunk, opts.max_memory_gb, DEFAULT_OVERLAP,
                               **memory_kw(model, _dtype(model).itemsize, None, native, opts.direction, opts.subplane))
        except InputError as e:
            raise InputError(f"{e.message}; raise --max-memory or reduce --scale / --views", where) from None
    def sweep_need(h: int, w: int) -> int:
        return estimate_model_memory_bytes(model, h, w, N, D, chunk, tile, element_size=_dtype(model).itemsize,
                                           native=native, direction=opts.direction, subplane=opts.subplane)

    def refine_need(h: int, w: int) -> int:
        cfg = opts.refinement
        return N * 3 * h * w * 4 + refinement_memory_bytes(h, w, N, int(cfg.upsample), cfg.photo_scale)

    need = sweep_need(H, W)
    if limit is not None and need > limit:
        if tileable and tile is None:
            raise InputError(
                f"{W}x{H} with {N} views needs about {need / 1e9:.1f} GB in one piece{have}; pass --max-memory "
                f"{max(0.5, int(avail * 0.8 / 1e8) / 10):g} to sweep it in tiles (or reduce --scale / --views)", where)
        if tileable:
            raise InputError(
                f"{W}x{H} with {N} views needs about {need / 1e9:.1f} GB with these tiles{have}; pass a smaller "
                f"--max-memory (e.g. {max(0.1, int(avail * 0.8 / 1e8) / 10):g}) or --tile", where)
        more_planes = estimate_model_memory_bytes(model, H, W, N, 2 * D, chunk, None,
                                                  element_size=_dtype(model).itemsize, direction=opts.direction,
                                                  subplane=opts.subplane)
        grows = ", --num-depth (its memory grows with D)" if more_planes > 1.1 * need else ""
        raise InputError(
            f"{W}x{H} with {N} views and the {name} regularizer needs about {need / 1e9:.1f} GB{have}; it cannot be "
            f"tiled: reduce {smaller_scale(sweep_need, need, limit)}, --views{grows}, or use --regularizer gru with "
            "--max-memory", where)
    if opts.refine:
        ref_cfg = opts.refinement
        room = opts.max_memory_gb * 1e9 if opts.max_memory_gb is not None else limit
        if avail is not None and opts.max_memory_gb is not None:
            room = min(room, limit)
        rneed = refine_need(H, W)
        if room is not None and rneed > room:
            up = int(ref_cfg.upsample)
            fits = [u for u in range(up - 1, 0, -1)
                    if N * 3 * H * W * 4 + refinement_memory_bytes(H, W, N, u, ref_cfg.photo_scale) <= room]
            fix = f"--upsample {fits[0]}" if fits else smaller_scale(refine_need, rneed, room)
            budget = f"than --max-memory {opts.max_memory_gb:g}" if opts.max_memory_gb is not None and \
                room < (limit or float("inf")) else f"than the {room / 0.9e9:.1f} GB available{on}"
            raise InputError(f"the refinement of {W}x{H} at --upsample {up} needs about {rneed / 1e9:.1f} GB, more "
                             f"{budget}; pass {fix} or --no-refine", where)


def _dtype(model: torch.nn.Module) -> torch.dtype:
    param = next(iter(model.parameters()), None)
    return param.dtype if param is not None else torch.float32


def _is_streaming(model: torch.nn.Module) -> bool:
    from rmvsnet.inference import sweepable

    return sweepable(model)


def _infer(model: torch.nn.Module, imgs: torch.Tensor | list[torch.Tensor], K: torch.Tensor, E: torch.Tensor,
           hyp: torch.Tensor, opts: DepthOptions, where) -> dict[str, torch.Tensor]:
    """The network's inference through the engine (:func:`rmvsnet.inference.infer`), tiled when a budget or
    tile is given.

    Shapes: imgs (1, N, 3, H, W) or N views (1, 3, H_v, W_v) of different sizes, K (1, N, 3, 3), E (1, N, 4, 4),
    hyp (1, D); returns depth/prob (1, H/4, W/4) of the reference.
    Without a budget, a run whose estimated peak exceeds the memory available fails up front with a
    message naming ``--max-memory`` (the image would not fit in one piece) instead of being killed.
    """
    from rmvsnet.inference import EngineOptions, infer

    ref = imgs[:, 0] if isinstance(imgs, torch.Tensor) else imgs[0]
    H, W = ref.shape[-2:]
    D = hyp.shape[1]
    if opts.subplane < 0:
        raise InputError(f"subplane (--subplane) must be >= 0, got {opts.subplane}")
    check_memory(H, W, len(K[0]), D, opts, where, model, ref.device)
    engine = EngineOptions(backend=opts.backend, chunk=max(1, min(opts.chunk, D)), tile=opts.tile,
                           max_memory_gb=opts.max_memory_gb, direction=opts.direction, subplane=opts.subplane)
    try:
        return infer(model, imgs, K, E, hyp, engine)
    except InputError as e:  # name the view it was for (and, for a budget too small even for the smallest
        if e.path is None:    # tile, what to change)
            hint = "; raise --max-memory or reduce --scale / --views" if "does not fit in" in e.message else ""
            raise InputError(e.message + hint, where) from None
        raise


def write_view_depth(out: Path, vd: ViewDepth) -> None:
    """Write a view's outputs (PFMs, PNGs, cam at the depth resolution), each atomically; the cam last
    so that its presence marks a complete view."""
    from rmvsnet.pipeline.pictures import colorize_depth, colorize_probability, save_png

    d = out / "depths"
    stem = f"{vd.view:08d}"
    write_pfm(d / f"{stem}_init.pfm", vd.depth)
    write_pfm(d / f"{stem}_prob.pfm", vd.prob)
    save_png(d / f"{stem}_init.png", colorize_depth(vd.depth, vd.depth_min, vd.depth_max))
    save_png(d / f"{stem}_prob.png", colorize_probability(vd.prob))
    if vd.refined is not None:
        write_pfm(d / f"{stem}_refined.pfm", vd.refined)
        save_png(d / f"{stem}_refined.png", colorize_depth(vd.refined, vd.depth_min, vd.depth_max))
    interval = (vd.depth_max - vd.depth_min) / (vd.num_depth - 1)
    write_cam(out / "cams" / f"{stem}_cam.txt",
              CamFile(vd.E, vd.K, vd.depth_min, interval, vd.num_depth, vd.depth_max))


def read_view_depth(out: Path, vid: int) -> ViewDepth:
    """Read back a view written by :func:`write_view_depth`."""
    from rmvsnet.data.io import read_cam

    d = out / "depths"
    cam = read_cam(out / "cams" / f"{vid:08d}_cam.txt")
    ref = d / f"{vid:08d}_refined.pfm"
    return ViewDepth(vid, read_pfm(d / f"{vid:08d}_init.pfm"), read_pfm(d / f"{vid:08d}_prob.pfm"), cam.intrinsic,
                     cam.extrinsic, cam.depth_min, cam.depth_max, cam.depth_num or 2,
                     read_pfm(ref) if ref.exists() else None)


def run_depth(scene: Scene, out: str | Path, refs: list[int] | None, model: torch.nn.Module, opts: DepthOptions,
              progress: bool = True, own_scene: bool = False) -> list[int]:
    """Depth for each reference view (default all), reusing the views in ``out`` whose record matches
    (module docstring); a recomputed view gets one :class:`~rmvsnet.pipeline.provenance.RunNotice` saying
    why, and views whose depth range seems to miss the scene one warning (:func:`warn_missed_ranges`).

    Args:
        own_scene: the scene was made by this run inside ``out`` (:func:`check_depth_output`).

    Returns:
        the view ids processed or found complete.

    Raises:
        InputError: ``out`` would write over the scene, or holds another scene's maps; or a bad input.
    """
    from tqdm import tqdm

    from rmvsnet.data.io import prepare_output_folder

    check_depth_output(scene, out, own_scene=own_scene)  # before anything is written
    out = Path(out)
    refs = scene.ids if not refs else refs
    if opts.num_depth is not None and not opts.auto_depth and not 2 <= opts.num_depth <= opts.max_num_depth:
        raise InputError(f"--num-depth {opts.num_depth} is outside 2..{opts.max_num_depth}")
    for r in refs:  # validate everything before computing anything
        for v in [r, *scene.source_ids(r, opts.num_views)]:
            try:
                scene.views[v].cam.depth_range(opts.num_depth)
            except InputError as e:
                raise InputError(e.message, scene.views[v].cam_path) from None
    from rmvsnet.inference import resolve_device

    device = resolve_device(opts.device)
    model.to(device)
    # a view too large for memory (or shrunk to nothing by --scale) fails now, from the image headers alone,
    # for every regularizer, naming the options that make it fit
    for r in refs:
        H, W = planned_size(scene, r, opts.scale)
        for v in scene.source_ids(r, opts.num_views):
            planned_size(scene, v, opts.scale)
        check_memory(H, W, 1 + len(scene.source_ids(r, opts.num_views)), planned_num_depth(scene, r, opts), opts,
                     scene.views[r].image_path, model, device)
    # provenance: which views can be reused (a folder of another scene is refused before any write)
    model_id, digests = model_identity(model), {}
    identities = {r: view_identity(scene, r, model_id, opts, digests) for r in refs}
    plans = {r: plan_view(out, r, identities[r], recorded_outputs(out, r, opts.refine)) for r in refs}
    for sub in DEPTH_WRITES:  # an unwritable output fails now, not after the first view
        prepare_output_folder(out / sub)
    notice_plans([plans[r] for r in refs])
    done, pinned = [], {}
    for r in tqdm(refs, desc="depth", unit="view", disable=not progress):
        if plans[r].reuse:
            pinned[r] = plans[r].pinned
            done.append(r)
            continue
        record_path(out, r).unlink(missing_ok=True)  # the old record goes first: a killed rewrite is never reused
        vd = estimate_view_depth(scene, r, model, opts)
        write_view_depth(out, vd)
        write_record(out, r, identities[r], recorded_outputs(out, r, opts.refine),
                     {"depth_min": vd.depth_min, "depth_max": vd.depth_max, "num_depth": vd.num_depth,
                      "pinned_fraction": vd.pinned})
        pinned[r] = vd.pinned
        done.append(r)
    warn_missed_ranges(scene, pinned, opts)
    return done


def warn_missed_ranges(scene: Scene, pinned: dict[int, float | None], opts: DepthOptions) -> list[int]:
    """One warning naming the views whose depth range seems to miss the scene, and their ranges.

    The heuristic is cheap and needs no ground truth: when the surface lies all in front of or all behind
    the hypotheses, the first or the last plane wins almost everywhere; with the surface inside the range
    they win at about 2/D of the pixels (plus background). A view is named when more than
    :data:`~rmvsnet.pipeline.provenance.PINNED_WARN_FRACTION` of its pixels are won by an end plane.

    Returns:
        the views named.
    """
    bad = [v for v, f in pinned.items() if f is not None and f > PINNED_WARN_FRACTION]
    if bad:
        def rng(v: int) -> str:
            lo, hi = scene.views[v].cam.depth_range(opts.num_depth)
            return f"view {v} [{lo:g}, {hi:g}]"

        more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
        notice(f"the depth range seems to miss the scene in {len(bad)} of {len(pinned)} views: "
               f"{', '.join(rng(v) for v in bad[:5])}{more} (the first or last depth plane wins at most pixels); "
               "check DEPTH_MIN and the depth range in their cam files")
    return bad
