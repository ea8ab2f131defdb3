"""Depth prediction over reference views with Lightning, sharded across processes (DDP).

* :class:`ViewPredictionDataset`: one item per reference view of a scene folder, with its best
  source views (pair.txt order) and its depth hypotheses, chosen as ``rmvsnet depth`` chooses them
  (:func:`rmvsnet.pipeline.depth.choose_num_depth`).
* :class:`ViewShardSampler`: rank ``r`` of ``W`` takes items ``r, r + W, r + 2W, …``: every view
  exactly once, no padding. Lightning's default :class:`~torch.utils.data.DistributedSampler` pads
  the last round with duplicates (5 views on 2 ranks → 6 items), so run the Trainer with
  ``use_distributed_sampler=False``; :class:`DepthPredictionWriter` refuses to start otherwise.
* :func:`predict_views`: what a LightningModule's ``predict_step`` calls: the depth engine
  (:func:`rmvsnet.inference.infer`, the code ``rmvsnet depth`` runs, with the same backend choice) →
  one :class:`~rmvsnet.pipeline.depth.ViewDepth` per batch item.
* :class:`DepthPredictionWriter`: writes each view's outputs with
  :func:`rmvsnet.pipeline.depth.write_view_depth` (every file atomic, the cam file last), then its
  record (:mod:`rmvsnet.pipeline.provenance`, so that ``rmvsnet depth`` / ``reconstruct`` reuse the maps),
  as soon as its batch ends, and keeps a per-rank log ``OUT/logs/predict_rank{r}.txt`` (one ``rank view`` line
  per view this run wrote, rewritten atomically; empty when every view was already complete).

Usage::

    trainer = pl.Trainer(accelerator="cpu", strategy="ddp", devices=2, use_distributed_sampler=False,
                         callbacks=[DepthPredictionWriter("out")], logger=False)
    trainer.predict(module, datamodule=ViewPredictionDataModule("scene", num_views=5),
                    return_predictions=False)
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytorch_lightning as pl
import torch
from pytorch_lightning.callbacks import BasePredictionWriter
from torch.utils.data import DataLoader, Dataset, Sampler

from rmvsnet.data.io import write_text
from rmvsnet.data.scene import Scene
from rmvsnet.errors import InputError
from rmvsnet.geometry import depth_hypotheses, intrinsics_scale
from rmvsnet.inference import DEFAULT_DIRECTION
from rmvsnet.pipeline.depth import (
    DepthOptions,
    ViewDepth,
    check_views,
    choose_num_depth,
    recorded_outputs,
    view_outputs,
    write_view_depth,
)
from rmvsnet.pipeline.provenance import (
    model_identity,
    notice_plans,
    plan_view,
    record_path,
    view_identity,
    write_record,
)

__all__ = [
    "DepthPredictionWriter",
    "ViewPredictionDataModule",
    "ViewPredictionDataset",
    "ViewShardSampler",
    "predict_views",
    "view_prediction_dataloader",
]


def predicting_model_id(datamodule: pl.LightningDataModule) -> dict | None:
    """The identity of the model the datamodule's trainer predicts with (its ``model`` attribute when it
    wraps one, as :class:`~rmvsnet.lightning.module.RMVSNetModule` does), or None outside a trainer."""
    trainer = getattr(datamodule, "trainer", None)
    module = getattr(trainer, "lightning_module", None) if trainer is not None else None
    return None if module is None else model_identity(getattr(module, "model", module))


class ViewPredictionDataset(Dataset):
    """One item per reference view: the view and its ``num_views − 1`` best sources.

    Args:
        scene_dir: a scene folder (plain or BlendedMVS layout; :meth:`Scene.from_folder`).
        num_views: N, reference included.
        num_depth: D; None takes DEPTH_NUM from each cam file, else the resolution formula.
        views: reference view ids (default: every view with a source).
        inverse_depth: inverse-depth hypotheses (the test-time default) or uniform.
        auto_depth: always use the resolution formula for D.
        scale: resize factor of the images (K follows).
        skip_complete: an output folder to resume: with ``model_id``, the views whose maps' records there
            match this scene, model and options are left out (others are recomputed, with one notice per
            reason, as ``rmvsnet depth`` does); without it, the views whose outputs all exist.
        model_id: the predicting model's identity (:func:`rmvsnet.pipeline.provenance.model_identity`).

    Items: ``images`` (N, 3, H, W) float32 in [0, 1]; ``K`` (N, 3, 3) and ``E`` (N, 4, 4) float64;
    ``depths`` (D,) float64 ascending; ``view`` (), ``depth_min`` (), ``depth_max`` () tensors.
    """

    def __init__(
        self,
        scene_dir: str | os.PathLike,
        num_views: int = 5,
        num_depth: int | None = None,
        views: Sequence[int] | None = None,
        inverse_depth: bool = True,
        auto_depth: bool = False,
        scale: float = 1.0,
        skip_complete: str | os.PathLike | None = None,
        model_id: dict | None = None,
    ):
        if num_views < 2:
            raise InputError(f"num_views must be at least 2, got {num_views}")
        self.scene = Scene.from_folder(scene_dir)
        self.scene.check_one_size()  # a sample's views are stacked into one tensor
        self.opts = DepthOptions(num_views=num_views, num_depth=num_depth, auto_depth=auto_depth,
                                 inverse_depth=inverse_depth, scale=scale)
        ids = list(views) if views else [v for v in self.scene.ids if self.scene.views[v].sources]
        for v in ids:  # validate every view before computing any
            self.scene.source_ids(v, num_views)
        if skip_complete is not None:
            out = Path(skip_complete)
            if model_id is None:  # no model to compare the records with: the outputs' presence decides
                ids = [v for v in ids if not all(p.exists() for p in view_outputs(out, v, False))]
            else:  # reuse only maps whose record matches (the writer records with these same options)
                plans = [plan_view(out, v, view_identity(self.scene, v, model_id, self.opts),
                                   recorded_outputs(out, v, False)) for v in ids]
                notice_plans(plans)
                ids = [p.view for p in plans if not p.reuse]
        self.views = ids

    def __len__(self) -> int:
        return len(self.views)

    def __getitem__(self, idx: int) -> dict[str, torch.Tensor]:
        ref = self.views[idx]
        ids = [ref] + self.scene.source_ids(ref, self.opts.num_views)
        loaded = [self.scene.load_view(v, scale=self.opts.scale, with_depth=False, num_depth=self.opts.num_depth)
                  for v in ids]
        check_views(self.scene, loaded, ids)  # the checks of rmvsnet depth: sizes, finite values, at least 16×16
        D = choose_num_depth(self.scene, loaded[0], self.opts)
        v0 = loaded[0]
        return {
            "images": torch.from_numpy(np.stack([v.image for v in loaded])).permute(0, 3, 1, 2).float(),
            "K": torch.from_numpy(np.stack([v.K for v in loaded])).double(),
            "E": torch.from_numpy(np.stack([v.E for v in loaded])).double(),
            "depths": depth_hypotheses(v0.depth_min, v0.depth_max, D, inverse=self.opts.inverse_depth)[0].double(),
            "view": torch.tensor(ref),
            "depth_min": torch.tensor(v0.depth_min, dtype=torch.float64),
            "depth_max": torch.tensor(v0.depth_max, dtype=torch.float64),
        }


def _prediction_dataset(trainer: pl.Trainer) -> ViewPredictionDataset | None:
    """The :class:`ViewPredictionDataset` being predicted (None for another dataset)."""
    loaders = trainer.predict_dataloaders
    for dl in loaders if isinstance(loaders, list | tuple) else [loaders]:
        ds = getattr(dl, "dataset", None)
        if isinstance(ds, ViewPredictionDataset):
            return ds
    return None


class ViewShardSampler(Sampler[int]):
    """Indices ``rank, rank + world, …`` of ``range(length)``: a partition without padding.

    ``num_replicas`` and ``rank`` default to those of the initialised process group (read when
    iterating, so the sampler can be built before the group exists), else 1 and 0.

    Example:
        >>> [list(ViewShardSampler(5, num_replicas=2, rank=r)) for r in (0, 1)]
        [[0, 2, 4], [1, 3]]
    """

    def __init__(self, length: int, num_replicas: int | None = None, rank: int | None = None):
        self.length = length
        self._replicas, self._rank = num_replicas, rank

    def _layout(self) -> tuple[int, int]:
        dist = torch.distributed
        ready = dist.is_available() and dist.is_initialized()
        replicas = self._replicas if self._replicas is not None else (dist.get_world_size() if ready else 1)
        rank = self._rank if self._rank is not None else (dist.get_rank() if ready else 0)
        if not 0 <= rank < replicas:
            raise InputError(f"rank {rank} outside 0..{replicas - 1}")
        return replicas, rank

    def __iter__(self) -> Iterator[int]:
        replicas, rank = self._layout()
        return iter(range(rank, self.length, replicas))

    def __len__(self) -> int:
        replicas, rank = self._layout()
        return len(range(rank, self.length, replicas))


def view_prediction_dataloader(dataset: ViewPredictionDataset, num_workers: int = 0) -> DataLoader:
    """Batch size 1 (views may differ in D and size), sharded with :class:`ViewShardSampler`."""
    return DataLoader(dataset, batch_size=1, sampler=ViewShardSampler(len(dataset)), num_workers=num_workers)


class ViewPredictionDataModule(pl.LightningDataModule):
    """``predict_dataloader`` over a scene's reference views (arguments as :class:`ViewPredictionDataset`)."""

    def __init__(
        self,
        scene_dir: str,
        num_views: int = 5,
        num_depth: int | None = None,
        views: list[int] | None = None,
        inverse_depth: bool = True,
        auto_depth: bool = False,
        scale: float = 1.0,
        skip_complete: str | None = None,
        num_workers: int = 0,
    ):
        super().__init__()
        self.save_hyperparameters()
        self.dataset: ViewPredictionDataset | None = None

    def setup(self, stage: str | None = None) -> None:
        h = self.hparams
        self.dataset = ViewPredictionDataset(h.scene_dir, h.num_views, h.num_depth, h.views, h.inverse_depth,
                                             h.auto_depth, h.scale, h.skip_complete, predicting_model_id(self))

    def predict_dataloader(self) -> DataLoader:
        if self.dataset is None:
            self.setup("predict")
        assert self.dataset is not None
        return view_prediction_dataloader(self.dataset, self.hparams.num_workers)


def predict_views(
    model: torch.nn.Module,
    batch: dict[str, torch.Tensor],
    chunk: int = 4,
    direction: str = DEFAULT_DIRECTION,
    tile: int | None = None,
    overlap: int | None = None,
    max_memory_gb: float | None = None,
    backend: str = "auto",
) -> list[ViewDepth]:
    """Depth and probability of each reference view in a batch (what ``predict_step`` returns).

    Args:
        model: an inference model (``RMVSNet``, ``ZNCCSweep``, ...), already in eval mode, on the batch's device.
        batch: a collated :class:`ViewPredictionDataset` batch (``images`` (B, N, 3, H, W), ``K``, ``E``,
            ``depths`` (B, D), ``view``, ``depth_min``, ``depth_max``).
        chunk, direction, tile, overlap, max_memory_gb, backend: the engine's options
            (:class:`rmvsnet.inference.EngineOptions`): the same engine and backend choice as ``rmvsnet depth``,
            so both commands write the same maps.

    Returns:
        one :class:`ViewDepth` per batch item (numpy, float32 depth/prob at 1/4 resolution, K at that
        resolution, non-finite values zeroed, probability clipped to [0, 1]), as ``estimate_view_depth``.
    """
    from rmvsnet.inference import EngineOptions, infer

    param = next(iter(model.parameters()), None)
    dtype = param.dtype if param is not None else torch.float32
    images = batch["images"].to(dtype)
    K, E, depths = batch["K"], batch["E"], batch["depths"]
    opts = EngineOptions(backend=backend, chunk=chunk, direction=direction, tile=tile, overlap=overlap,
                         max_memory_gb=max_memory_gb)
    with torch.no_grad():
        res = infer(model, images, K.to(dtype), E.to(dtype), depths.to(dtype), opts)
    H, W = images.shape[-2:]
    h, w = res["depth"].shape[-2:]

    def clean(t: torch.Tensor) -> np.ndarray:
        return torch.nan_to_num(t.float(), nan=0.0, posinf=0.0, neginf=0.0).cpu().numpy()

    out = []
    for b in range(images.shape[0]):
        Kd = intrinsics_scale(K[b, 0].double().cpu(), w / W, h / H)
        out.append(ViewDepth(
            view=int(batch["view"][b]), depth=clean(res["depth"][b]), prob=clean(res["prob"][b]).clip(0, 1),
            K=Kd.numpy(), E=E[b, 0].double().cpu().numpy(), depth_min=float(batch["depth_min"][b]),
            depth_max=float(batch["depth_max"][b]), num_depth=int(depths.shape[1]),
        ))
    return out


class DepthPredictionWriter(BasePredictionWriter):
    """Writes every predicted view as its batch ends, and logs ``rank view`` lines per rank.

    Args:
        output_dir: the depth run's output folder (``depths/``, ``cams/``, ``logs/`` inside); None takes
            the datamodule's ``predict_out`` (:class:`~rmvsnet.lightning.data.MVSDataModule`), so a
            config names the folder once.
        write_interval: ``"batch"`` (default: a crash loses at most the current view).
    """

    def __init__(self, output_dir: str | os.PathLike | None = None, write_interval: str = "batch"):
        super().__init__(write_interval)
        self._given_dir = Path(output_dir) if output_dir is not None else None
        self.output_dir = self._given_dir  # resolved again at each predict start
        self.written: list[int] = []
        self._model_id: dict | None = None  # the model's identity for the records, computed once

    def log_path(self, rank: int) -> Path:
        if self.output_dir is None:
            raise InputError("DepthPredictionWriter has no output folder (pass output_dir or --data.predict_out)")
        return self.output_dir / "logs" / f"predict_rank{rank}.txt"

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        if stage != "predict":
            return
        out = self._given_dir or getattr(trainer.datamodule, "predict_out", None)
        if out is None:
            raise InputError("DepthPredictionWriter has no output folder: pass its output_dir or "
                             "--data.predict_out OUT")
        self.output_dir = Path(out)
        self.written = []
        self._model_id = None
        # the log lists this run's views, even none: with nothing left to predict (resume) Lightning
        # skips the predict loop and its hooks, but not setup
        write_text(self.log_path(trainer.global_rank), "")

    def on_predict_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        loaders = trainer.predict_dataloaders
        loaders = loaders if isinstance(loaders, list | tuple) else [loaders]
        for dl in loaders:
            sampler = getattr(dl, "sampler", None)
            inner = getattr(getattr(dl, "batch_sampler", None), "sampler", None)
            if trainer.world_size > 1 and not (isinstance(sampler, ViewShardSampler)
                                               or isinstance(inner, ViewShardSampler)):
                raise InputError(
                    f"predicting over {trainer.world_size} processes needs a non-padding sampler "
                    f"(got {type(sampler).__name__}): build the Trainer with use_distributed_sampler=False "
                    "and load views with view_prediction_dataloader / ViewPredictionDataModule")

    def write_on_batch_end(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, prediction: Any,
        batch_indices: Sequence[int] | None, batch: Any, batch_idx: int, dataloader_idx: int = 0,
    ) -> None:
        for vd in prediction:
            if vd.view in self.written:  # never twice from this process
                continue
            ds = _prediction_dataset(trainer)
            record_path(self.output_dir, vd.view).unlink(missing_ok=True)
            write_view_depth(self.output_dir, vd)
            if ds is not None:  # what made the maps, as rmvsnet depth records it (no refinement here)
                if self._model_id is None:
                    self._model_id = model_identity(getattr(pl_module, "model", pl_module))
                write_record(self.output_dir, vd.view, view_identity(ds.scene, vd.view, self._model_id, ds.opts),
                             recorded_outputs(self.output_dir, vd.view, False),
                             {"depth_min": vd.depth_min, "depth_max": vd.depth_max, "num_depth": vd.num_depth,
                              "pinned_fraction": vd.pinned})
            self.written.append(vd.view)
        rank = trainer.global_rank
        write_text(self.log_path(rank), "".join(f"{rank} {v}\n" for v in self.written))

    def write_on_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, predictions: Sequence[Any],
                           batch_indices: Sequence[Any]) -> None:
        for batch_preds in predictions:
            self.write_on_batch_end(trainer, pl_module, batch_preds, None, None, 0)
