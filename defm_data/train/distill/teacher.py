"""The frozen distillation teacher: a ViT with its DINO and iBOT heads (from our pretraining run, which has them,
or seeded random frozen heads for a backbone export or a released ``.pth``), run once per batch; its logits become
Sinkhorn-Knopp targets shared by every student."""
from __future__ import annotations

import contextlib
import warnings
from typing import Any, Callable, Mapping

import torch
from torch import Tensor, nn

from ...loss import sinkhorn_knopp
from ...models.heads import DINOHead
from ...models.loading import load_teacher_parts
from ...models.vit import DinoVisionTransformer
from ..config import ConfigError


class FrozenTeacher(nn.Module):
    """A frozen ViT with its DINO and iBOT heads; ``forward`` counts its calls (``forward_count``)."""

    def __init__(self, backbone: DinoVisionTransformer, dino_head: DINOHead, ibot_head: DINOHead | None = None, *,
                 preset: str = "defm", source: str = "", heads_origin: str = "checkpoint"):
        super().__init__()
        self.backbone = backbone
        self.dino_head = dino_head
        self.ibot_head = ibot_head if ibot_head is not None else dino_head  # shared head (DINOv2 default)
        self.preset = preset
        self.source = source
        self.heads_origin = heads_origin
        self.forward_count = 0
        self.requires_grad_(False)
        self.eval()

    @property
    def img_size(self) -> int:
        return int(self.backbone.cfg.img_size)

    @property
    def patch_size(self) -> int:
        return int(self.backbone.patch_size)

    def train(self, mode: bool = True) -> "FrozenTeacher":
        return super().train(False)  # always eval: never drop paths

    @torch.no_grad()
    def forward(self, global_crops: Tensor, patch_index: Tensor | None = None) -> dict[str, Tensor]:
        """(N, 3, T, T) → cls logits (N, K_dino) and patch logits (N·P, K_ibot), rows image-major (only the rows
        ``patch_index`` of the flattened (N·P) patches when given)."""
        self.forward_count += 1
        f = self.backbone.forward_features(global_crops)
        patches = f["x_norm_patchtokens"].flatten(0, 1)
        if patch_index is not None:
            patches = patches.index_select(0, patch_index)
        return {"cls_logits": self.dino_head(f["x_norm_clstoken"]), "patch_logits": self.ibot_head(patches)}


def _random_head(cfg: Mapping[str, Any], in_dim: int, seed: int) -> DINOHead:
    t = cfg["teacher"]
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return DINOHead(in_dim, int(t["head_n_prototypes"]), nlayers=int(t["head_nlayers"]),
                        hidden_dim=int(t["head_hidden_dim"]), bottleneck_dim=int(t["head_bottleneck_dim"]))


def build_teacher(cfg: Mapping[str, Any], teacher: Any = None) -> FrozenTeacher:
    """The frozen teacher from ``teacher`` (a FrozenTeacher, a DinoVisionTransformer, a path) or ``teacher.path``."""
    t = cfg["teacher"]
    mode = t["heads"]
    if isinstance(teacher, FrozenTeacher):
        if t["preset"]:
            teacher.preset = t["preset"]
        return teacher
    if isinstance(teacher, DinoVisionTransformer):
        if mode == "checkpoint":
            raise ConfigError("teacher.heads=checkpoint, but the teacher was given as a bare backbone (no heads)")
        d = teacher.embed_dim
        return FrozenTeacher(teacher, _random_head(cfg, d, int(t["heads_seed"])),
                             _random_head(cfg, d, int(t["heads_seed"]) + 1), preset=t["preset"] or "defm",
                             source="module", heads_origin="random")
    path = teacher if teacher is not None else t["path"]
    if not path:
        raise ConfigError("no teacher: set teacher.path (or pass --teacher PATH / distill(teacher=...))")
    parts = load_teacher_parts(path, model=t["model"] or None, preset=t["preset"] or None)
    d = parts.backbone.embed_dim
    if parts.heads and mode != "random":
        if "dino_head" not in parts.heads:
            raise ConfigError(f"{parts.source}: the checkpoint has an iBOT head but no DINO head")
        return FrozenTeacher(parts.backbone, parts.heads["dino_head"], parts.heads.get("ibot_head"),
                             preset=parts.preset, source=parts.source, heads_origin="checkpoint")
    if mode == "checkpoint":
        raise ConfigError(f"{parts.source}: teacher.heads=checkpoint but the checkpoint has no DINO/iBOT heads "
                          "(a backbone export or a released .pth); use teacher.heads=auto or random, or point "
                          "teacher.path at the pretraining run directory")
    if mode == "auto":
        warnings.warn(f"{parts.source}: no teacher heads in the checkpoint; distilling through frozen random heads "
                      f"(seed {t['heads_seed']}, {t['head_n_prototypes']} prototypes)")
    s = int(t["heads_seed"])
    return FrozenTeacher(parts.backbone, _random_head(cfg, d, s), _random_head(cfg, d, s + 1), preset=parts.preset,
                         source=parts.source, heads_origin="random")


@torch.no_grad()
def teacher_targets(teacher: FrozenTeacher, global_crops: Tensor, temp: float, iterations: int,
                    autocast: Callable[[], contextlib.AbstractContextManager],
                    patch_index: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """One teacher forward → Sinkhorn-Knopp targets for the cls (N, K) and the patches (N·P or the ``patch_index``
    rows, K') (fp32)."""
    with autocast():
        t = teacher(global_crops, patch_index)
    cls_t = sinkhorn_knopp(t["cls_logits"].float(), temp, iterations)
    patch_t = sinkhorn_knopp(t["patch_logits"].float(), temp, iterations)  # every rank holds N·P rows
    return cls_t, patch_t
