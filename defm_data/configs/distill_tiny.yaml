# Distil the tiny pretraining teacher (configs/tiny.yaml: ViT-tiny/14 at 112 px, an 8x8 patch grid) into four
# narrow students on a CPU. Everything not set here is defm_data.train.distill.DISTILL_DEFAULTS.
# Crop plan: teacher and ViT students 2 x 112 global + 4 x 56 local; CNN students 2 x 128 global (F/16 = 8x8, the
# teacher grid) + 4 x 64 local (56 * 16/14 = 64, already a multiple of 32).
teacher:
  path: ""                 # --teacher PATH: a pretraining run dir (heads included) or an export / release .pth
  heads: auto
  head_n_prototypes: 1024  # only for random teacher heads (an export without heads)
  head_hidden_dim: 512
  head_bottleneck_dim: 128
  warmup_teacher_temp: 0.04
  teacher_temp: 0.07
  warmup_teacher_temp_iters: 50
students:
  - {name: resnet18, width_mult: 0.25}
  - {name: regnet_y_400mf, width_mult: 0.25}
  - {name: efficientnet_b0, width_mult: 0.25}
  - {name: vit_s14, embed_dim: 96, depth: 4, num_heads: 2}   # a narrow ViT-S/14 (SwiGLU, as released)
student_head:
  hidden_dim: 512
  bottleneck_dim: 128
  nlayers: 3
dino:
  loss_weight: 1.0
  koleo_loss_weight: 0.1
ibot:
  loss_weight: 1.0
ema:
  momentum: 0.99
  final_momentum: 0.999
optim:
  iterations: 500
  base_lr: 1.0e-3
  scaling_rule: none
  min_lr: 1.0e-5
  warmup_iters: 50
  weight_decay: 0.04
  weight_decay_end: 0.2
  clip_grad: 3.0
  freeze_last_layer_iters: 10
crops:
  n_global: 2
  global_scale: [0.32, 1.0]
  n_local: 4
  local_scale: [0.05, 0.32]
  global_size: 0           # the teacher's img_size (112)
  local_size: 56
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
