# DeFM's ViT-L/14 pretraining run (paper Sec. IV "Implementation Details"); everything the paper does not state
# follows DINOv2's train/vitl14.yaml, which the DeFM release's model YAML mirrors.
# 625k iterations x 3072 images = 1.92 B samples (about 32 passes over the 60.4 M-image mixture).
student:
  arch: vit_large14
  ffn: swiglu            # release: ffn_layer swiglufused, hidden 2736 (keys mlp.w12 / mlp.w3)
  n_registers: 0
  layerscale: 1.0e-5
  drop_path: 0.4
  img_size: 224          # 16x16 positional grid (the release's global_crops_size)
dino:
  head_n_prototypes: 131072
  head_hidden_dim: 2048
  head_bottleneck_dim: 384
  koleo_loss_weight: 0.1
ibot:
  separate_head: true    # paper: "separate MLP projection heads for DINO and iBOT"
  head_n_prototypes: 131072
  head_hidden_dim: 2048
  head_bottleneck_dim: 384
  mask_sample_probability: 0.5
  mask_ratio_min_max: [0.1, 0.5]
centering: sinkhorn_knopp
teacher:
  momentum_teacher: 0.994
  final_momentum_teacher: 1.0
  warmup_teacher_temp: 0.04
  teacher_temp: 0.07
  warmup_teacher_temp_iters: 37500
optim:
  iterations: 625000
  # The paper states the learning rate as 1.5e-4 and is read here as the peak lr. If DeFM kept DINOv2's
  # sqrt_wrt_1024 rule on top of it, set optim.scaling_rule=sqrt_wrt_1024 (peak 2.6e-4 at batch 3072).
  base_lr: 1.5e-4
  scaling_rule: none
  min_lr: 1.0e-6
  warmup_iters: 100000
  weight_decay: 0.04
  weight_decay_end: 0.2
  layerwise_decay: 1.0
  patch_embed_lr_mult: 0.2
  clip_grad: 3.0
  freeze_last_layer_iters: 1250
crops:
  n_global: 2
  global_size: 224
  global_scale: [0.32, 1.0]
  n_local: 8
  local_size: 98
  local_scale: [0.05, 0.32]
compute:
  precision: fp16        # paper: "all training is performed in float16"
  strategy: fsdp
train:
  batch_size_global: 3072   # 96 GPUs x 32
  num_workers: 8
  log_every: 10
  checkpoint_every: 5000
  keep_checkpoints: 3
  knn_every: 10000
