"""LightningModule for R-MVSNet: forward + backward GRU training with masked cross-entropy, and
streaming depth prediction over reference views (``predict_step``, ``rmvsnet predict``).

Validation, test and prediction run the depth engine (:func:`rmvsnet.inference.infer`) with the same
backend choice as ``rmvsnet depth``, so the figures that choose weights are measured on the shipped path.

Both depth directions run in EVERY step: the features and the cost volume are computed once and
the regularizer sweeps the forward (d_min → d_max) and backward (d_max → d_min) orders stacked in
the batch dimension, so a step costs far less than two (measured on a 2-core CPU: 0.9 s vs 1.5 s per sample
at 160×128, D=64) and each sample's gradient sees both orders (no alternation bias between steps).
"""

from __future__ import annotations

import math

import pytorch_lightning as pl
import torch
import torch.nn.functional as F

from rmvsnet.geometry import nearest_hypothesis_index
from rmvsnet.inference import DEFAULT_DIRECTION
from rmvsnet.lightning.predict import predict_views
from rmvsnet.models import build_model
from rmvsnet.pipeline.depth import ViewDepth

__all__ = ["RMVSNetModule", "depth_metrics_batch", "masked_cross_entropy"]


def masked_cross_entropy(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean cross-entropy over valid pixels.

    Args:
        logits: (B, D, H, W) scores, ascending depth order. target: (B, H, W) long. valid: (B, H, W) bool.
    """
    nll = F.cross_entropy(logits, target, reduction="none")  # (B, H, W)
    n = valid.sum().clamp_min(1)
    return (nll * valid).sum() / n


def depth_metrics_batch(
    pred: torch.Tensor, gt: torch.Tensor, depth_min: torch.Tensor, depth_max: torch.Tensor, num_depth: int
) -> dict[str, torch.Tensor]:
    """Metrics over valid GT pixels (gt > 0 and inside the range): mean absolute error, fractions within
    1, 2 and 4 depth intervals (interval = range / (D − 1)) and within 1 % of the depth range."""
    dmin = depth_min.reshape(-1, 1, 1)
    dmax = depth_max.reshape(-1, 1, 1)
    valid = (gt > 0) & (gt >= dmin) & (gt <= dmax)
    err = (pred - gt).abs()
    interval = (dmax - dmin) / (num_depth - 1)
    n = valid.sum().clamp_min(1)
    out = {"mae": (err * valid).sum() / n}
    for k in (1, 2, 4):
        out[f"within_{k}_interval"] = ((err <= k * interval) & valid).sum() / n
    out["within_1pct_range"] = ((err <= 0.01 * (dmax - dmin)) & valid).sum() / n
    return out


class RMVSNetModule(pl.LightningModule):
    """Trains an R-MVSNet (or an ablation regularizer) on N-view samples.

    Args:
        regularizer: gru | spatial | wta | cnn3d | cnn3d-window (cnn3d's U-Net on sliding windows of planes; it
            loads cnn3d's weights) | authors-dtu (the authors' released architecture, e.g. to
            fine-tune their DTU weights with ``init_weights: shipped``).
        inverse_depth: whether the hypotheses of the data are inverse-depth sampled (labels follow).
        bidirectional: train forward and backward sweeps in every step (default) or forward only.
        both_loss_weight: weight of one more cross-entropy, on the mean of the two sweeps' logits: the scores
            the default ``both`` sweep of ``rmvsnet depth`` takes its winner from (0: the two sweeps' own
            losses only; needs ``bidirectional``).
        lr, lr_decay, lr_decay_steps: RMSProp with lr × lr_decay every lr_decay_steps steps (paper: 1e-3,
            0.9, 10k).
        log_images_every: log reference image, predicted/GT depth and probability to TensorBoard every
            this many validation epochs (first batch).
        init_weights: weights to start from: a weights file, a Lightning checkpoint, or ``"shipped"``
            (the weights shipped for ``regularizer``, :func:`rmvsnet.weights.shipped_path`).
        predict_chunk: depth planes per streaming step in ``predict_step`` (memory is independent of D).
        predict_tile, predict_max_memory_gb: tiled inference in ``predict_step`` (a tile size in pixels, or
            a memory budget that picks it; :func:`rmvsnet.inference.infer`); None = whole images.
        backend: the engine's backend in validation, test and prediction: ``auto`` (as ``rmvsnet depth``
            chooses it, :func:`rmvsnet.inference.choose_backend`), ``torch`` or ``native``.
    """

    def __init__(
        self,
        regularizer: str = "gru",
        inverse_depth: bool = False,
        bidirectional: bool = True,
        both_loss_weight: float = 0.0,
        lr: float = 1e-3,
        lr_decay: float = 0.9,
        lr_decay_steps: int = 10000,
        log_images_every: int = 1,
        init_weights: str | None = None,
        predict_chunk: int = 4,
        predict_tile: int | None = None,
        predict_max_memory_gb: float | None = None,
        backend: str = "auto",
    ):
        super().__init__()
        if not (math.isfinite(both_loss_weight) and both_loss_weight >= 0) or (both_loss_weight and not bidirectional):
            raise ValueError(f"both_loss_weight must be a finite number >= 0 and needs bidirectional: true, got "
                             f"{both_loss_weight} (bidirectional {bidirectional})")
        self.save_hyperparameters()
        self.model = build_model(regularizer)
        if init_weights:
            from rmvsnet.weights import load_state_into, shipped_path

            path = shipped_path(regularizer) if init_weights == "shipped" else init_weights
            load_state_into(self.model, path, regularizer)

    def forward(self, batch: dict, direction: str = DEFAULT_DIRECTION) -> dict:
        """The engine's winner-take-all (``depth``, ``prob``, ``index``), as ``rmvsnet depth`` runs it (both sweep
        directions by default, so validation measures the shipped sweep); in training mode (no engine:
        BatchNorm batch statistics) the model's own streaming ``infer``."""
        if self.model.training:
            return self.model.infer(batch["images"], batch["K"], batch["E"], batch["depths"], direction=direction)
        from rmvsnet.inference import infer

        with torch.no_grad():
            return infer(self.model, batch["images"], batch["K"], batch["E"], batch["depths"],
                         backend=self.hparams.get("backend", "auto"), chunk=self.hparams.predict_chunk,
                         direction=direction)

    def _loss(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        dirs = ("forward", "backward") if self.hparams.bidirectional else ("forward",)
        logits = self.model(batch["images"], batch["K"], batch["E"], batch["depths"], directions=dirs)  # (nd,B,D,h,w)
        D = batch["depths"].shape[1]
        target, valid = nearest_hypothesis_index(
            batch["depth_gt"], batch["depth_min"], batch["depth_max"], D, inverse=self.hparams.inverse_depth
        )
        loss = torch.stack([masked_cross_entropy(lg, target, valid) for lg in logits]).mean()
        weight = float(self.hparams.get("both_loss_weight", 0.0))
        if weight:
            loss = loss + weight * masked_cross_entropy(logits.mean(0), target, valid)
        return loss, logits

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        loss, _ = self._loss(batch)
        self.log("train/loss", loss, prog_bar=True, batch_size=batch["images"].shape[0])
        return loss

    def _eval_step(self, batch: dict, stage: str, batch_idx: int) -> dict:
        out = self(batch)
        D = batch["depths"].shape[1]
        m = depth_metrics_batch(out["depth"], batch["depth_gt"], batch["depth_min"], batch["depth_max"], D)
        bs = batch["images"].shape[0]
        for k, v in m.items():
            self.log(f"{stage}/{k}", v, prog_bar=k in ("mae", "within_2_interval"), batch_size=bs, sync_dist=True)
        if stage == "val" and batch_idx == 0 and self.current_epoch % max(1, self.hparams.log_images_every) == 0:
            self._log_images(batch, out)
        return m

    def validation_step(self, batch: dict, batch_idx: int) -> dict:
        return self._eval_step(batch, "val", batch_idx)

    def test_step(self, batch: dict, batch_idx: int) -> dict:
        return self._eval_step(batch, "test", batch_idx)

    def predict_step(self, batch: dict, batch_idx: int) -> list[ViewDepth]:
        """Streaming inference for a :class:`~rmvsnet.lightning.predict.ViewPredictionDataset` batch
        (``images`` (B, N, 3, H, W), ``K`` (B, N, 3, 3), ``E`` (B, N, 4, 4), ``depths`` (B, D), ``view`` (B,),
        ``depth_min``/``depth_max`` (B,)): one :class:`ViewDepth` per item, at 1/4 resolution, for
        :class:`~rmvsnet.lightning.predict.DepthPredictionWriter` to write."""
        h = self.hparams
        return predict_views(self.model, batch, chunk=h.predict_chunk, tile=h.predict_tile,
                             max_memory_gb=h.predict_max_memory_gb, backend=h.get("backend", "auto"))

    def _log_images(self, batch: dict, out: dict) -> None:
        logger = getattr(self, "logger", None)
        exp = getattr(logger, "experiment", None)
        if exp is None or not hasattr(exp, "add_image"):
            return
        try:
            from rmvsnet.pipeline.pictures import colorize_depth, colorize_probability
        except ImportError:  # pictures are optional for training
            return

        dmin, dmax = float(batch["depth_min"][0]), float(batch["depth_max"][0])
        pred = out["depth"][0].detach().cpu().numpy()
        gt = batch["depth_gt"][0].cpu().numpy()
        step = self.global_step
        exp.add_image("val/reference", batch["images"][0, 0].cpu(), step)
        exp.add_image("val/depth_pred", colorize_depth(pred, dmin, dmax), step, dataformats="HWC")
        exp.add_image("val/depth_gt", colorize_depth(gt, dmin, dmax), step, dataformats="HWC")
        exp.add_image("val/probability", colorize_probability(out["prob"][0].detach().cpu().numpy()), step,
                      dataformats="HWC")

    def configure_optimizers(self):
        opt = torch.optim.RMSprop(self.parameters(), lr=self.hparams.lr)
        sched = torch.optim.lr_scheduler.StepLR(opt, step_size=self.hparams.lr_decay_steps, gamma=self.hparams.lr_decay)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}
