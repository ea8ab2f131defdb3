# Paper settings on the DTU training set (MVSNet preprocessing, 640x512 images, cams at 1/4):
# N=3 views, D=192 uniform planes over 425-935 mm, batch 1, RMSProp 1e-3 x0.9 every 10k steps.
# Point data.dtu_root at your copy (Rectified/, Depths/, Cameras/). Needs a GPU for reasonable speed.
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  max_steps: 100000
  val_check_interval: 5000
  check_val_every_n_epoch: null
  log_every_n_steps: 50
  logger:
    class_path: pytorch_lightning.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: dtu_gru
  callbacks:
  - class_path: pytorch_lightning.callbacks.ModelCheckpoint
    init_args:
      dirpath: runs/dtu_gru/checkpoints
      save_last: true
      every_n_train_steps: 1000
model:
  regularizer: gru
  inverse_depth: false
  bidirectional: true
  lr: 0.001
  lr_decay: 0.9
  lr_decay_steps: 10000
data:
  dtu_root: data/dtu_training/mvs_training/dtu
  dtu_train_scans:
  - 2
  - 6
  - 7
  - 8
  - 14
  - 16
  - 18
  - 19
  - 20
  - 22
  - 30
  - 31
  - 36
  - 39
  - 41
  - 42
  - 44
  - 45
  - 46
  - 47
  - 50
  - 51
  - 52
  - 53
  - 55
  - 57
  - 58
  - 60
  - 61
  - 63
  - 64
  - 65
  - 68
  - 69
  - 70
  - 71
  - 72
  - 74
  - 76
  - 83
  - 84
  - 85
  - 87
  - 88
  - 89
  - 90
  - 91
  - 92
  - 93
  - 94
  - 95
  - 96
  - 97
  - 98
  - 99
  - 100
  - 101
  - 102
  - 103
  - 104
  - 105
  - 107
  - 108
  - 109
  - 111
  - 112
  - 113
  - 115
  - 116
  - 119
  - 120
  - 121
  - 122
  - 123
  - 124
  - 125
  - 126
  - 127
  - 128
  dtu_val_scans:
  - 3
  - 5
  - 17
  - 21
  - 28
  - 35
  - 37
  - 38
  - 40
  - 43
  - 56
  - 59
  - 66
  - 67
  - 82
  - 86
  - 106
  - 117
  num_views: 3
  test_num_views: 5
  num_depth: 192
  inverse_depth: false
  random_light: true
  batch_size: 1
  num_workers: 4
