"""Per-view depth estimation: load the reference and its best source views, build the depth
hypotheses, run the model (streaming), optionally refine, and write MVSNet-compatible outputs.

Outputs in ``OUT/depths/``: ``{v:08d}_init.pfm`` and ``{v:08d}_prob.pfm`` at 1/4 of the image
resolution (the network's), ``{v:08d}_refined.pfm`` (1/4 × upsample) when refining, colour-mapped
PNGs of each, and ``OUT/cams/{v:08d}_cam.txt`` with K at the ``_init`` resolution.
Every file is written atomically; a view whose outputs all exist is skipped (resume).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from rmvsnet.data.io import CamFile, read_pfm, write_cam, write_pfm
from rmvsnet.data.scene import LoadedView, Scene
from rmvsnet.errors import InputError
from rmvsnet.geometry import depth_hypotheses, intrinsics_scale, num_depth_from_resolution
from rmvsnet.pipeline.refine import RefinementConfig, RefinementInputs, refine

__all__ = ["DepthOptions", "ViewDepth", "check_memory", "check_views", "choose_num_depth", "estimate_view_depth",
           "run_depth", "view_outputs"]

FEATURE_SCALE = 0.25  # the network predicts at 1/4 resolution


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


def choose_num_depth(scene: Scene, view: LoadedView, opts: DepthOptions) -> int:
    """D from the flag, the cam file's DEPTH_NUM, or the resolution formula (in that order)."""
    cam = scene.views[view.id].cam
    if opts.num_depth is not None and not opts.auto_depth:
        d = int(opts.num_depth)
    elif cam.depth_num is not None and not opts.auto_depth:
        d = int(cam.depth_num)
    else:
        K = torch.from_numpy(intrinsics_scale(torch.from_numpy(view.K), FEATURE_SCALE).numpy())[None]
        d = int(num_depth_from_resolution(K, torch.from_numpy(view.E)[None],
                                          torch.tensor([view.depth_min], dtype=torch.float64),
                                          torch.tensor([view.depth_max], dtype=torch.float64))[0])
    where = None if opts.num_depth is not None and not opts.auto_depth else scene.views[view.id].cam_path
    if d < 2:
        raise InputError(f"number of depth planes must be >= 2, got {d}", where)
    if d > opts.max_num_depth:
        raise InputError(f"D={d} depth planes exceed the limit of {opts.max_num_depth} (time grows with D; memory "
                         "does not); pass a smaller --num-depth", where)
    return d


def view_outputs(out: Path, vid: int, refine: bool) -> list[Path]:
    d = out / "depths"
    names = [f"{vid:08d}_init.pfm", f"{vid:08d}_prob.pfm"] + ([f"{vid:08d}_refined.pfm"] if refine else [])
    return [d / n for n in names] + [out / "cams" / f"{vid:08d}_cam.txt"]


def check_views(scene: Scene, views: list[LoadedView], ids: list[int]) -> None:
    """The loaded views of one sample (reference first) share one size, are finite and at least 16×16."""
    H, W = views[0].image.shape[:2]
    for v in views[1:]:
        if v.image.shape[:2] != (H, W):
            raise InputError(
                f"image is {v.image.shape[1]}x{v.image.shape[0]} but reference view {ids[0]} is {W}x{H}; "
                "all views of a sample must share one size", scene.views[v.id].image_path)
    for v in views:
        if not np.isfinite(v.image).all():
            raise InputError("image contains non-finite values", scene.views[v.id].image_path)
    if H < 16 or W < 16:
        raise InputError(f"image is {W}x{H}; at least 16x16 is needed", scene.views[ids[0]].image_path)


def estimate_view_depth(scene: Scene, ref: int, model: torch.nn.Module, opts: DepthOptions) -> ViewDepth:
    """Run the model (and the refinement) for one reference view."""
    src = scene.source_ids(ref, opts.num_views)
    ids = [ref] + src
    views = [scene.load_view(v, scale=opts.scale, with_depth=False, num_depth=opts.num_depth) for v in ids]
    check_views(scene, views, ids)
    D = choose_num_depth(scene, views[0], opts)
    dmin, dmax = views[0].depth_min, views[0].depth_max
    param = next(iter(model.parameters()), None)
    dtype = param.dtype if param is not None else torch.float32
    device = param.device if param is not None else torch.device("cpu")
    imgs = torch.from_numpy(np.stack([v.image for v in views])).permute(0, 3, 1, 2)[None].to(device, dtype)
    K = torch.from_numpy(np.stack([v.K for v in views]))[None].to(device, dtype)
    E = torch.from_numpy(np.stack([v.E for v in views]))[None].to(device, dtype)
    hyp = depth_hypotheses(dmin, dmax, D, inverse=opts.inverse_depth).to(device, dtype)
    with torch.no_grad():
        res = _infer(model, imgs, K, E, hyp, opts, scene.views[ref].image_path)
    depth = res["depth"][0]
    prob = res["prob"][0]
    Kd = intrinsics_scale(K[0, 0].double(), depth.shape[1] / imgs.shape[-1], depth.shape[0] / imgs.shape[-2])
    refined = None
    if opts.refine:
        if opts.inverse_depth:  # plane spacing at each pixel: d² · Δ(1/d)
            interval = depth.double() ** 2 * (1 / dmin - 1 / dmax) / (D - 1)
        else:
            interval = torch.full_like(depth, (dmax - dmin) / (D - 1)).double()
        # the refinement works in float32 (analytic gradient); K and E stay float64 for the projection
        refined = refine(RefinementInputs(
            ref_image=imgs[:, 0].float(), src_images=imgs[:, 1:].float(), K_ref=K[:, 0].double(),
            E_ref=E[:, 0].double(), K_src=K[:, 1:].double(), E_src=E[:, 1:].double(), depth=depth[None].float(),
            interval=interval[None].float(), valid=(depth > 0)[None]), opts.refinement)[0]
    clean = lambda t: torch.nan_to_num(t.float(), nan=0.0, posinf=0.0, neginf=0.0).cpu().numpy()  # noqa: E731
    return ViewDepth(ref, clean(depth), clean(prob).clip(0, 1), Kd.numpy(), views[0].E, dmin, dmax, D,
                     None if refined is None else clean(refined))


def available_memory_bytes(device: torch.device | str = "cpu") -> int | None:
    """Memory the device has free (:func:`rmvsnet.inference.device_memory_bytes`), None when unknown."""
    from rmvsnet.inference import device_memory_bytes

    return device_memory_bytes(device)


def check_memory(H: int, W: int, N: int, D: int, opts: DepthOptions, where=None, model: torch.nn.Module | None = None,
                 device: torch.device | str = "cpu") -> None:
    """Without a budget or tile, fail when one piece of H×W×N (streaming, D planes) is estimated to need
    more than 90 % of the memory the device has (CUDA's free memory, or the CPU's available memory), naming
    ``--max-memory`` (with a budget, tiling fits it). The estimate is the backend's that will run."""
    from rmvsnet.inference import choose_backend, estimate_memory_bytes

    if opts.tile is not None or opts.max_memory_gb is not None:
        return
    native = model is not None and choose_backend(model, device, _dtype(model), opts.backend) == "native"
    need = estimate_memory_bytes(H, W, N, D, opts.chunk, native=native)
    avail = available_memory_bytes(device)
    if avail is not None and need > 0.9 * avail:
        on = "" if torch.device(device).type == "cpu" else f" on {device}"
        raise InputError(
            f"{W}x{H} with {N} views needs about {need / 1e9:.1f} GB in one piece but {avail / 1e9:.1f} GB "
            f"are available{on}; pass --max-memory {max(0.5, int(avail * 0.8 / 1e8) / 10):g} to sweep it in tiles "
            "(or reduce --scale / --views)", where)


def _dtype(model: torch.nn.Module) -> torch.dtype:
    param = next(iter(model.parameters()), None)
    return param.dtype if param is not None else torch.float32


def _is_streaming(model: torch.nn.Module) -> bool:
    from rmvsnet.inference import sweepable

    return sweepable(model)


def _infer(model: torch.nn.Module, imgs: torch.Tensor, K: torch.Tensor, E: torch.Tensor, hyp: torch.Tensor,
           opts: DepthOptions, where) -> dict[str, torch.Tensor]:
    """The network's inference through the engine (:func:`rmvsnet.inference.infer`), tiled when a budget or
    tile is given.

    Shapes: imgs (1, N, 3, H, W), K (1, N, 3, 3), E (1, N, 4, 4), hyp (1, D); returns depth/prob (1, H/4, W/4).
    Without a budget, a run whose estimated peak exceeds the memory available fails up front with a
    message naming ``--max-memory`` (the image would not fit in one piece) instead of being killed.
    """
    from rmvsnet.inference import EngineOptions, infer

    if _is_streaming(model):
        _, N, _, H, W = imgs.shape
        check_memory(H, W, N, hyp.shape[1], opts, where, model, imgs.device)
    engine = EngineOptions(backend=opts.backend, chunk=opts.chunk, tile=opts.tile, max_memory_gb=opts.max_memory_gb)
    try:
        return infer(model, imgs, K, E, hyp, engine)
    except InputError as e:  # a budget too small even for the smallest tile: name the view it was for
        if e.path is None:
            raise InputError(f"{e.message}; raise --max-memory or reduce --scale / --views", where) from None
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
              progress: bool = True) -> list[int]:
    """Depth for each reference view (default all), skipping views already complete in ``out``.

    Returns:
        the view ids processed or found complete.
    """
    from tqdm import tqdm

    from rmvsnet.data.io import prepare_output_folder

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
    if _is_streaming(model):  # a view too large for memory fails now, naming --max-memory
        from rmvsnet.data.io import image_size

        for r in refs:
            W0, H0 = image_size(scene.views[r].image_path, decode=False)
            if opts.scale != 1.0:
                W0, H0 = round(W0 * opts.scale), round(H0 * opts.scale)
            # D only adds its homographies (72 bytes a plane) to the streaming peak: 256 stands in for the
            # cam file's or the resolution formula's D, known only once the view is loaded
            check_memory(H0 - H0 % 4, W0 - W0 % 4, 1 + len(scene.source_ids(r, opts.num_views)),
                         opts.num_depth or 256, opts, scene.views[r].image_path, model, device)
    for sub in ("depths", "cams"):  # an unwritable output fails now, not after the first view
        prepare_output_folder(out / sub)
    done = []
    for r in tqdm(refs, desc="depth", unit="view", disable=not progress):
        if all(p.exists() for p in view_outputs(out, r, opts.refine)):
            done.append(r)
            continue
        write_view_depth(out, estimate_view_depth(scene, r, model, opts))
        done.append(r)
    return done
