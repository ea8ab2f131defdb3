# Network ablation (issue #9): the cnn3d regularizer trained with the shipped GRU's budget
# (2800 steps of batch 4 on the same scenes, crops and D). Layer it over the synthetic config:
#   rmvsnet fit --config synthetic --config ablation/cnn3d
#   python scripts/export_weights.py runs/synthetic_cnn3d/checkpoints/last.ckpt rmvsnet/weights/rmvsnet_cnn3d.pt
# Forward sweeps only, as MVSNet trains its 3D U-Net (the backward order would be the same volume flipped).
trainer:
  max_steps: 2800
  logger:
    class_path: pytorch_lightning.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: synthetic_cnn3d
  callbacks:
  - class_path: pytorch_lightning.callbacks.ModelCheckpoint
    init_args:
      dirpath: runs/synthetic_cnn3d/checkpoints
      save_last: true
      every_n_train_steps: 100
      save_top_k: 1
      monitor: val/within_2_interval
      mode: max
  - class_path: pytorch_lightning.callbacks.LearningRateMonitor
    init_args:
      logging_interval: step
model:
  regularizer: cnn3d
  bidirectional: false
