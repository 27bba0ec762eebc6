# DeFM's distillation run (paper Sec. "Distillations"): the frozen DeFM-L/14 teacher into a ViT-S/14 and the
# CNN+BiFPN students in one multi-student loop, 200k iterations, batch 2048, lr 1e-3 per student, the pretraining
# crop strategy with 256 px global crops for the CNNs. What the paper does not state follows the pretraining recipe
# (configs/vitl14.yaml) and DINOv3's multi-distillation (Sinkhorn-Knopp, separate heads as wide as the teacher's,
# students never masked); those choices are marked "(ours)".
teacher:
  path: ""                   # --teacher: our pretraining run (heads included) or defm_vit_l14.pth (+ teacher.model)
  model: ""                  # defm_vit_l14 for a released .pth whose file name differs
  heads: auto                # a released backbone has no heads: frozen random heads of this shape (ours)
  head_n_prototypes: 131072
  head_hidden_dim: 2048
  head_bottleneck_dim: 384
  head_nlayers: 3
  warmup_teacher_temp: 0.04  # DINOv2 schedule (ours for distillation)
  teacher_temp: 0.07
  warmup_teacher_temp_iters: 37500
# The released students (hubconf.py). Every student runs on every rank; pick fewer with --students a,b,c.
students: [vit_s14, resnet18, resnet34, resnet50, regnet_y_400mf, regnet_y_800mf, regnet_y_1_6gf,
           efficientnet_b0, efficientnet_b2, efficientnet_b4, efficientnet_b6]
student_head:
  hidden_dim: 2048
  bottleneck_dim: 384
  nlayers: 3
dino:
  loss_weight: 1.0
  koleo_loss_weight: 0.1     # (ours: as in pretraining; DINOv3 keeps KoLeo in multi-distillation)
  same_view_global: false
ibot:
  loss_weight: 1.0
  patch_fraction: 1.0        # paper: every patch of both global crops (lower it if the 131072-wide logits OOM)
ema:
  momentum: 0.999            # (ours) constant EMA of each student = the exported model
  final_momentum: 0.999
optim:
  iterations: 200000         # paper
  base_lr: 1.0e-3            # paper: per student, read as the peak lr
  scaling_rule: none
  min_lr: 1.0e-6
  warmup_iters: 10000        # (ours)
  weight_decay: 0.04         # (ours: the pretraining schedule)
  weight_decay_end: 0.2
  layerwise_decay: 1.0
  patch_embed_lr_mult: 0.2
  clip_grad: 3.0
  freeze_last_layer_iters: 1250
crops:
  n_global: 2
  global_scale: [0.32, 1.0]
  n_local: 8
  local_scale: [0.05, 0.32]
  global_size: 0             # the teacher's 224 (16x16 grid)
  local_size: 98
  cnn_global_size: 0         # 16 x 16 = 256 (paper)
  cnn_local_size: 0          # 98 * 16/14 = 112 -> 128 (nearest multiple of 32 the BiFPN accepts; ours)
compute:
  precision: fp16
  strategy: auto             # DDP over ranks
train:
  batch_size_global: 2048    # paper (64 GPUs x 32)
  num_workers: 8
  log_every: 10
  checkpoint_every: 5000
  keep_checkpoints: 3
  knn_every: 10000
