"""The self-distillation meta-architecture: student, EMA teacher, and one training step's losses.

Batch contract (what ``defm_data.data.collate`` produces; :func:`synthetic_batch` builds the same thing)::

    global_crops  float32 (n_global·B, 3, G, G)   crop-major: all images' crop 0, then crop 1, ...
    local_crops   float32 (n_local·B, 3, L, L)
    masks         bool    (n_global·B, (G/p)²)    iBOT masks of the student's global crops
    mask_indices  int64   (M,)  flat indices of the True entries of ``masks`` (row-major)
    masks_weight  float32 (M,)  1 / (masked patches of that patch's image)
    n_masked_patches int  (= M),  upperbound int,  n_global / n_local ints,  labels / sources / keys (unused here)

Objective (DINOv2's ``SSLMetaArch``, reimplemented), with ``T = n_local·n_global + n_global·(n_global − 1)``
loss terms (18 for 2 + 8 crops)::

    dino_local  = Σ_{local l} Σ_{global g} CE(s_l, t_g) / T
    dino_global = Σ_{global i} Σ_{global j ≠ i} CE(s_i', t_j) / T     (s' = masked student view)
    koleo       = w_koleo · Σ_{global g} KoLeo(student backbone cls of crop g)
    ibot        = iBOT CE on masked patches, weighted by masks_weight, ÷ (n_global·B)
    loss        = w_dino · (dino_local + dino_global) + koleo + w_ibot · ibot

For two global crops ``dino_global`` is exactly DINOv2's "CE(student, swapped teacher) averaged over the 2B rows,
× 2 (loss_scales), ÷ 18": the mean over 2B rows × 2 is the sum of the two per-crop means, crop 0 against the
teacher's crop 1 and crop 1 against crop 0. The teacher sees the unmasked global crops only; its targets are
Sinkhorn-Knopp assignments (or a centred softmax) at the scheduled teacher temperature; CE uses τ_s = 0.1.
"""
from __future__ import annotations

import contextlib
from typing import Any, Iterator, Mapping

import torch
from torch import nn

from ..loss import DINOLoss, KoLeoLoss, TeacherCentering, iBOTPatchLoss
from ..loss.sinkhorn import all_reduce_
from ..models.checkpoints import pretrain_vit_config as backbone_config
from ..models.heads import DINOHead
from ..models.vit import DinoVisionTransformer, build_vit
from .distributed import autocast_context
from .step import clip_parts, drop_last_layer_gradients

BATCH_KEYS = ("global_crops", "local_crops", "masks", "mask_indices", "masks_weight", "n_masked_patches")


class SSLModel(nn.Module):
    """Backbone + DINO head + iBOT head (``ibot_head`` is None when the DINO head is shared)."""

    def __init__(self, backbone: DinoVisionTransformer, dino_head: DINOHead, ibot_head: DINOHead | None):
        super().__init__()
        self.backbone = backbone
        self.dino_head = dino_head
        self.ibot_head = ibot_head

    def embedder(self) -> nn.Module:
        return _ClsEmbedder(self)

    @property
    def patch_head(self) -> DINOHead:
        return self.ibot_head if self.ibot_head is not None else self.dino_head

    def forward(self, global_crops: torch.Tensor, local_crops: torch.Tensor | None = None,
                masks: torch.Tensor | None = None, mask_indices: torch.Tensor | None = None,
                embed_only: bool = False) -> dict[str, torch.Tensor]:
        """One pass for the whole step (so DDP sees exactly one forward per backward).

        ``embed_only``: just the backbone cls embedding (the kNN monitor; under FSDP every forward has to enter
        through this root module).
        """
        g = self.backbone.forward_features(global_crops, masks)
        cls = g["x_norm_clstoken"]
        if embed_only:
            return {"global_cls": cls.clone()}
        # a copy, not a view of the token tensor (FSDP2 warns about views returned from a wrapped module)
        out = {"global_cls": cls.clone(), "global_cls_logits": self.dino_head(cls)}
        if local_crops is not None and local_crops.shape[0] > 0:
            cls = self.backbone.forward_features(local_crops)["x_norm_clstoken"]
            out["local_cls_logits"] = self.dino_head(cls)
        if mask_indices is not None:
            patches = g["x_norm_patchtokens"].flatten(0, 1).index_select(0, mask_indices)
            out["masked_patch_logits"] = self.patch_head(patches)  # runs even when empty: every parameter is used
        return out


class _ClsEmbedder(nn.Module):
    """``x → backbone cls`` through the SSLModel's own forward."""

    def __init__(self, model: SSLModel):
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model(x, embed_only=True)["global_cls"]


def _head(cfg: Mapping[str, Any], section: str, in_dim: int) -> DINOHead:
    h = cfg[section]
    return DINOHead(in_dim, int(h["head_n_prototypes"]), nlayers=int(h["head_nlayers"]),
                    hidden_dim=int(h["head_hidden_dim"]), bottleneck_dim=int(h["head_bottleneck_dim"]))


def build_ssl_model(cfg: Mapping[str, Any], *, drop_path: float | None = None) -> SSLModel:
    backbone = build_vit(backbone_config(cfg, drop_path=drop_path))
    dino = _head(cfg, "dino", backbone.embed_dim)
    ibot = _head(cfg, "ibot", backbone.embed_dim) if cfg["ibot"]["separate_head"] else None
    return SSLModel(backbone, dino, ibot)


class SSLMetaArch:
    """Student (trained), teacher (EMA of the student, no grad) and the losses' state (the centres)."""

    def __init__(self, cfg: Mapping[str, Any], device: torch.device | str = "cpu", precision: str | None = None):
        self.cfg = cfg
        self.device = torch.device(device)
        self.precision = precision or cfg["compute"]["precision"]
        self.n_global = int(cfg["crops"]["n_global"])
        self.n_local = int(cfg["crops"]["n_local"])
        self.student = build_ssl_model(cfg).to(self.device)
        self.teacher = build_ssl_model(cfg, drop_path=0.0).to(self.device)  # the teacher never drops paths
        self.teacher.load_state_dict(self.student.state_dict())
        self.teacher.requires_grad_(False)
        self.teacher.eval()
        self.student.train()
        mode, mom, iters = cfg["centering"], float(cfg["center_momentum"]), int(cfg["sinkhorn_iterations"])
        self.dino_centering = TeacherCentering(int(cfg["dino"]["head_n_prototypes"]), mode, mom, iters).to(self.device)
        k_ibot = int(cfg["ibot" if cfg["ibot"]["separate_head"] else "dino"]["head_n_prototypes"])
        self.ibot_centering = TeacherCentering(k_ibot, mode, mom, iters).to(self.device)
        st = float(cfg["student_temp"])
        self.dino_loss = DINOLoss(st)
        self.ibot_loss = iBOTPatchLoss(st)
        self.koleo_loss = KoLeoLoss()
        self.student_forward: nn.Module = self.student  # replaced by the DDP wrapper
        self.strategy = "none"
        self._ema_pairs: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None

    # -- distribution --------------------------------------------------------------------------------------
    def wrap(self, strategy: str) -> None:
        """``none`` | ``ddp`` | ``fsdp`` (FSDP2 ``fully_shard`` of every block and head, student and teacher)."""
        self.strategy = strategy
        if strategy == "ddp":
            from torch.nn.parallel import DistributedDataParallel as DDP

            ids = [self.device.index] if self.device.type == "cuda" else None
            self.student_forward = DDP(self.student, device_ids=ids, broadcast_buffers=False)
            # DDP broadcast rank 0's student; make every teacher an exact copy of it again
            with torch.no_grad():
                for t, s in zip(self.teacher.parameters(), self.student.parameters()):
                    t.copy_(s)
        elif strategy == "fsdp":
            from torch.distributed.fsdp import fully_shard

            # the backbone's own tensors (embeddings, final norm) belong to the root unit: every forward enters
            # through SSLModel.forward, which calls backbone.forward_features (not hooked by FSDP)
            for model in (self.student, self.teacher):
                for blk in model.backbone.blocks:
                    fully_shard(blk)
                for head in (model.dino_head, model.ibot_head):
                    if head is not None:
                        fully_shard(head)
                # the teacher never runs backward: reshard it after forward, so the EMA sees sharded params
                fully_shard(model, reshard_after_forward=True)
            self.student_forward = self.student
        elif strategy != "none":
            raise ValueError(f"unknown strategy {strategy!r}; expected none, ddp or fsdp")
        self._ema_pairs = None

    # -- step ----------------------------------------------------------------------------------------------
    def autocast(self) -> contextlib.AbstractContextManager:
        return autocast_context(self.device, self.precision)

    def _to_device(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        missing = [k for k in BATCH_KEYS if k not in batch]
        if missing:
            raise KeyError(f"training batch lacks {missing} (see defm_data.train.meta_arch for the batch contract)")
        nb = self.device.type == "cuda"
        out = {k: batch[k].to(self.device, non_blocking=nb) for k in BATCH_KEYS[:5]}
        m = int(batch["n_masked_patches"])
        if out["mask_indices"].numel() != m or out["masks_weight"].numel() != m:
            raise ValueError(f"batch: n_masked_patches={m} but mask_indices has {out['mask_indices'].numel()} and "
                             f"masks_weight {out['masks_weight'].numel()} entries")
        ng, nl = int(batch.get("n_global", self.n_global)), int(batch.get("n_local", self.n_local))
        if (ng, nl) != (self.n_global, self.n_local):
            raise ValueError(f"batch has {ng} global + {nl} local crops, the config {self.n_global} + {self.n_local}")
        if out["global_crops"].shape[0] % ng or out["masks"].shape[0] != out["global_crops"].shape[0]:
            raise ValueError(f"batch: {out['global_crops'].shape[0]} global crops / {out['masks'].shape[0]} mask "
                             f"rows do not fit {ng} crops per image")
        out["n_masked_patches"] = m
        return out

    def teacher_targets(self, b: Mapping[str, Any], teacher_temp: float) -> tuple[torch.Tensor, torch.Tensor]:
        """(n_global·B, K) cls targets and (M, K) masked-patch targets from the unmasked global crops."""
        with torch.no_grad():
            with self.autocast():
                t = self.teacher(b["global_crops"], mask_indices=b["mask_indices"])
            cls_logits, patch_logits = t["global_cls_logits"].float(), t["masked_patch_logits"].float()
            cls_t = self.dino_centering(cls_logits, teacher_temp)
            # iBOT's "batch" is the global number of masked patches (it differs between ranks)
            n_masked = all_reduce_(torch.tensor([float(b["n_masked_patches"])], device=self.device))
            patch_t = self.ibot_centering(patch_logits, teacher_temp, n_samples=n_masked)
        return cls_t, patch_t

    def losses(self, b: Mapping[str, Any], teacher_temp: float) -> dict[str, torch.Tensor]:
        ng, nl = self.n_global, self.n_local
        cls_t, patch_t = self.teacher_targets(b, teacher_temp)
        with self.autocast():
            s = self.student_forward(b["global_crops"], b["local_crops"] if nl else None, b["masks"], b["mask_indices"])
        n_terms = nl * ng + ng * (ng - 1)
        teacher_crops = cls_t.chunk(ng)
        zero = cls_t.new_zeros(())
        dino_local = (self.dino_loss(s["local_cls_logits"].float().chunk(nl), teacher_crops) / n_terms
                      if nl else zero)
        dino_global = (self.dino_loss(s["global_cls_logits"].float().chunk(ng), teacher_crops, skip_same_crop=True)
                       / n_terms if ng > 1 else zero)
        koleo_w = float(self.cfg["dino"]["koleo_loss_weight"])
        koleo = (koleo_w * sum(self.koleo_loss(c) for c in s["global_cls"].float().chunk(ng))
                 if koleo_w > 0 else zero)
        ibot = self.ibot_loss(s["masked_patch_logits"].float(), patch_t, b["masks_weight"],
                              n_images=b["masks"].shape[0])
        w_dino, w_ibot = float(self.cfg["dino"]["loss_weight"]), float(self.cfg["ibot"]["loss_weight"])
        total = w_dino * (dino_local + dino_global) + koleo + w_ibot * ibot
        return {"loss": total, "dino_local_crops_loss": dino_local, "dino_global_crops_loss": dino_global,
                "koleo_loss": koleo, "ibot_loss": ibot}

    def forward_backward(self, batch: Mapping[str, Any], teacher_temp: float,
                         scaler: torch.amp.GradScaler | None = None) -> dict[str, torch.Tensor]:
        """Teacher targets, student forward, losses, backward. Returns the (detached) loss terms."""
        b = self._to_device(batch)
        out = self.losses(b, teacher_temp)
        loss = out["loss"]
        (scaler.scale(loss) if scaler is not None and scaler.is_enabled() else loss).backward()
        return {k: v.detach() for k, v in out.items()}

    # -- after backward ------------------------------------------------------------------------------------
    def student_parts(self) -> dict[str, nn.Module]:
        parts = {"backbone": self.student.backbone, "dino_head": self.student.dino_head}
        if self.student.ibot_head is not None:
            parts["ibot_head"] = self.student.ibot_head
        return parts

    def cancel_last_layer_gradients(self) -> None:
        """While the last layer is frozen its gradients are dropped (AdamW then skips it entirely)."""
        drop_last_layer_gradients(self.student)

    def clip_gradients(self, max_norm: float) -> dict[str, torch.Tensor]:
        """Clip each student part separately (DINOv2); returns the pre-clip norms."""
        return clip_parts(self.student_parts(), max_norm)

    @torch.no_grad()
    def update_teacher(self, momentum: float) -> None:
        """teacher ← m · teacher + (1 − m) · student, over the student's trainable parameters."""
        if self._ema_pairs is None:
            tp = dict(self.teacher.named_parameters())
            pairs = [(tp[n], p) for n, p in self.student.named_parameters() if p.requires_grad]
            self._ema_pairs = ([t for t, _ in pairs], [s for _, s in pairs])
        t_list, s_list = self._ema_pairs
        torch._foreach_mul_(t_list, momentum)
        torch._foreach_add_(t_list, s_list, alpha=1.0 - momentum)

    # -- state ---------------------------------------------------------------------------------------------
    def named_trainable(self) -> Iterator[tuple[str, nn.Parameter]]:
        return ((n, p) for n, p in self.student.named_parameters() if p.requires_grad)

    def centering_state(self) -> dict[str, torch.Tensor]:
        return {"dino_center": self.dino_centering.center.detach().cpu().clone(),
                "ibot_center": self.ibot_centering.center.detach().cpu().clone()}

    def load_centering_state(self, state: Mapping[str, torch.Tensor]) -> None:
        self.dino_centering.center.copy_(state["dino_center"])
        self.ibot_centering.center.copy_(state["ibot_center"])


# ---------------------------------------------------------------------------------------------------------
# synthetic batches (tests, benchmarks): the same contract as the real collate, random content

def finalize_masks(masks: torch.Tensor) -> dict[str, Any]:
    """The derived mask fields of a batch from the (n_global·B, N) bool masks."""
    masks = masks.bool()
    mask_indices = masks.flatten().nonzero().flatten()
    per_image = masks.sum(-1).clamp(min=1).float()
    masks_weight = (1.0 / per_image).unsqueeze(-1).expand_as(masks)[masks]
    return {"masks": masks, "mask_indices": mask_indices, "masks_weight": masks_weight,
            "n_masked_patches": int(mask_indices.numel()),
            "upperbound": int(masks.sum(-1).max().item()) * masks.shape[0]}


def random_masks(n_images: int, n_patches: int, *, probability: float = 0.5, ratio: tuple[float, float] = (0.1, 0.5),
                 generator: torch.Generator | None = None) -> torch.Tensor:
    """``int(n_images·probability)`` rows masked with stratified ratios in ``ratio`` (random patch subsets, not
    the collate's blockwise masks), the rest unmasked, rows shuffled."""
    n_masked = int(n_images * probability)
    lo, hi = ratio
    edges = torch.linspace(lo, hi, n_masked + 1)
    masks = torch.zeros(n_images, n_patches, dtype=torch.bool)
    for i in range(n_masked):
        r = float(edges[i] + (edges[i + 1] - edges[i]) * torch.rand((), generator=generator))
        k = max(1, int(round(r * n_patches)))
        masks[i, torch.randperm(n_patches, generator=generator)[:k]] = True
    return masks[torch.randperm(n_images, generator=generator)]


def synthetic_batch(cfg: Mapping[str, Any], batch_size: int, *, generator: torch.Generator | None = None,
                    num_classes: int = 10) -> dict[str, Any]:
    """A batch in the collate contract with random crops and masks (for benchmarks and tests)."""
    c, p = cfg["crops"], int(cfg["student"]["patch_size"])
    ng, nl, g, l = int(c["n_global"]), int(c["n_local"]), int(c["global_size"]), int(c["local_size"])
    out: dict[str, Any] = {
        "global_crops": torch.randn(ng * batch_size, 3, g, g, generator=generator),
        "local_crops": torch.randn(nl * batch_size, 3, l, l, generator=generator),
    }
    masks = random_masks(ng * batch_size, (g // p) ** 2, probability=float(cfg["ibot"]["mask_sample_probability"]),
                         ratio=tuple(cfg["ibot"]["mask_ratio_min_max"]), generator=generator)
    out.update(finalize_masks(masks))
    out.update({"labels": torch.randint(0, num_classes, (batch_size,), generator=generator),
                "sources": ["synthetic"] * batch_size, "keys": [f"{i:06d}" for i in range(batch_size)],
                "n_global": ng, "n_local": nl})
    return out
