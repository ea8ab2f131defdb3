# R-MVSNet on generated synthetic scenes: trains on a 2-core CPU.
#   rmvsnet fit --config synthetic          # start (generates scenes on first run)
#   rmvsnet fit --config synthetic --ckpt_path runs/synthetic_gru/checkpoints/last.ckpt   # resume
#   rmvsnet test --config synthetic --ckpt_path runs/synthetic_gru/checkpoints/last.ckpt
# Random 128x96 crops at D=32 in training (160x128, D=48 at validation): small crops at modest D (the GRU and the features are resolution-agnostic); both sweep directions
# in every step. Inverse-depth hypotheses in training as at test time: synthetic walk-through scenes
# span a wide depth range, where uniform planes would be far too coarse near the camera.
# Validation/test seeds (9000+) are never used in training (1000+).
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  max_steps: 20000
  val_check_interval: 200
  check_val_every_n_epoch: null
  limit_val_batches: 16
  log_every_n_steps: 10
  gradient_clip_val: 5.0
  num_sanity_val_steps: 0
  logger:
    class_path: pytorch_lightning.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: synthetic_gru
  callbacks:
  - class_path: pytorch_lightning.callbacks.ModelCheckpoint
    init_args:
      dirpath: runs/synthetic_gru/checkpoints
      save_last: true
      every_n_train_steps: 100
      save_top_k: 1
      monitor: val/within_2_interval
      mode: max
  - class_path: pytorch_lightning.callbacks.LearningRateMonitor
    init_args:
      logging_interval: step
model:
  regularizer: gru
  inverse_depth: true
  bidirectional: true
  lr: 0.001
  lr_decay: 0.9
  lr_decay_steps: 10000
data:
  synthetic_dir: data/synthetic
  synthetic_train:
  - seed: 1000
    kind: ring
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1001
    kind: walk
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1002
    kind: ring
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1003
    kind: stereo
    views: 4
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1004
    kind: ring
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1005
    kind: walk
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1006
    kind: ring
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1007
    kind: stereo
    views: 4
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1008
    kind: ring
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1009
    kind: walk
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1010
    kind: ring
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1011
    kind: stereo
    views: 4
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1012
    kind: ring
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1013
    kind: walk
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1014
    kind: ring
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1015
    kind: stereo
    views: 4
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1016
    kind: ring
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1017
    kind: walk
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1018
    kind: ring
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1019
    kind: stereo
    views: 4
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1020
    kind: ring
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1021
    kind: walk
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1022
    kind: ring
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1023
    kind: stereo
    views: 4
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1024
    kind: ring
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1025
    kind: walk
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1026
    kind: ring
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1027
    kind: stereo
    views: 4
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1028
    kind: ring
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1029
    kind: walk
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1030
    kind: ring
    views: 8
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 1031
    kind: stereo
    views: 4
    size:
    - 160
    - 128
    gt_points: 5000
  synthetic_val: &id001
  - seed: 9000
    kind: ring
    views: 6
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 9001
    kind: walk
    views: 6
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 9002
    kind: ring
    views: 6
    size:
    - 160
    - 128
    gt_points: 5000
  - seed: 9003
    kind: walk
    views: 6
    size:
    - 160
    - 128
    gt_points: 5000
  synthetic_test: *id001
  num_views: 3
  test_num_views: 5
  num_depth: 32
  test_num_depth: 48
  crop:
  - 96
  - 128
  inverse_depth: true
  batch_size: 4
  num_workers: 1
