# A ViT-tiny/14 that learns on a laptop CPU in minutes (the demo and the tests' base config).
# 2 x 112 px global crops (8x8 patch grid) + 4 x 56 px local crops (4x4), batch 32, small heads.
student:
  arch: vit_tiny14       # 128 wide, 4 blocks, 2 heads
  ffn: mlp
  layerscale: 0.1        # not DINOv2's 1e-5, which stalls a short CPU run (docs/training.md, "the tiny recipe")
  drop_path: 0.0
  img_size: 112
dino:
  head_n_prototypes: 1024
  head_hidden_dim: 512
  head_bottleneck_dim: 128
  koleo_loss_weight: 1.0 # DINOv2's 0.1 is too weak at batch 32 (measured: docs/training.md, "the tiny recipe")
ibot:
  separate_head: true
  head_n_prototypes: 1024
  head_hidden_dim: 512
  head_bottleneck_dim: 128
centering: sinkhorn_knopp
teacher:
  momentum_teacher: 0.99
  final_momentum_teacher: 1.0
  warmup_teacher_temp: 0.04
  teacher_temp: 0.07
  warmup_teacher_temp_iters: 200
optim:
  iterations: 1000
  base_lr: 1.0e-3
  scaling_rule: none
  min_lr: 1.0e-5
  warmup_iters: 100
  weight_decay: 0.04
  weight_decay_end: 0.2
  layerwise_decay: 1.0
  freeze_last_layer_iters: 50
crops:
  n_global: 2
  global_size: 112
  global_scale: [0.32, 1.0]
  n_local: 4
  local_size: 56
  local_scale: [0.05, 0.32]
compute:
  precision: fp32
  strategy: auto
  device: auto
train:
  batch_size_global: 32
  num_workers: 0
  log_every: 10
  checkpoint_every: 250
  keep_checkpoints: 2
  knn_every: 250
  knn_batch_size: 128
