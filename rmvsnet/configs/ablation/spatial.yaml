# Network ablation (issue #9): the spatial regularizer trained with the shipped GRU's budget
# (2800 steps of batch 4 on the same scenes, crops and D). Layer it over the synthetic config:
#   rmvsnet fit --config synthetic --config ablation/spatial
#   python scripts/export_weights.py runs/synthetic_spatial/checkpoints/last.ckpt rmvsnet/weights/rmvsnet_spatial.pt
# Forward sweeps only: a spatial regularizer does not depend on the plane order, so the backward sweep
# would repeat the same loss at twice the cost.
trainer:
  max_steps: 2800
  logger:
    class_path: pytorch_lightning.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: synthetic_spatial
  callbacks:
  - class_path: pytorch_lightning.callbacks.ModelCheckpoint
    init_args:
      dirpath: runs/synthetic_spatial/checkpoints
      save_last: true
      every_n_train_steps: 100
      save_top_k: 1
      monitor: val/within_2_interval
      mode: max
  - class_path: pytorch_lightning.callbacks.LearningRateMonitor
    init_args:
      logging_interval: step
model:
  regularizer: spatial
  bidirectional: false
