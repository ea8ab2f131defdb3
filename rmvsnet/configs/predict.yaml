# Depth maps of every reference view of a scene with the shipped R-MVSNet weights, the views sharded
# across processes (DDP) and each written exactly once, in `rmvsnet depth`'s layout (OUT/depths/,
# OUT/cams/; no refinement), so `rmvsnet reconstruct` can fuse them. A re-run skips complete views.
#   rmvsnet predict --config predict --data.predict_scene SCENE --data.predict_out OUT \
#       --trainer.devices 2 --trainer.strategy ddp
# One process per GPU: --trainer.accelerator gpu --trainer.devices 4 --trainer.strategy ddp.
# Trained weights: --model.init_weights runs/synthetic_gru/checkpoints/last.ckpt (or --ckpt_path).
# Each rank logs the views it wrote in OUT/logs/predict_rank{r}.txt; the config goes to
# OUT/logs/predict_config.yaml.
trainer:
  accelerator: cpu
  devices: 1
  strategy: auto
  # required with several processes: the data module shards the views itself, without padding
  use_distributed_sampler: false
  logger: false
  enable_checkpointing: false
  enable_model_summary: false
  callbacks:
  - class_path: rmvsnet.lightning.predict.DepthPredictionWriter
    init_args:
      output_dir: null  # null: --data.predict_out
return_predictions: false
model:
  regularizer: gru
  init_weights: shipped  # rmvsnet/weights/rmvsnet_gru.pt
  predict_chunk: 4  # depth planes per streaming step
  predict_tile: null  # tile size in pixels for large images (or predict_max_memory_gb)
  predict_max_memory_gb: null
data:
  predict_scene: null  # --data.predict_scene SCENE (images/, cams/, pair.txt; or BlendedMVS)
  predict_out: null  # --data.predict_out OUT
  predict_views: null  # reference view ids; null: all
  predict_num_depth: null  # D; null: DEPTH_NUM of each cam file, else the resolution formula
  predict_auto_depth: false
  predict_inverse_depth: true
  test_num_views: 5  # views per reference, itself included
  scale: 1.0
  num_workers: 0
