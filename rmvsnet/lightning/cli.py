"""``rmvsnet fit|validate|test|predict``: LightningCLI over :class:`RMVSNetModule` and
:class:`MVSDataModule`, configured by YAML: ``--config synthetic`` names a config shipped in the package
(``rmvsnet/configs/``, see :mod:`rmvsnet.configs`), ``--config path.yaml`` any file.

``predict`` estimates the depth of every reference view of ``--data.predict_scene`` into
``--data.predict_out`` (``rmvsnet depth``'s layout, so ``rmvsnet reconstruct`` can fuse it), sharding
the views across processes with DDP and writing each exactly once (``--config predict``).
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import pytorch_lightning as pl
from pytorch_lightning.callbacks import BasePredictionWriter
from pytorch_lightning.cli import LightningCLI, SaveConfigCallback

from rmvsnet.configs import resolve_args
from rmvsnet.lightning.data import MVSDataModule
from rmvsnet.lightning.module import RMVSNetModule
from rmvsnet.lightning.predict import DepthPredictionWriter

__all__ = ["RMVSNetCLI", "run_lightning_cli"]


def run_lightning_cli(argv: list[str]) -> int:
    argv = resolve_args(argv)  # `--config synthetic` -> the packaged file
    # LightningCLI reads `args`, not sys.argv; but DDP starts its other processes by re-running
    # sys.argv, so sys.argv must be this very command while it runs
    saved, sys.argv = sys.argv, sys.argv[:1] + list(argv)
    try:
        with warnings.catch_warnings():  # `args` and sys.argv are the same command here, on purpose
            warnings.filterwarnings("ignore", message="LightningCLI's args parameter is intended")
            _run(argv)
    finally:
        sys.argv = saved
    return 0


class _SaveConfig(SaveConfigCallback):
    """Saves the config as LightningCLI does, except for ``predict``: there it goes with the outputs
    (``OUT/logs/predict_config.yaml``) instead of the logger's folder (the working directory when
    ``logger: false``)."""

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        if stage != "predict":
            return super().setup(trainer, pl_module, stage)
        out = getattr(trainer.datamodule, "predict_out", None)
        if trainer.is_global_zero and out and not self.already_saved:
            path = Path(out) / "logs" / "predict_config.yaml"
            path.parent.mkdir(parents=True, exist_ok=True)
            self.parser.save(self.config, path, skip_none=False, overwrite=True, multifile=self.multifile)
        self.already_saved = True


class RMVSNetCLI(LightningCLI):
    """LightningCLI with the checks ``predict`` needs before any process starts."""

    def before_predict(self) -> None:
        # in the launching process, before DDP starts the others: a bad scene or output folder is
        # one error line, not one per rank
        self.datamodule.predict_dataset()
        if not any(isinstance(c, BasePredictionWriter) for c in self.trainer.callbacks):
            self.trainer.callbacks.append(DepthPredictionWriter())  # predictions are useless unwritten
        kwargs = self.config_init[self.subcommand]
        if kwargs.get("return_predictions") is None:  # the writer has them; keeping all costs memory
            kwargs["return_predictions"] = False


def _run(argv: list[str]) -> None:
    RMVSNetCLI(
        RMVSNetModule,
        MVSDataModule,
        args=argv,
        save_config_callback=_SaveConfig,
        save_config_kwargs={"overwrite": True},
        # usage errors raise (argparse.ArgumentError) instead of printing the whole usage and exiting:
        # rmvsnet.cli turns them into one line and exit code 2
        parser_kwargs={"prog": "rmvsnet", "exit_on_error": False},
    )
