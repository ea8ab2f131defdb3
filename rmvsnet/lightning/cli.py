"""``rmvsnet fit|validate|test|predict``: LightningCLI over :class:`RMVSNetModule` and
:class:`MVSDataModule`, configured by YAML (``--config configs/synthetic.yaml``)."""

from __future__ import annotations

from pytorch_lightning.cli import LightningCLI

from rmvsnet.lightning.data import MVSDataModule
from rmvsnet.lightning.module import RMVSNetModule

__all__ = ["run_lightning_cli"]


def run_lightning_cli(argv: list[str]) -> int:
    LightningCLI(
        RMVSNetModule,
        MVSDataModule,
        args=argv,
        save_config_kwargs={"overwrite": True},
        parser_kwargs={"prog": "rmvsnet"},
    )
    return 0
