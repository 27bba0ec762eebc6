"""Distillation students: each an encoder with its own DINO head (on the pooled / cls feature) and iBOT head (on the
F/16 map / patch tokens), both as wide as the teacher's prototypes, its own AdamW, lr / wd schedules, fp16 scaler,
and an EMA of its encoder, which is the exported model."""
from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ...models.encoder import model_kind
from ...models.heads import DINOHead
from ...models.registry import get_model
from ...models.students import CNNStudent, create_student, student_outputs
from ...stream.plan import derive
from ..config import ConfigError
from ..param_groups import apply_schedules, param_groups
from ..schedules import Schedules, build_schedules
from ..step import finish_step
from .config import StudentSpec
from .crops import CropPlan
from .losses import DistillLosses
from .teacher import FrozenTeacher


class DistillStudent(nn.Module):
    """Encoder + DINO head (global feature) + iBOT head (F/16 map / patch tokens), one forward per step."""

    def __init__(self, backbone: nn.Module, dino_head: DINOHead, ibot_head: DINOHead, *, global_size: int,
                 local_size: int, target_grid: int):
        super().__init__()
        self.backbone = backbone
        self.dino_head = dino_head
        self.ibot_head = ibot_head
        self.kind = model_kind(backbone)
        self.global_size, self.local_size, self.target_grid = int(global_size), int(local_size), int(target_grid)

    def forward(self, global_crops: Tensor, local_crops: Tensor | None = None,
                patch_index: Tensor | None = None) -> dict[str, Tensor]:
        g = student_outputs(self.backbone, global_crops)
        dense = g["dense"]["p4"]
        n = self.target_grid
        if dense.shape[-2:] != (n, n):  # align with the teacher's patch grid
            dense = F.interpolate(dense, size=(n, n), mode="bilinear", align_corners=False,
                                  antialias=dense.shape[-1] > n)
        tokens = dense.flatten(2).transpose(1, 2).flatten(0, 1)  # (N·P, D'), image-major, row-major patches
        if patch_index is not None:
            tokens = tokens.index_select(0, patch_index)
        out = {"global": g["global"], "global_logits": self.dino_head(g["global"]),
               "patch_logits": self.ibot_head(tokens)}
        if local_crops is not None and local_crops.shape[0] > 0:
            out["local_logits"] = self.dino_head(self.global_feature(local_crops))
        return out

    def global_feature(self, x: Tensor) -> Tensor:
        """The pooled / cls feature alone (local crops feed only the DINO loss: a CNN skips its BiFPN)."""
        if isinstance(self.backbone, CNNStudent):
            return self.backbone.forward_no_bifpn(x)["global"]
        return self.backbone.forward_features(x)["x_norm_clstoken"]


def _student_seed(seed: int, sid: str) -> int:
    return derive(seed, "distill-student", sid) % (2**63)


def student_kind(spec: StudentSpec) -> str:
    return get_model(spec.name).kind


def build_student(spec: StudentSpec, cfg: Mapping[str, Any], teacher: FrozenTeacher, plan: CropPlan,
                  seed: int) -> DistillStudent:
    """The student ``spec`` with heads as wide as the teacher's, initialised from its own seed (so adding or
    removing another student changes nothing here)."""
    h = cfg["student_head"]
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(_student_seed(seed, spec.id))
        opts = dict(spec.options)
        if student_kind(spec) == "vit":
            opts.setdefault("img_size", plan.vit_global)  # the pos-embed grid at the global crop size
        try:
            enc = create_student(spec.name, **opts)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"student {spec.id!r} ({spec.name}): bad options {opts}: {e}") from e
        kind = model_kind(enc)
        gdim = enc.embed_dim
        ddim = enc.dense_dim if kind == "cnn" else enc.embed_dim

        def head(in_dim: int, k: int) -> DINOHead:
            return DINOHead(in_dim, k, nlayers=int(h["nlayers"]), hidden_dim=int(h["hidden_dim"]),
                            bottleneck_dim=int(h["bottleneck_dim"]))

        dino = head(gdim, teacher.dino_head.out_dim)
        ibot = head(ddim, teacher.ibot_head.out_dim)
    gs, ls = plan.sizes(kind)
    return DistillStudent(enc, dino, ibot, global_size=gs, local_size=ls, target_grid=plan.teacher_grid)


def student_param_groups(student: DistillStudent, o: Mapping[str, Any]) -> list[dict[str, Any]]:
    """lr multipliers as in pretraining (layer-wise decay over ViT blocks, patch-embed lr) and no weight decay on
    1-D tensors (biases, every norm incl. the CNNs' GroupNorms named ``bn*``, LayerScale, BiFPN fusion weights)."""
    n_layers = len(student.backbone.blocks) if student.kind == "vit" else 0
    return param_groups(student.named_parameters(), num_layers=n_layers, layerwise_decay=float(o["layerwise_decay"]),
                        patch_embed_lr_mult=float(o["patch_embed_lr_mult"]), decay_1d=False)


def student_schedules(cfg: Mapping[str, Any], optim: Mapping[str, Any]) -> Schedules:
    t, e = cfg["teacher"], cfg["ema"]
    return build_schedules({
        "optim": optim, "train": {"batch_size_global": cfg["train"]["batch_size_global"]},
        "teacher": {"momentum_teacher": e["momentum"], "final_momentum_teacher": e["final_momentum"],
                    "warmup_teacher_temp": t["warmup_teacher_temp"], "teacher_temp": t["teacher_temp"],
                    "warmup_teacher_temp_iters": t["warmup_teacher_temp_iters"]}})


@dataclass
class StudentRun:
    """One student's training state: its model (and DDP wrapper), EMA, optimiser, scaler and schedules."""

    spec: StudentSpec
    model: DistillStudent
    forward: nn.Module
    ema: nn.Module
    opt: torch.optim.Optimizer
    scaler: Any
    schedules: Schedules
    optim: dict[str, Any]
    pairs: tuple[list[Tensor], list[Tensor]] | None = None
    knn: list[dict[str, Any]] = field(default_factory=list)
    last: dict[str, float] = field(default_factory=dict)

    @torch.no_grad()
    def update_ema(self, m: float) -> None:
        if self.pairs is None:
            sp = dict(self.model.backbone.named_parameters())
            names = [n for n, _ in self.ema.named_parameters()]
            self.pairs = ([dict(self.ema.named_parameters())[n] for n in names], [sp[n] for n in names])
        e, s = self.pairs
        torch._foreach_mul_(e, m)
        torch._foreach_add_(e, s, alpha=1.0 - m)
        for eb, sb in zip(self.ema.buffers(), self.model.backbone.buffers()):
            eb.copy_(sb)

    def parts(self) -> dict[str, nn.Module]:
        return {"backbone": self.model.backbone, "dino_head": self.model.dino_head, "ibot_head": self.model.ibot_head}

    def step(self, it: int, global_crops: Tensor, local_crops: Tensor | None, patch_index: Tensor | None,
             cls_t: Tensor, patch_t: Tensor, losses: DistillLosses,
             autocast: Callable[[], contextlib.AbstractContextManager]) -> tuple[dict[str, Tensor], dict[str, float]]:
        """One optimiser step of this student on the shared targets (DINOv2 order); returns (losses and grad norms
        detached, the schedule values used)."""
        sch = self.schedules.at(it)
        apply_schedules(self.opt, sch["lr"], sch["wd"], sch["last_layer_lr"])
        self.opt.zero_grad(set_to_none=True)
        with autocast():
            out = self.forward(global_crops, local_crops, patch_index)
        vals = losses(out, cls_t, patch_t)
        loss = vals["loss"]
        (self.scaler.scale(loss) if self.scaler is not None else loss).backward()
        frozen = it < int(self.optim["freeze_last_layer_iters"])  # the prototypes stay put at the start
        norms = finish_step(self.opt, self.scaler, frozen=self.model if frozen else None, parts=self.parts(),
                            clip=float(self.optim["clip_grad"]))
        self.update_ema(sch["momentum"])
        return {k: v.detach() for k, v in {**vals, **norms}.items()}, sch
