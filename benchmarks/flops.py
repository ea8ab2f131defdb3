"""FLOPs of R-MVSNet's streaming inference, this machine's conv throughput, and achieved / floor.

1. FLOPs, analytically from the layer shapes (2 FLOPs per multiply-accumulate, the convention of
   ``torch.utils.flop_counter``): the feature net once per view, and per depth plane the variance
   cost (bilinear warps of N − 1 sources, sums) and the ConvGRU regularizer's convolutions; the
   conv counts are cross-checked against :class:`torch.utils.flop_counter.FlopCounterMode` on the
   real modules (which counts convolutions only).
2. Sustained conv throughput: a loop of 3×3 convolutions at several channel widths, 1 and 2
   threads; the best 1-thread rate is the "floor" rate, and the per-layer rates of the GRU's own
   conv shapes show how far each layer is from it.
3. The streaming step at ``--size`` (default 1600×1200), ``--planes`` planes after a warm-up,
   extrapolated linearly to D: ``RMVSNet.infer``'s per-plane path (variance_cost with the sources
   replicated per plane), the same with the proposed ``variance_cost`` (:func:`variance_cost_proposed`),
   the tiled sweep's fused cost (:mod:`rmvsnet.inference`: each source sampled once for all planes
   of a chunk, mask through the grid, sums in place) with the model's GRU step, with
   :meth:`rmvsnet.models.gru.GRURegularizer.step_chunk` (reduce conv batched over the chunk, negation folded
   into its weights, channels_last; the torch path's default), with its cells compiled by ``torch.compile``,
   on channels-last features, and on the native CPU kernels (:mod:`rmvsnet.inference.native_step`: the
   fused C warp + variance and :class:`NativeGRUStep`; the default wherever they build: with oneDNN's
   direct convs throughout, with the narrow cells on planar kernels, and the default, which also runs the
   16-multiple convs by Winograd F(4×4, 3×3) with the GRU's element-wise work in their output transforms),
   each step alone and end to end through :func:`rmvsnet.inference.infer` (features, sweep,
   winner-take-all). Time per view = features + D × per-plane time; floor = conv FLOPs (direct
   convolution's count, whatever algorithm runs) / the best sustained conv rate (planar or channels-last,
   whichever is faster): Winograd multiplies 4× less than that count, so it can beat the floor. Times are
   process CPU seconds (fair on a shared machine; wall in brackets); throughput and the model are
   measured in the same run and the load average is printed before and after.
4. ``--repeats R`` (default 5): the headline ratio, measured interleaved on a machine whose speed drifts
   (a shared VM: the sustained rate moved by ±20 % between runs here): R times, the best sustained conv
   rate (channels-last 64 and 128 channels, 1 CPU s each) and then the default path end to end
   (:func:`rmvsnet.inference.infer` over ``--planes`` planes); each repeat's achieved / floor
   uses its own rate; the median and the range are reported.
5. ``--profile``: where the time of one chunk goes (torch.profiler, top operators) for the torch paths,
   and per kind of call (process CPU time around each) for the native sweep.

Usage::

    python benchmarks/flops.py --threads 1                       # 1600x1200, D=256, N=5
    python benchmarks/flops.py --size 640x512 --planes 8 --profile
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from kornia.geometry.conversions import normalize_pixel_coordinates
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from memory import synthetic_rig  # noqa: E402

from rmvsnet.geometry import (  # noqa: E402
    depth_hypotheses,
    homography_source_coords,
    intrinsics_scale,
    plane_sweep_homographies,
)
from rmvsnet.inference import CropViews, NativeBackend, infer, sweep_features, tiled_features  # noqa: E402
from rmvsnet.inference.backends import compiled_advance, torch_crop_cost  # noqa: E402
from rmvsnet.inference.native_step import NativeGRUStep, native_cost, native_usable  # noqa: E402
from rmvsnet.inference.tiles import BEHIND_CAMERA_EPS  # noqa: E402
from rmvsnet.models import RMVSNet  # noqa: E402
from rmvsnet.models.cost import variance_cost  # noqa: E402


def _tile_cost(ref, sources, K_ref, E_ref, K_srcs, E_srcs, depths):
    """The torch backend's cost of one crop (:func:`rmvsnet.inference.backends.torch_crop_cost`)."""
    return torch_crop_cost(CropViews(ref, tuple(sources), K_ref, E_ref, tuple(K_srcs), tuple(E_srcs)), depths)


def gru_step_chunk(reg, cost, state, advance=None):
    """The torch backend's ConvGRU step on a chunk: the model's ``step_chunk``, or with ``advance`` (the
    compiled cells, :func:`rmvsnet.inference.backends.compiled_advance`) its reduce conv + that step."""
    if advance is None:
        return reg.step_chunk(cost, state)
    x_all = reg.reduce_planes(cost)
    state = [s.contiguous(memory_format=torch.channels_last) for s in state]
    scores = []
    for j in range(x_all.shape[1]):
        score, state = advance(x_all[:, j], state)
        scores.append(score)
    return torch.stack(scores, 1), state


def tiled_infer(model, images, K, E, depths, native=None, **kw):
    """The engine (:func:`rmvsnet.inference.infer`) on the native (True) or torch (False) backend, or
    the backend ``auto`` picks (None)."""
    return infer(model, images, K, E, depths, backend="auto" if native is None else "native" if native else "torch",
                 **kw)

#: FLOPs of one bilinear sample per channel (4 products and 3 sums of the taps) and of the variance
#: accumulation per warped value (mask product, sum, square, sum).
BILINEAR_FLOPS = 7
VARIANCE_FLOPS_PER_SOURCE = 4
#: per output value of the ConvGRU cell besides its convolutions: sigmoid (counted 1), r·h, tanh (1),
#: u·h, 1 − u, (1 − u)·c, sum
GRU_ELEMENTWISE_FLOPS = 7


def conv_flops(conv: nn.Conv2d, out_h: int, out_w: int) -> int:
    """2 · C_in/groups · C_out · k_h · k_w per output pixel (bias not counted, as FlopCounterMode)."""
    kh, kw = conv.kernel_size
    return 2 * conv.in_channels // conv.groups * conv.out_channels * kh * kw * out_h * out_w


def feature_flops(model: RMVSNet, H: int, W: int) -> int:
    """Convolution FLOPs of the feature net on one H×W image."""
    total, h, w = 0, H, W
    for m in model.feature_net.modules():
        if isinstance(m, nn.Conv2d):
            h, w = h // m.stride[0], w // m.stride[1]
            total += conv_flops(m, h, w)
    return total


def regularizer_flops(model: RMVSNet, h: int, w: int) -> tuple[int, int]:
    """(conv FLOPs, elementwise FLOPs) of one plane of the regularizer at h×w feature pixels."""
    reg = model.regularizer
    convs = sum(conv_flops(m, h, w) for m in reg.modules() if isinstance(m, nn.Conv2d))
    hidden = sum(getattr(c, "hidden_channels", 0) for c in getattr(reg, "cells", []))
    return convs, GRU_ELEMENTWISE_FLOPS * hidden * h * w


def winograd_multiply_flops(model: RMVSNet, h: int, w: int) -> int:
    """The regularizer's conv FLOPs as the native path executes them: 2 per multiply-accumulate of the
    Winograd F(4×4, 3×3) products (36 per 4×4 tile and channel pair, instead of 144) for the 3×3 convs
    whose widths are multiples of 16 (:mod:`rmvsnet.native`), direct for the rest; the transforms'
    additions are not counted."""
    from rmvsnet import native

    total = 0
    for m in model.regularizer.modules():
        if not isinstance(m, nn.Conv2d):
            continue
        if (tuple(m.kernel_size) == (3, 3) and tuple(m.padding) == (1, 1) and m.groups == 1
                and m.in_channels % native.WINOGRAD_CHANNELS == 0 and m.out_channels % native.WINOGRAD_CHANNELS == 0):
            total += 2 * m.in_channels * m.out_channels * 36 * ((h + 3) // 4) * ((w + 3) // 4)
        else:
            total += conv_flops(m, h, w)
    return total


def cost_flops(model: RMVSNet, h: int, w: int, N: int) -> int:
    """Warp + variance FLOPs of one plane (memory-bound work, counted for completeness)."""
    C = model.feature_net.out_channels
    return (N - 1) * C * h * w * (BILINEAR_FLOPS + VARIANCE_FLOPS_PER_SOURCE) + 3 * C * h * w


def counted_conv_flops(model: RMVSNet, H: int, W: int) -> tuple[int, int]:
    """FlopCounterMode's counts of the feature net (one image) and one regularizer step (H/4×W/4)."""
    from torch.utils.flop_counter import FlopCounterMode

    with torch.no_grad():
        with FlopCounterMode(display=False) as fc:
            model.feature_net(torch.rand(1, 3, H, W))
        feats = fc.get_total_flops()
        cost = torch.rand(1, model.feature_net.out_channels, H // 4, W // 4)
        state = model.regularizer.initial_state(cost)
        with FlopCounterMode(display=False) as fc:
            model.regularizer.step(cost, state)
        return feats, fc.get_total_flops()


class Clock:
    """Wall and process-CPU seconds since construction (CPU time is the fair measure on a shared machine:
    it counts only the time this process actually ran; with several threads it sums them)."""

    def __init__(self) -> None:
        self.wall, self.cpu = time.perf_counter(), time.process_time()

    def read(self) -> tuple[float, float]:
        return time.perf_counter() - self.wall, time.process_time() - self.cpu


def conv_throughput(threads: int, cpu_seconds: float = 1.0) -> dict[str, tuple[float, float]]:
    """(GFLOP per wall second, GFLOP per CPU second) of a loop of 3×3 convolutions (batch 1, 256×256)
    at several widths, planar and channels-last ("CL"), with ``threads`` threads, each run for about
    ``cpu_seconds`` of CPU time."""
    torch.set_num_threads(threads)
    rates = {}
    with torch.no_grad():
        for (c_in, c_out), cl in [(shape, cl) for cl in (False, True) for shape in ((32, 32), (64, 64), (128, 128))]:
            conv = nn.Conv2d(c_in, c_out, 3, padding=1)
            x = torch.randn(1, c_in, 256, 256)
            if cl:
                conv = conv.to(memory_format=torch.channels_last)
                x = x.contiguous(memory_format=torch.channels_last)
            conv(x)
            n, clock = 0, Clock()
            while clock.read()[1] < cpu_seconds:
                conv(x)
                n += 1
            wall, cpu = clock.read()
            fl = n * conv_flops(conv, 256, 256) / 1e9
            rates[f"{c_in}->{c_out}{' CL' if cl else ''}"] = (fl / wall, fl / cpu)
    return rates


def layer_rates(model: RMVSNet, h: int, w: int, repeats: int = 2) -> list[tuple[str, float, float]]:
    """(layer, GFLOP, GFLOP per CPU second) of each regularizer convolution at its own input shape."""
    rows = []
    with torch.no_grad():
        for name, m in model.regularizer.named_modules():
            if isinstance(m, nn.Conv2d):
                x = torch.randn(1, m.in_channels, h, w)
                m(x)
                clock = Clock()
                for _ in range(repeats):
                    m(x)
                cpu = clock.read()[1] / repeats
                fl = conv_flops(m, h, w)
                rows.append((name, fl / 1e9, fl / cpu / 1e9))
    return rows


def time_planes(step, planes: int, chunk: int) -> tuple[float, float]:
    """(wall, CPU) seconds per plane of ``step(first_plane, count)`` over ``planes`` planes after one warm-up."""
    step(0, chunk)
    clock = Clock()
    for s in range(0, planes, chunk):
        step(s, min(chunk, planes - s))
    wall, cpu = clock.read()
    return wall / planes, cpu / planes


def variance_cost_proposed(features: torch.Tensor, K_feat: torch.Tensor, E: torch.Tensor, depths: torch.Tensor):
    """Prototype of the proposed rmvsnet/models/cost.py ``variance_cost`` (same values and gradients):
    each source sampled once for all planes (planes stacked along the grid's height, no D-fold copy of
    the source), invalid samples zeroed through the grid, sums accumulated in place when no gradient
    is recorded (a fresh volume-sized tensor per view costs its allocation and page faults)."""
    B, N, C, h, w = features.shape
    D = depths.shape[1]
    ref = features[:, 0, :, None]  # (B, C, 1, h, w)
    total = ref.expand(B, C, D, h, w).contiguous()
    total_sq = (ref * ref).expand(B, C, D, h, w).contiguous()
    for v in range(1, N):
        H = plane_sweep_homographies(K_feat[:, 0], E[:, 0], K_feat[:, v], E[:, v], depths)
        coords, z = homography_source_coords(H, h, w)  # (B, D, h, w, 2), (B, D, h, w)
        u, y = coords[..., 0], coords[..., 1]
        valid = (z > 1e-6) & (u >= 0) & (u <= w - 1) & (y >= 0) & (y <= h - 1)
        grid = normalize_pixel_coordinates(coords, h, w).masked_fill(~valid[..., None], -4.0)
        warped = F.grid_sample(features[:, v], grid.reshape(B, D * h, w, 2).to(features.dtype), mode="bilinear",
                               padding_mode="zeros", align_corners=True).view(B, C, D, h, w)
        if torch.is_grad_enabled():
            total = total + warped
            total_sq = total_sq + warped * warped
        else:
            total.add_(warped)
            total_sq.addcmul_(warped, warped)
    mean = total / N
    return total_sq / N - mean * mean


def native_breakdown(model: RMVSNet, feats: torch.Tensor, K_feat: torch.Tensor, E: torch.Tensor,
                     depths: torch.Tensor, planes: int, chunk: int) -> None:
    """Process CPU time per plane of each kind of call in the native sweep (the convolutions, each native
    kernel, the winner-take-all update), by wrapping them for one sweep of ``planes`` planes."""
    import collections

    from rmvsnet import native
    from rmvsnet.inference import engine, native_step

    spent: dict[str, float] = collections.defaultdict(float)
    patched = [(native_step.F, "conv2d"), (native_step, "plane_sweep_homographies"),
               (engine.StreamingWinnerTakeAll, "update")]
    patched += [(native, n) for n in ("variance_cost_nhwc", "gru_gates_", "gru_blend_", "copy_channels_",
                                      "winograd_conv3_", "winograd_gru_gates_", "winograd_gru_blend_", "to_planar_",
                                      "planar_cell_", "planar_score")]
    saved = [(obj, name, getattr(obj, name)) for obj, name in patched]

    def timed(name, fn):
        def wrapper(*a, **kw):
            t = time.process_time()
            out = fn(*a, **kw)
            spent[name] += time.process_time() - t
            return out
        return wrapper

    with torch.no_grad():
        sweep_features(model, feats, K_feat, E, depths, NativeBackend(), chunk=chunk, max_planes=chunk)
        try:
            for obj, name, fn in saved:
                setattr(obj, name, timed(name, fn))
            clock = Clock()
            sweep_features(model, feats, K_feat, E, depths, NativeBackend(), chunk=chunk, max_planes=planes)
            total = clock.read()[1]
        finally:
            for obj, name, fn in saved:
                setattr(obj, name, fn)
    print(f"\n# Where the native sweep's time goes ({planes} planes, process CPU ms per plane)")
    print("| call | ms / plane |")
    print("|---|---:|")
    for name, sec in sorted(spent.items(), key=lambda kv: -kv[1]):
        print(f"| {name} | {sec / planes * 1e3:.2f} |")
    print(f"| other (Python, small torch ops) | {(total - sum(spent.values())) / planes * 1e3:.2f} |")
    print(f"| **total** | {total / planes * 1e3:.2f} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="1600x1200", help="WxH")
    ap.add_argument("--depth", type=int, default=256)
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--planes", type=int, default=8, help="planes timed per variant (then extrapolated to D)")
    ap.add_argument("--chunk", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=5, help="interleaved rate / pipeline measurements (0: none)")
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--skip-infer", action="store_true", help="skip RMVSNet.infer's per-plane path")
    args = ap.parse_args(argv)
    W, H = (int(x) for x in args.size.lower().split("x"))
    h, w, N, D = H // 4, W // 4, args.views, args.depth
    load0 = os.getloadavg()
    torch.manual_seed(0)
    model = RMVSNet().eval()

    # ---------------------------------------------------------------- 1. FLOPs
    f_feat = feature_flops(model, H, W)
    f_reg, f_elem = regularizer_flops(model, h, w)
    f_cost = cost_flops(model, h, w, N)
    c_feat, c_reg = counted_conv_flops(model, 64, 80)
    a_feat, (a_reg, _) = feature_flops(model, 64, 80), regularizer_flops(model, 16, 20)
    print(f"# FLOPs at {W}x{H}, N={N}, D={D} (GFLOP; 2 per MAC)")
    print("| part | GFLOP | per | cross-check (FlopCounterMode at 80x64) |")
    print("|---|---:|---|---|")
    print(f"| feature net convs | {f_feat / 1e9:.2f} | view | {c_feat} counted vs {a_feat} analytic |")
    print(f"| regularizer convs | {f_reg / 1e9:.2f} | plane | {c_reg} counted vs {a_reg} analytic |")
    print(f"| regularizer convs as the native path multiplies (Winograd F(4x4,3x3) where it applies) | "
          f"{winograd_multiply_flops(model, h, w) / 1e9:.2f} | plane | - |")
    print(f"| GRU elementwise | {f_elem / 1e9:.3f} | plane | - |")
    print(f"| warp + variance | {f_cost / 1e9:.3f} | plane | - |")
    total = N * f_feat + D * (f_reg + f_elem + f_cost)
    conv_total = N * f_feat + D * f_reg
    print(f"| **per view** | {total / 1e9:.0f} (convs {conv_total / 1e9:.0f}) | view | - |")
    print()

    # ---------------------------------------------------------------- 2. throughput
    rates = {t: conv_throughput(t) for t in (1, 2)}
    torch.set_num_threads(args.threads)
    floor_rate = max(cpu for _, cpu in rates[args.threads].values())
    print("# Sustained 3x3 conv throughput (batch 1, 256x256): GFLOP per CPU second (per wall second)")
    print("| threads | " + " | ".join(rates[1]) + " |")
    print("|---|" + "---:|" * len(rates[1]))
    for t, r in rates.items():
        print(f"| {t} | " + " | ".join(f"{cpu:.1f} ({wall:.1f})" for wall, cpu in r.values()) + " |")
    print()
    print(f"# Regularizer convs at their own shapes ({w}x{h}, {args.threads} thread(s))")
    print("| layer | GFLOP | GFLOP / CPU s | of floor rate |")
    print("|---|---:|---:|---:|")
    for name, g, r in layer_rates(model, h, w):
        print(f"| {name} | {g:.2f} | {r:.1f} | {r / floor_rate:.0%} |")
    print()

    # ---------------------------------------------------------------- 3. the streaming step
    images, K, E = synthetic_rig(N, W, H)
    depths = depth_hypotheses(425.0, 935.0, D).float()
    use_native = native_usable(images)
    with torch.no_grad():
        tiled_features(model, images[:, :1], feature_tile=None)  # warm-up
        clock = Clock()
        feats = tiled_features(model, images, feature_tile=None)[0]  # planar (N, C, h, w)
        t_feat = clock.read()[1]
        clock = Clock()
        feats_cl = tiled_features(model, images, feature_tile=None, channels_last=True)[0]  # channels-last strides
        t_feat_cl = clock.read()[1]
    K_feat = intrinsics_scale(K[0], 0.25)
    reg = model.regularizer

    def fused_cost(f: torch.Tensor):
        def cost(s: int, c: int) -> torch.Tensor:
            return _tile_cost(f[0], [f[v] for v in range(1, N)], K_feat[0], E[0, 0], [K_feat[v] for v in range(1, N)],
                              [E[0, v] for v in range(1, N)], depths[0, s : s + c])

        return cost

    def infer_cost(s: int, c: int) -> torch.Tensor:
        return variance_cost(feats[None], K_feat[None], E, depths[:, s : s + c])

    def proposed_cost(s: int, c: int) -> torch.Tensor:
        return variance_cost_proposed(feats[None], K_feat[None], E, depths[:, s : s + c])

    def make_step(cost_fn, step_fn):
        box = {"state": None}

        def step(s: int, c: int) -> None:
            cost = cost_fn(s, c)
            state = box["state"] or reg.initial_state(cost[:, :, 0])
            _, box["state"] = step_fn(cost, state)

        return step

    def model_step(cost, state):
        return reg.step_chunk(cost, state)

    def fast_step(cost, state):
        return gru_step_chunk(reg, cost, state)

    def compiled_step(cost, state):
        return gru_step_chunk(reg, cost, state, compiled_advance(reg))

    def native_cost_fn(s: int, c: int, box: dict = {}) -> torch.Tensor:  # noqa: B006 - the reused buffer
        buf = box.setdefault("buf", torch.empty(args.chunk, h, w, feats_cl.shape[1]))
        return native_cost(feats_cl[0], [feats_cl[v] for v in range(1, N)], K_feat[0], E[0, 0],
                           [K_feat[v] for v in range(1, N)], [E[0, v] for v in range(1, N)], depths[0, s : s + c],
                           buf, BEHIND_CAMERA_EPS)

    def native_step(**kw) -> callable:
        gru = NativeGRUStep(reg, h, w, torch.float32, args.chunk, **kw)

        def step(s: int, c: int) -> None:
            gru(native_cost_fn(s, c))

        return step

    def end_to_end(native: bool) -> tuple[float, float, float]:
        """tiled_infer over P planes: (wall, CPU) per plane of the sweep and the features' CPU seconds."""
        tiled_infer(model, images, K, E, depths, max_planes=args.chunk, native=native)  # warm-up
        tm: dict[str, float] = {}
        tiled_infer(model, images, K, E, depths, max_planes=args.planes, native=native, timings=tm)
        return tm["sweep_s"] / args.planes, tm["sweep_cpu_s"] / args.planes, tm["features_cpu_s"]

    variants = {}
    with torch.no_grad():
        cost = fused_cost(feats)(0, 2)  # the reorganised step computes the model's scores
        s0 = reg.initial_state(cost[:, :, 0])
        ref_scores, _ = reg.step_chunk(cost, s0)
        assert torch.allclose(ref_scores, fast_step(cost, s0)[0], atol=1e-4)
        clock = Clock()
        assert torch.allclose(ref_scores, compiled_step(cost, s0)[0], atol=1e-4)  # compiles
        t_compile = clock.read()
        del cost, s0, ref_scores
        assert torch.allclose(infer_cost(0, 2), proposed_cost(0, 2), atol=1e-5)
        steps = [("infer: variance_cost + model step", infer_cost, model_step),
                 ("infer with the proposed variance_cost", proposed_cost, model_step)] if not args.skip_infer else []
        steps += [
            ("tiled: fused cost + model step", fused_cost(feats), model_step),
            ("tiled: fused cost + gru_step_chunk [default]", fused_cost(feats), fast_step),
            ("tiled: default + torch.compile cells", fused_cost(feats), compiled_step),
            ("tiled: default on channels-last features", fused_cost(feats_cl), fast_step),
        ]
        for name, cost_fn, step_fn in steps:
            variants[name] = (*time_planes(make_step(cost_fn, step_fn), args.planes, args.chunk),
                              t_feat_cl if "channels-last" in name else t_feat)
        if use_native:
            variants["native: C cost + NativeGRUStep, oneDNN convs (the previous default)"] = (
                *time_planes(native_step(planar=False, winograd=False), args.planes, args.chunk), t_feat_cl)
            variants["native: C cost + NativeGRUStep, planar narrow cells, oneDNN convs"] = (
                *time_planes(native_step(winograd=False), args.planes, args.chunk), t_feat_cl)
            variants["native: C cost + NativeGRUStep, planar narrow cells, Winograd + fused GRU [default]"] = (
                *time_planes(native_step(), args.planes, args.chunk), t_feat_cl)
        variants["tiled_infer end to end, torch path"] = end_to_end(False)
        if use_native:
            variants["tiled_infer end to end, native [default]"] = end_to_end(True)
        variants["  warp + variance alone, fused"] = time_planes(fused_cost(feats), args.planes, args.chunk)
        variants["  warp + variance alone, fused, channels-last"] = time_planes(fused_cost(feats_cl), args.planes,
                                                                              args.chunk)
        if use_native:
            variants["  warp + variance alone, native"] = time_planes(native_cost_fn, args.planes, args.chunk)
        if not args.skip_infer:
            variants["  warp + variance alone, variance_cost"] = time_planes(infer_cost, args.planes, args.chunk)
            variants["  warp + variance alone, proposed variance_cost"] = time_planes(proposed_cost, args.planes,
                                                                                     args.chunk)
    rates_after = conv_throughput(args.threads)
    torch.set_num_threads(args.threads)
    floor_rate_after = max(cpu for _, cpu in rates_after.values())
    load1 = os.getloadavg()
    rate = (floor_rate + floor_rate_after) / 2
    floor_plane = f_reg / (rate * 1e9)
    floor_view = conv_total / (rate * 1e9)
    print(f"# Streaming inference at {W}x{H}, N={N}, D={D}, chunk {args.chunk}, {args.threads} thread(s); "
          f"{args.planes} planes timed after a warm-up chunk, extrapolated to D")
    print(f"floor rate {floor_rate:.1f} GFLOP/CPU-s before, {floor_rate_after:.1f} after (mean {rate:.1f}); "
          f"features of {N} views {t_feat:.1f} CPU s planar, {t_feat_cl:.1f} channels-last with folded BatchNorm "
          f"({N * f_feat / t_feat_cl / 1e9:.1f} GFLOP/CPU-s, floor {N * f_feat / rate / 1e9:.1f} s); native kernels "
          f"{'used' if use_native else 'unavailable'}")
    print("| path | CPU s / plane (wall) | GFLOP / CPU s (convs) | CPU s / view (features + D planes) "
          "| floor s / view | achieved / floor |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, (wall, cpu, *feat) in variants.items():
        if name.startswith("  "):
            print(f"| {name.strip()} | {cpu:.3f} ({wall:.2f}) | - | {D * cpu:.0f} (planes only) | - | - |")
            continue
        view = feat[0] + D * cpu
        print(f"| {name} | {cpu:.3f} ({wall:.2f}) | {f_reg / cpu / 1e9:.1f} | {view:.0f} | {floor_view:.0f} | "
              f"{view / floor_view:.2f} |")
    print(f"(floor per plane {floor_plane:.3f} CPU s; torch.compile took {t_compile[1]:.1f} CPU s "
          f"({t_compile[0]:.0f} s wall) once)")
    print(f"\nload average before {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}, "
          f"after {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f} (2 cores; other jobs share them)")

    # ---------------------------------------------------------------- 4. interleaved headline ratio
    if args.repeats > 0:
        print(f"\n# Default path end to end vs the floor, interleaved {args.repeats}x ({args.planes} planes each, "
              f"extrapolated to D = {D})")
        print("| repeat | floor rate GFLOP/CPU-s | floor s / view | features CPU s | sweep CPU s / plane "
              "| CPU s / view | achieved / floor |")
        print("|---|---:|---:|---:|---:|---:|---:|")
        ratios = []
        for r in range(args.repeats):
            rate_r = max(cpu for name, (_, cpu) in conv_throughput(args.threads).items() if name.endswith("CL"))
            torch.set_num_threads(args.threads)
            tm: dict[str, float] = {}
            with torch.no_grad():
                tiled_infer(model, images, K, E, depths, max_planes=args.planes, timings=tm)
            view = tm["features_cpu_s"] + D * tm["sweep_cpu_s"] / args.planes
            floor_r = conv_total / (rate_r * 1e9)
            ratios.append(view / floor_r)
            print(f"| {r + 1} | {rate_r:.1f} | {floor_r:.1f} | {tm['features_cpu_s']:.1f} | "
                  f"{tm['sweep_cpu_s'] / args.planes:.3f} | {view:.1f} | {view / floor_r:.2f} |")
        ratios.sort()
        print(f"median achieved / floor {ratios[len(ratios) // 2]:.2f} (range {ratios[0]:.2f}-{ratios[-1]:.2f}); "
              f"native kernels {'used' if native_usable(images) else 'unavailable'}")

    # ---------------------------------------------------------------- 5. profile
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        for name, step_fn in (("model step", model_step), ("gru_step_chunk", fast_step),
                              ("gru_step_chunk + torch.compile", compiled_step)):
            step = make_step(fused_cost(feats), step_fn)
            with torch.no_grad():
                step(0, args.chunk)
                with profile(activities=[ProfilerActivity.CPU]) as prof:
                    step(0, args.chunk)
            print(f"\n# Profile of one chunk ({args.chunk} planes): fused cost + {name}")
            print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=14))
        if use_native:
            native_breakdown(model, feats_cl, K_feat, E[0], depths[0], max(args.planes, 4 * args.chunk), args.chunk)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
