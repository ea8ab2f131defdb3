# Lab run (issue #15, thirteenth session): from the lr 5e-5 run's best checkpoint (step 700 from the shipped
# weights, before their calibration), lr 1e-4 with more low-texture and wide-range scenes (the two families
# below the aim for every model): family_weights lowtex 3, wide 2, the other kinds 1.
#   NICE=5 scripts/train_background.sh training/finetune_gru_lowwide/config.yaml finetune_gru_lowwide 1
# Fine-tune the shipped GRU weights at the test regime on scenes generated on the fly (issue #15).
#   rmvsnet fit --config rmvsnet/configs/finetune_gru.yaml                       # start from the shipped weights
#   rmvsnet fit --config rmvsnet/configs/finetune_gru.yaml --ckpt_path runs/finetune_gru_lowwide/checkpoints/last.ckpt
# scripts/train_background.sh runs this niced in the background and resumes from training/finetune_gru/last.ckpt.
# Test regime: whole 320x256 images (80x64 feature maps), D = 128 inverse planes, N = 3, both sweep directions;
# a fresh scene every 4 samples (seeds 0-39999), so no scene repeats. Validation: tuning seeds 40000+ at
# 320x256, D = 128, 5 views (never the benchmark's held-out seeds >= 50000).
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  max_steps: 100000
  val_check_interval: 100
  check_val_every_n_epoch: null
  limit_val_batches: 1.0
  log_every_n_steps: 5
  gradient_clip_val: 5.0
  num_sanity_val_steps: 0
  logger:
    class_path: pytorch_lightning.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: finetune_gru_lowwide
  callbacks:
  - class_path: pytorch_lightning.callbacks.ModelCheckpoint  # last.ckpt every 20 steps, for resuming
    init_args:
      dirpath: runs/finetune_gru_lowwide/checkpoints
      filename: latest-{step}
      save_last: true
      every_n_train_steps: 20
      save_top_k: 1
  - class_path: pytorch_lightning.callbacks.ModelCheckpoint  # the best validation so far
    init_args:
      dirpath: runs/finetune_gru_lowwide/checkpoints
      filename: best-{step}
      monitor: val/within_1pct_range
      mode: max
      save_top_k: 1
  - class_path: pytorch_lightning.callbacks.LearningRateMonitor
    init_args:
      logging_interval: step
model:
  regularizer: gru
  inverse_depth: true
  bidirectional: true
  lr: 0.0001
  lr_decay: 0.9
  lr_decay_steps: 10000
  init_weights: training/finetune_gru_lr5e5/best.ckpt
data:
  synthetic_dir: data/synthetic
  synthetic_stream:
    size: [320, 256]
    samples_per_scene: 4
    seed_low: 0
    seed_high: 40000
    family_weights: {lowtex: 3.0, wide: 2.0}
  synthetic_val:  # one tuning scene per benchmark family, every view a batch (25 batches)
  - {seed: 40010, kind: objects, views: 5, size: [320, 256], gt_points: 5000}
  - {seed: 40011, kind: walk, views: 5, size: [320, 256], gt_points: 5000}
  - {seed: 40012, kind: wide, views: 5, size: [320, 256], gt_points: 5000}
  - {seed: 40013, kind: lowtex, views: 5, size: [320, 256], gt_points: 5000}
  - {seed: 40014, kind: repeat, views: 5, size: [320, 256], gt_points: 5000}
  num_views: 3
  test_num_views: 5
  num_depth: 128
  test_num_depth: 128
  inverse_depth: true
  batch_size: 1
  num_workers: 1
