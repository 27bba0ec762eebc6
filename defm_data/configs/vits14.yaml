# A ViT-S/14 trained from scratch with the DINOv2 recipe (DINOv2 ssl_default_config), release-compatible layout
# (SwiGLU FFN, hidden 1024, as in DeFM's ViT-S). DeFM itself distilled its ViT-S from the ViT-L; this config is
# for users pretraining a small model directly on their own mixture.
student:
  arch: vit_small14
  ffn: swiglu
  n_registers: 0
  layerscale: 1.0e-5
  drop_path: 0.1
  img_size: 224
dino:
  head_n_prototypes: 65536
  head_hidden_dim: 2048
  head_bottleneck_dim: 256
ibot:
  separate_head: true
  head_n_prototypes: 65536
  head_hidden_dim: 2048
  head_bottleneck_dim: 256
centering: sinkhorn_knopp
teacher:
  momentum_teacher: 0.994
  final_momentum_teacher: 1.0
  warmup_teacher_temp_iters: 37500
optim:
  iterations: 125000
  base_lr: 0.004
  scaling_rule: sqrt_wrt_1024
  warmup_iters: 12500
  weight_decay: 0.04
  weight_decay_end: 0.4
  layerwise_decay: 0.9
crops:
  n_global: 2
  global_size: 224
  n_local: 8
  local_size: 98
compute:
  precision: bf16
  strategy: auto
train:
  batch_size_global: 1024
  checkpoint_every: 5000
  knn_every: 5000
