"""``rmvsnet fit|validate|test|predict``: LightningCLI over :class:`RMVSNetModule` and
:class:`MVSDataModule`, configured by YAML (``--config configs/synthetic.yaml``)."""

from __future__ import annotations

import sys

from pytorch_lightning.cli import LightningCLI

from rmvsnet.lightning.data import MVSDataModule
from rmvsnet.lightning.module import RMVSNetModule

__all__ = ["run_lightning_cli"]


def run_lightning_cli(argv: list[str]) -> int:
    saved, sys.argv = sys.argv, sys.argv[:1]  # LightningCLI reads `args`; keep sys.argv out of it
    try:
        _run(argv)
    finally:
        sys.argv = saved
    return 0


def _run(argv: list[str]) -> None:
    LightningCLI(
        RMVSNetModule,
        MVSDataModule,
        args=argv,
        save_config_kwargs={"overwrite": True},
        # usage errors raise (argparse.ArgumentError) instead of printing the whole usage and exiting:
        # rmvsnet.cli turns them into one line and exit code 2
        parser_kwargs={"prog": "rmvsnet", "exit_on_error": False},
    )
