# BlendedMVS (768x576, PID/blended_images, PID/cams, PID/rendered_depth_maps): list your scene folders
# (one per PID) in data.train_scenes / val_scenes. N=3, uniform planes from each cam's depth line.
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  max_steps: 150000
  val_check_interval: 5000
  check_val_every_n_epoch: null
  logger:
    class_path: pytorch_lightning.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: blendedmvs_gru
  callbacks:
  - class_path: pytorch_lightning.callbacks.ModelCheckpoint
    init_args:
      dirpath: runs/blendedmvs_gru/checkpoints
      save_last: true
      every_n_train_steps: 1000
model:
  regularizer: gru
  inverse_depth: false
  bidirectional: true
  lr: 0.001
data:
  train_scenes:
  - data/blendedmvs/5a3ca9cb270f0e3f14d0eddb
  - data/blendedmvs/5a3cb4e4270f0e3f14d12f43
  val_scenes:
  - data/blendedmvs/5a3f4aba5889373fbbc5d3b5
  num_views: 3
  test_num_views: 5
  num_depth: 128
  inverse_depth: false
  batch_size: 1
  num_workers: 4
