"""Training with PyTorch Lightning: the LightningModule, the LightningDataModule and LightningCLI."""

from rmvsnet.lightning.data import MVSDataModule, MVSDataset, SceneSpec
from rmvsnet.lightning.module import RMVSNetModule

__all__ = ["MVSDataModule", "MVSDataset", "RMVSNetModule", "SceneSpec"]
