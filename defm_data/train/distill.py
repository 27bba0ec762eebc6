"""Multi-student distillation from a frozen DeFM teacher: ``distill(cfg, build_loader, out_dir, teacher=...)``.

The DeFM paper's recipe (Sec. "Distillations"), with DINOv3's multi-student arrangement:

* **Teacher**: a frozen ViT with its DINO and iBOT heads (our pretraining run/checkpoint, which has the heads; our
  backbone export or a released ``.pth``, which usually has none: then ``teacher.heads=auto`` builds seeded random
  frozen heads and says so). It runs **once per batch** on the global crops at its own size; its cls logits and
  patch logits become Sinkhorn-Knopp targets at the scheduled teacher temperature, shared by every student.
* **Students** (``students: [...]``, any :func:`~defm_data.models.students.create_student` name), each with its own
  DINO head (on the pooled / cls feature) and iBOT head (on the F/16 map / patch tokens), both as wide as the
  teacher's prototypes, its own AdamW, lr / wd schedules, fp16 scaler, and an EMA of its encoder, which is the
  exported model (``<out>/export/<student id>/model.{safetensors,json}``, loadable with
  :func:`defm_data.load_encoder`).
* **Losses** per student, as in pretraining but without masking: ``dino_local`` (every local crop vs every teacher
  global crop) + ``dino_global`` (student global crop i vs teacher crop j ≠ i, DINOv2/v3; ``dino.same_view_global``
  also pairs i with i), both ÷ the number of pairs; ``koleo`` on the student's global feature per global crop; and
  ``ibot`` = mean CE over **all** patches of both global crops between the student's F/16 map (resampled
  bilinearly to the teacher grid when the sizes differ) and the teacher's patch tokens (``ibot.patch_fraction``
  < 1 takes a random subset of positions per image instead, shared by teacher and students, to bound the memory
  of 131072-prototype logits; DINOv3 likewise evaluates its unmasked students at sampled positions only).

Crop sizes (``crops.*``; :func:`crop_plan`). The teacher and ViT students see global crops of the teacher's size
``T`` (``img_size`` of the teacher, 224 for ViT-L/14: a 16×16 grid ``G``) and local crops of ``crops.local_size``
(98). CNN students see ``crops.cnn_global_size`` = ``16·G`` (256) so their F/16 map is G×G, and local crops of
``crops.cnn_local_size`` = ``local_size·16/patch`` rounded to the nearest multiple of 32 (the BiFPN needs /32
inputs; 98 → 112 → **128**, since 112 = 3.5·32; halves round to even, i.e. up here). The loader delivers every crop
once at the largest size any consumer needs (``crops.loader_global_size`` / ``loader_local_size``, filled in by
:func:`distill` before ``build_loader`` is called) and each consumer gets a bilinear (antialiased when shrinking)
resize of the normalised crop; the channel math is per-pixel affine up to the min-max channel, so this is the
release's order (channel math, then resize). Same crop geometry as pretraining: ``global_scale`` / ``local_scale``.

One step: batch → teacher targets (once) → for each student: schedules, forward, losses, backward, drop the last
layers' gradients while frozen, unscale, clip each part, AdamW step, EMA update. Checkpoints (students, EMAs,
optimisers, scalers, RNG, loader state, the teacher's digest) reuse :mod:`defm_data.train.checkpoint`, so resume
is exact; a resumed run refuses a different teacher. DDP across ranks (each student wrapped separately; the teacher
replicated; Sinkhorn-Knopp sums all-reduced); FSDP is not offered (students are small; the teacher is frozen).
"""
from __future__ import annotations

import contextlib
import copy
import hashlib
import math
import os
import random
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..loss import DINOLoss, KoLeoLoss, iBOTPatchLoss, sinkhorn_knopp
from ..models.heads import DINOHead
from ..models.loading import Encoder, export_encoder, load_teacher_parts, model_kind
from ..models.students import CNNStudent, count_parameters, create_student, list_students, student_outputs
from ..models.vit import DinoVisionTransformer
from ..stream.plan import derive
from .checkpoint import find_latest, get_rng_state, load_file, rank_file, save_checkpoint, set_rng_state, TRAIN_FILE
from .data import CropTransform
from .config import (ConfigError, _merge, _read_yaml, apply_overrides, parse_override, per_rank_batch_size,
                     to_yaml)
from .knn_monitor import KnnMonitor
from .param_groups import apply_schedules, is_last_layer, lr_multiplier, wd_multiplier
from .schedules import Schedules, build_schedules
from .trainer import (BuildLoader, DistContext, _Batches, _config_diff, _Log, _make_scaler, _reduce_mean,
                      _split_loader, resolve_strategy, setup_distributed)

DISTILL_FORMAT = 1
CNN_PATCH_STRIDE = 16  # the CNN map matched to the teacher's patch tokens is F/16
CNN_MULTIPLE = 32  # BiFPN input multiple (defm_data.models.bifpn.INPUT_MULTIPLE)

DISTILL_DEFAULTS: dict[str, Any] = {
    "teacher": {
        "path": "",  # our pretraining run / checkpoint / export, or a released .pth (see load_teacher_parts)
        "model": "",  # release model name for a raw .pth (defm_vit_l14); "" = from the file name
        "preset": "",  # transform preset of the crops; "" = the teacher's (defm for the release)
        "heads": "auto",  # auto (checkpoint's heads, else random) | checkpoint | random
        "heads_seed": 0,
        "head_n_prototypes": 65536,  # random teacher heads only
        "head_hidden_dim": 2048,
        "head_bottleneck_dim": 256,
        "head_nlayers": 3,
        "warmup_teacher_temp": 0.04,
        "teacher_temp": 0.07,
        "warmup_teacher_temp_iters": 0,
    },
    # names (strings) or mappings {name, id?, optim?: {...}, **constructor options}; ids must be unique
    "students": [],
    "student_head": {"hidden_dim": 2048, "bottleneck_dim": 256, "nlayers": 3},  # prototypes = the teacher's
    "dino": {"loss_weight": 1.0, "koleo_loss_weight": 0.1, "same_view_global": False},
    # patch_fraction < 1: the iBOT loss on that fraction of each image's patches (the same random positions for
    # the teacher and every student, redrawn each step), to bound memory at K = 131072 prototypes; 1 = all (paper)
    "ibot": {"loss_weight": 1.0, "patch_fraction": 1.0},
    "student_temp": 0.1,
    "sinkhorn_iterations": 3,
    "ema": {"momentum": 0.999, "final_momentum": 0.999},  # cosine from momentum to final_momentum
    "optim": {
        "iterations": 200000,
        "base_lr": 1.0e-3,
        "scaling_rule": "none",
        "min_lr": 1.0e-6,
        "warmup_iters": 10000,
        "weight_decay": 0.04,
        "weight_decay_end": 0.2,
        "layerwise_decay": 1.0,
        "patch_embed_lr_mult": 0.2,
        "clip_grad": 3.0,
        "freeze_last_layer_iters": 1250,
        "adamw_beta1": 0.9,
        "adamw_beta2": 0.999,
    },
    "crops": {
        "n_global": 2,
        "global_scale": [0.32, 1.0],
        "n_local": 8,
        "local_scale": [0.05, 0.32],
        "global_size": 0,  # teacher / ViT-student global crop; 0 = the teacher's img_size
        "local_size": 98,  # ViT-student local crop
        "cnn_global_size": 0,  # 0 = 16 x teacher grid (256 for ViT-L/14 at 224)
        "cnn_local_size": 0,  # 0 = local_size * 16 / patch, nearest multiple of 32
        "loader_global_size": 0,  # filled in by distill(): what build_loader must deliver
        "loader_local_size": 0,
        "teacher_grid": 0,
    },
    "compute": {"precision": "fp16", "strategy": "auto", "device": "auto", "threads": 0},
    "train": {
        "seed": 0,
        "batch_size_global": 2048,
        "num_workers": 8,
        "log_every": 10,
        "checkpoint_every": 5000,
        "keep_checkpoints": 3,
        "knn_every": 10000,
        "knn_k": 20,
        "knn_temperature": 0.07,
        "knn_batch_size": 256,
        "tensorboard": False,
        "progress": True,
    },
    "data": {},  # free-form: the loader's (mixture, multicrop options ...)
}

_STUDENT_KEYS = {"name", "id", "optim"}


# ---------------------------------------------------------------------------------------------------------
# config

def load_distill_config(name_or_path: str | os.PathLike | Mapping[str, Any] = "distill_tiny",
                        overrides: Iterable[str] = ()) -> dict[str, Any]:
    """DISTILL_DEFAULTS ← packaged YAML (``distill_tiny``, ``distill_vitl14``) / YAML path / mapping ← overrides.

    ``students=[resnet18,vit_s14]`` (or ``--students a,b,c`` in the CLI) replaces the list."""
    cfg = copy.deepcopy(DISTILL_DEFAULTS)
    if isinstance(name_or_path, Mapping):
        _merge(cfg, name_or_path, "config mapping")
    else:
        data, where = _read_yaml(name_or_path)
        _merge(cfg, data, where)
    rest = []
    for text in overrides:
        path, value = parse_override(text)
        if path == ["students"]:  # replaces the list (the generic merge would insist on the same length)
            cfg["students"] = [s.strip() for s in value.split(",") if s.strip()] if isinstance(value, str) else value
        else:
            rest.append(text)
    apply_overrides(cfg, rest)
    validate_distill(cfg)
    return cfg


def validate_distill(cfg: Mapping[str, Any]) -> None:
    t, c, o = cfg["teacher"], cfg["crops"], cfg["optim"]
    if t["heads"] not in ("auto", "checkpoint", "random"):
        raise ConfigError(f"teacher.heads must be auto, checkpoint or random, got {t['heads']!r}")
    if t["preset"] not in ("", "defm", "paper"):
        raise ConfigError(f"teacher.preset must be '', defm or paper, got {t['preset']!r}")
    parse_students(cfg)  # names, ids, options
    if c["n_global"] < 1 or c["n_local"] < 0:
        raise ConfigError("crops.n_global must be >= 1 and crops.n_local >= 0")
    if o["warmup_iters"] > o["iterations"]:
        raise ConfigError(f"optim.warmup_iters={o['warmup_iters']} exceeds optim.iterations={o['iterations']}")
    if cfg["compute"]["precision"] not in ("fp32", "bf16", "fp16"):
        raise ConfigError(f"compute.precision must be fp32, bf16 or fp16, got {cfg['compute']['precision']!r}")
    if cfg["compute"]["strategy"] not in ("auto", "none", "ddp"):
        raise ConfigError(f"compute.strategy must be auto, none or ddp for distillation, got "
                          f"{cfg['compute']['strategy']!r}")
    if cfg["train"]["batch_size_global"] < 1:
        raise ConfigError("train.batch_size_global must be >= 1")
    if not 0.0 < cfg["ibot"]["patch_fraction"] <= 1.0:
        raise ConfigError(f"ibot.patch_fraction must be in (0, 1], got {cfg['ibot']['patch_fraction']}")
    for k in ("momentum", "final_momentum"):
        if not 0.0 <= cfg["ema"][k] <= 1.0:
            raise ConfigError(f"ema.{k} must be in [0, 1], got {cfg['ema'][k]}")


@dataclass(frozen=True)
class StudentSpec:
    id: str
    name: str
    options: dict[str, Any]
    optim: dict[str, Any]


def parse_students(cfg: Mapping[str, Any]) -> list[StudentSpec]:
    raw = cfg["students"]
    if isinstance(raw, str):  # "a,b,c"
        raw = [s.strip() for s in raw.split(",") if s.strip()]
    if not isinstance(raw, list) or not raw:
        raise ConfigError("students: give at least one student (e.g. students=[resnet18,vit_s14])")
    known = list_students()
    specs, seen = [], set()
    for i, item in enumerate(raw):
        if isinstance(item, str):
            item = {"name": item}
        if not isinstance(item, Mapping) or "name" not in item:
            raise ConfigError(f"students[{i}]: expected a name or a mapping with 'name', got {item!r}")
        name = str(item["name"])
        if name not in known:
            raise ConfigError(f"students[{i}]: unknown student {name!r}; known: {', '.join(known)}")
        sid = str(item.get("id") or name)
        if sid in seen:
            raise ConfigError(f"students[{i}]: duplicate id {sid!r} (give each copy an 'id')")
        if not sid.replace("_", "").replace("-", "").isalnum():
            raise ConfigError(f"students[{i}]: id {sid!r} must be letters, digits, '_' or '-' (it names a folder)")
        seen.add(sid)
        optim = dict(item.get("optim") or {})
        o = copy.deepcopy(DISTILL_DEFAULTS["optim"])
        _merge(o, optim, f"students[{i}].optim")  # unknown keys fail here
        specs.append(StudentSpec(sid, name, {k: v for k, v in item.items() if k not in _STUDENT_KEYS}, optim))
    return specs


# ---------------------------------------------------------------------------------------------------------
# teacher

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


def module_digest(module: nn.Module) -> str:
    """sha256 over a module's fp32 state (names sorted): equal digests = identical weights."""
    h = hashlib.sha256()
    sd = module.state_dict()
    for k in sorted(sd):
        h.update(k.encode())
        h.update(sd[k].detach().float().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------------------
# crop sizes

@dataclass(frozen=True)
class CropPlan:
    teacher_global: int
    teacher_grid: int
    vit_global: int
    vit_local: int
    cnn_global: int
    cnn_local: int
    loader_global: int
    loader_local: int

    def sizes(self, kind: str) -> tuple[int, int]:
        return (self.vit_global, self.vit_local) if kind == "vit" else (self.cnn_global, self.cnn_local)


def cnn_local_size(local_size: int, patch: int) -> int:
    """Local crop for CNN students: ``local·16/patch`` to the nearest multiple of 32 (ties to even), at least 32."""
    return max(CNN_MULTIPLE, int(round(local_size * CNN_PATCH_STRIDE / patch / CNN_MULTIPLE)) * CNN_MULTIPLE)


def crop_plan(cfg: Mapping[str, Any], teacher: FrozenTeacher, kinds: Sequence[str],
              vit_patches: Sequence[int] = ()) -> CropPlan:
    c = cfg["crops"]
    p = teacher.patch_size
    tg = int(c["global_size"]) or teacher.img_size
    if tg % p:
        raise ConfigError(f"crops.global_size={tg} is not a multiple of the teacher's patch size {p}")
    grid = tg // p
    loc = int(c["local_size"])
    for vp in vit_patches:
        if tg % vp or (c["n_local"] and loc % vp):
            raise ConfigError(f"ViT student patch {vp}: crops.global_size={tg} and crops.local_size={loc} must be "
                              "multiples of it")
    cg = int(c["cnn_global_size"]) or CNN_PATCH_STRIDE * grid
    cl = int(c["cnn_local_size"]) or cnn_local_size(loc, p)
    if "cnn" in kinds:
        for key, v in (("cnn_global_size", cg), ("cnn_local_size", cl)):
            if v % CNN_MULTIPLE:
                raise ConfigError(f"crops.{key}={v} is not a multiple of {CNN_MULTIPLE} (the BiFPN needs it); "
                                  f"teacher grid {grid}: set crops.{key} explicitly")
    gl = [tg] + ([cg] if "cnn" in kinds else [])
    ll = ([loc] if "vit" in kinds else []) + ([cl] if "cnn" in kinds else [])
    return CropPlan(tg, grid, tg, loc, cg, cl, max(gl), max(ll) if ll else loc)


def resize_crops(x: Tensor, size: int) -> Tensor:
    """Square (N, 3, s, s) crops to ``size``: bilinear, antialiased when shrinking; identity at the same size."""
    if x.shape[-1] == size and x.shape[-2] == size:
        return x
    return F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False,
                         antialias=size < x.shape[-1])


# ---------------------------------------------------------------------------------------------------------
# students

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
    from ..models.students import CNN_STUDENTS

    return "cnn" if spec.name in CNN_STUDENTS else "vit"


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


def _param_groups(student: DistillStudent, o: Mapping[str, Any]) -> list[dict[str, Any]]:
    """lr multipliers as in pretraining (layer-wise decay over ViT blocks, patch-embed lr) and no weight decay on
    1-D tensors (biases, every norm incl. the CNNs' GroupNorms named ``bn*``, LayerScale, BiFPN fusion weights)."""
    n_layers = len(student.backbone.blocks) if student.kind == "vit" else 0
    groups: dict[tuple[float, float, bool], dict[str, Any]] = {}
    for name, p in student.named_parameters():
        if not p.requires_grad:
            continue
        lr_m = lr_multiplier(name, n_layers, float(o["layerwise_decay"]), float(o["patch_embed_lr_mult"]))
        wd_m = 0.0 if p.ndim <= 1 else wd_multiplier(name)
        key = (lr_m, wd_m, is_last_layer(name))
        g = groups.setdefault(key, {"params": [], "lr_multiplier": lr_m, "wd_multiplier": wd_m,
                                    "is_last_layer": key[2]})
        g["params"].append(p)
    return list(groups.values())


def _schedules(cfg: Mapping[str, Any], optim: Mapping[str, Any]) -> Schedules:
    t, e = cfg["teacher"], cfg["ema"]
    return build_schedules({
        "optim": optim, "train": {"batch_size_global": cfg["train"]["batch_size_global"]},
        "teacher": {"momentum_teacher": e["momentum"], "final_momentum_teacher": e["final_momentum"],
                    "warmup_teacher_temp": t["warmup_teacher_temp"], "teacher_temp": t["teacher_temp"],
                    "warmup_teacher_temp_iters": t["warmup_teacher_temp_iters"]}})


@dataclass
class _Run:
    """One student's training state."""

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
             cls_t: Tensor, patch_t: Tensor, losses: "DistillLosses",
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
        if it < int(self.optim["freeze_last_layer_iters"]):  # the prototypes stay put at the start
            for n, p in self.model.named_parameters():
                if "last_layer" in n:
                    p.grad = None
        if self.scaler is not None:
            self.scaler.unscale_(self.opt)
        clip = float(self.optim["clip_grad"])
        norms: dict[str, Tensor] = {}
        if clip > 0:
            for name, part in self.parts().items():  # each part clipped on its own, as DINOv2 does
                params = [p for p in part.parameters() if p.grad is not None]
                if params:
                    norms[f"grad_norm_{name}"] = torch.nn.utils.clip_grad_norm_(params, clip)
        if self.scaler is not None:
            self.scaler.step(self.opt)
            self.scaler.update()
        else:
            self.opt.step()
        self.update_ema(sch["momentum"])
        return {k: v.detach() for k, v in {**vals, **norms}.items()}, sch


# ---------------------------------------------------------------------------------------------------------
# losses

class DistillLosses:
    """Per-student losses against the shared teacher targets (see the module docstring)."""

    def __init__(self, cfg: Mapping[str, Any]):
        self.cfg = cfg
        self.ng, self.nl = int(cfg["crops"]["n_global"]), int(cfg["crops"]["n_local"])
        self.same_view = bool(cfg["dino"]["same_view_global"])
        st = float(cfg["student_temp"])
        self.dino = DINOLoss(st)
        self.ibot = iBOTPatchLoss(st)
        self.koleo = KoLeoLoss()
        self.w_dino, self.w_ibot = float(cfg["dino"]["loss_weight"]), float(cfg["ibot"]["loss_weight"])
        self.w_koleo = float(cfg["dino"]["koleo_loss_weight"])

    def __call__(self, s: Mapping[str, Tensor], cls_t: Tensor, patch_t: Tensor) -> dict[str, Tensor]:
        ng, nl = self.ng, self.nl
        n_terms = nl * ng + (ng * ng if self.same_view else ng * (ng - 1))
        teacher_crops = cls_t.chunk(ng)
        zero = cls_t.new_zeros(())
        dino_local = (self.dino(s["local_logits"].float().chunk(nl), teacher_crops) / n_terms
                      if nl and "local_logits" in s else zero)
        dino_global = (self.dino(s["global_logits"].float().chunk(ng), teacher_crops,
                                 skip_same_crop=not self.same_view) / n_terms if n_terms > nl * ng else zero)
        koleo = (self.w_koleo * sum(self.koleo(c) for c in s["global"].float().chunk(ng))
                 if self.w_koleo > 0 else zero)
        n_img = s["global"].shape[0]
        per_img = patch_t.shape[0] // n_img
        weights = patch_t.new_full((patch_t.shape[0],), 1.0 / per_img)  # no masking: every patch, mean per image
        ibot = self.ibot(s["patch_logits"].float(), patch_t, weights, n_images=n_img)
        total = self.w_dino * (dino_local + dino_global) + koleo + self.w_ibot * ibot
        return {"loss": total, "dino_local_crops_loss": dino_local, "dino_global_crops_loss": dino_global,
                "koleo_loss": koleo, "ibot_loss": ibot}


def _autocast(device: torch.device, precision: str) -> contextlib.AbstractContextManager:
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16 if precision == "bf16" else torch.float16)


def sample_patches(n_images: int, n_patches: int, fraction: float, generator: torch.Generator) -> Tensor | None:
    """Sorted flat indices of ``max(1, round(fraction·P))`` random patches per image (None for fraction 1)."""
    if fraction >= 1.0:
        return None
    k = max(1, int(round(fraction * n_patches)))
    pick = torch.rand(n_images, n_patches, generator=generator).argsort(dim=1)[:, :k].sort(dim=1).values
    return (pick + torch.arange(n_images).unsqueeze(1) * n_patches).flatten()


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


# ---------------------------------------------------------------------------------------------------------
# data: a MixtureStream loader producing the crops the plan asks for

def DistillCropTransform(multicrop: Any, stream: Any, seed: int) -> CropTransform:
    """The pretraining crop transform (defm_data.train.data.CropTransform) under its own seed tag."""
    return CropTransform(multicrop, stream, seed, tag="distill-crops")


def mixture_loader(mixture: Any, *, index_cache: Any = None, shuffle_buffer: int | None = None) -> BuildLoader:
    """A ``build_loader(cfg, rank, world)`` over a mixture (YAML path, dict or set directory) for :func:`distill`.

    Crops: ``DepthMultiCrop`` at ``crops.loader_*_size`` with the teacher's preset and ``data.multicrop`` extras
    (``resample``, ``ratio``, ``hflip_p``, ``global_augment``, ``local_augment``); no iBOT masks (students are never
    masked). The returned StreamLoader's state makes resume exact.
    """

    def build(cfg: Mapping[str, Any], rank: int, world_size: int) -> Any:
        from ..data.collate import CropCollator
        from ..data.multicrop import DepthMultiCrop
        from ..stream import MixtureStream
        from ..data.transforms import Log1p3Transform

        c, tr = cfg["crops"], cfg["train"]
        s, loc, grid = int(c["loader_global_size"]), int(c["loader_local_size"]), int(c["teacher_grid"])
        if not (s and grid):
            raise ConfigError("mixture_loader: crops.loader_global_size / teacher_grid are unset (call it through "
                              "distill(), which fills them in)")
        extra = dict((cfg.get("data") or {}).get("multicrop") or {})
        bad = set(extra) & {"global_size", "local_size", "n_global", "n_local", "global_scale", "local_scale",
                            "transform"}
        if bad:
            raise ConfigError(f"data.multicrop may not set {sorted(bad)} (they come from crops.* and the teacher)")
        mc = DepthMultiCrop(global_size=s, local_size=loc or s, n_global=int(c["n_global"]),
                            n_local=int(c["n_local"]), global_scale=c["global_scale"], local_scale=c["local_scale"],
                            transform=Log1p3Transform(cfg["teacher"]["preset"] or "defm"), **extra)
        seed = int(tr["seed"])
        stream = MixtureStream(mixture, seed=seed, rank=rank, world_size=world_size, index_cache=index_cache,
                               shuffle_buffer=shuffle_buffer, with_seg=False)
        stream.transform = DistillCropTransform(mc, stream, seed)
        collate = CropCollator(mask_probability=0.0, patch_size=s // grid, global_size=s, local_size=loc or s,
                               seed=seed + rank)
        loader = stream.loader(per_rank_batch_size(cfg, world_size), collate_fn=collate,
                               num_workers=int(tr["num_workers"]), drop_last=True)
        return loader, loader

    return build


# ---------------------------------------------------------------------------------------------------------
# kNN data per input size

class _KnnSets:
    """kNN monitors per input size. ``knn_data`` = ``{"train": X, "val": Y}`` with X, Y labelled set directories
    (images made per student size with :func:`~defm_data.eval.embed.load_labelled_images`; optional ``"label_key"``,
    default ``class``) or the trainer's ``(images, labels)`` tensors / batches (resized here to each size)."""

    def __init__(self, knn_data: Mapping[str, Any], preset: str, tr: Mapping[str, Any]):
        if "train" not in knn_data or "val" not in knn_data:
            raise ValueError("knn_data must be a mapping with 'train' and 'val' entries")
        self.data, self.preset, self.tr = knn_data, preset, tr
        self.label_key = str(knn_data.get("label_key", "class"))
        self._classes: list[Any] | None = None
        self._monitors: dict[int, KnnMonitor] = {}

    def _at(self, data: Any, size: int) -> Any:
        from ..eval.embed import load_labelled_images, set_labels

        if isinstance(data, (str, os.PathLike)):
            if self._classes is None:
                vals = set_labels(self.data["train"], self.label_key) if isinstance(
                    self.data["train"], (str, os.PathLike)) else []
                self._classes = sorted({str(v) for v in vals if v is not None})
            return load_labelled_images(data, size, self.preset, label_key=self.label_key, classes=self._classes)
        if isinstance(data, (tuple, list)) and len(data) == 2 and isinstance(data[0], Tensor):
            return resize_crops(data[0].float(), size), data[1]
        return [(resize_crops(x.float(), size), y) for x, y in data]

    def monitor(self, size: int) -> KnnMonitor:
        if size not in self._monitors:
            d = {k: self._at(self.data[k], size) for k in ("train", "val")}
            self._monitors[size] = KnnMonitor(d, k=int(self.tr["knn_k"]), T=float(self.tr["knn_temperature"]),
                                              batch_size=int(self.tr["knn_batch_size"]))
        return self._monitors[size]


# ---------------------------------------------------------------------------------------------------------
# the loop

def distill(cfg: Mapping[str, Any] | str, build_loader: BuildLoader | None, out_dir: str | os.PathLike, *,
            teacher: Any = None, resume: bool = True, knn_data: Mapping[str, Any] | None = None,
            max_steps: int | None = None, progress: bool | None = None) -> dict[str, Any]:
    """Distil the frozen ``teacher`` into every student of ``cfg``; returns a summary dict.

    ``cfg``: a config name / path / mapping (:func:`load_distill_config`). ``build_loader(cfg, rank, world)`` as in
    :func:`~defm_data.train.trainer.train` (None: :func:`mixture_loader` over ``cfg["data"]["mixture"]``); its
    crops must be ``crops.loader_global_size`` / ``loader_local_size``. ``teacher``: a path, a
    :class:`FrozenTeacher`, a bare ViT (random heads), or None for ``teacher.path``. ``max_steps`` stops this
    invocation early (with a checkpoint and an export); the schedules still follow ``optim.iterations``.
    """
    cfg = load_distill_config(cfg)  # a mapping is re-validated over the defaults (and copied)
    ctx = setup_distributed(cfg)
    try:
        return _distill(cfg, ctx, build_loader, Path(out_dir), teacher, resume, knn_data, max_steps, progress)
    finally:
        if ctx.owns_group:
            torch.distributed.destroy_process_group()


def _seed_training_rng(seed: int, rank: int) -> None:
    s = seed * 65537 + 7 + rank
    torch.manual_seed(s)
    np.random.seed(s % 2**32)
    random.seed(s)


def _distill(cfg: dict[str, Any], ctx: DistContext, build_loader: BuildLoader | None, out: Path, teacher_arg: Any,
             resume: bool, knn_data: Mapping[str, Any] | None, max_steps: int | None,
             progress: bool | None) -> dict[str, Any]:
    t_start = time.perf_counter()
    tr = cfg["train"]
    if int(cfg["compute"]["threads"]) > 0:
        torch.set_num_threads(int(cfg["compute"]["threads"]))
    per_rank_batch_size(cfg, ctx.world_size)
    if ctx.is_main:
        out.mkdir(parents=True, exist_ok=True)
    ctx.barrier()
    seed = int(tr["seed"])
    strategy = resolve_strategy(cfg["compute"]["strategy"], ctx.world_size)
    precision = cfg["compute"]["precision"]
    if ctx.device.type == "cpu" and precision == "fp16":
        warnings.warn("compute.precision=fp16 on CPU: running in fp32")
        precision = "fp32"

    def autocast() -> contextlib.AbstractContextManager:
        return _autocast(ctx.device, precision)

    # -- teacher, students, plan --------------------------------------------------------------------------
    teacher = build_teacher(cfg, teacher_arg).to(ctx.device)
    cfg["teacher"]["preset"] = teacher.preset
    digest = module_digest(teacher)
    specs = parse_students(cfg)
    kinds = [student_kind(s) for s in specs]
    vit_patches = [int(s.options.get("patch_size", 14)) for s, k in zip(specs, kinds) if k == "vit"]
    plan = crop_plan(cfg, teacher, kinds, vit_patches)
    c = cfg["crops"]
    c.update(global_size=plan.teacher_global, cnn_global_size=plan.cnn_global, cnn_local_size=plan.cnn_local,
             loader_global_size=plan.loader_global, loader_local_size=plan.loader_local, teacher_grid=plan.teacher_grid)
    runs: list[_Run] = []
    for spec in specs:
        m = build_student(spec, cfg, teacher, plan, seed).to(ctx.device)
        o = copy.deepcopy(cfg["optim"])
        _merge(o, spec.optim, f"student {spec.id} optim")
        fwd: nn.Module = m
        if strategy == "ddp":
            from torch.nn.parallel import DistributedDataParallel as DDP

            ids = [ctx.device.index] if ctx.device.type == "cuda" else None
            # only the F/16 map is supervised: the BiFPN's P3/P5 convs (and a ViT's mask token) get no gradient
            fwd = DDP(m, device_ids=ids, broadcast_buffers=False, find_unused_parameters=True)
        ema = copy.deepcopy(m.backbone).requires_grad_(False).eval()
        opt = torch.optim.AdamW(_param_groups(m, o), lr=0.0, betas=(float(o["adamw_beta1"]), float(o["adamw_beta2"])))
        runs.append(_Run(spec, m, fwd, ema, opt, _make_scaler(precision, ctx.device, "none"), _schedules(cfg, o), o))
    total = int(cfg["optim"]["iterations"])
    base_sched = _schedules(cfg, cfg["optim"])
    losses_fn = DistillLosses(cfg)
    sk_iters = int(cfg["sinkhorn_iterations"])
    patch_fraction = float(cfg["ibot"]["patch_fraction"])

    # -- resume ----------------------------------------------------------------------------------------------
    start_it, consumed, loader_state, rng_state = 0, 0, None, None
    ckpt = find_latest(out) if resume else None
    if ckpt is not None:
        state = load_file(ckpt / TRAIN_FILE)
        if state.get("kind") != "distill" or state.get("format") != DISTILL_FORMAT:
            raise ValueError(f"{ckpt / TRAIN_FILE}: not a distillation checkpoint of format {DISTILL_FORMAT} "
                             f"(kind={state.get('kind')!r}, format={state.get('format')!r})")
        if state["teacher_digest"] != digest:
            raise ValueError(f"{ckpt}: this run was distilled from another teacher ({state.get('teacher_source')}, "
                             f"sha256 {state['teacher_digest'][:12]}) than {teacher.source} ({digest[:12]}); use a new "
                             "output directory or resume=False")
        saved = state["students"]
        ids = [r.spec.id for r in runs]
        if sorted(saved) != sorted(ids):
            raise ValueError(f"{ckpt}: checkpoint students {sorted(saved)} differ from the config's {sorted(ids)}")
        for r in runs:
            st = saved[r.spec.id]
            r.model.load_state_dict(st["model"])
            r.ema.load_state_dict(st["ema"])
            r.opt.load_state_dict(st["optimizer"])
            if r.scaler is not None and st.get("scaler"):
                r.scaler.load_state_dict(st["scaler"])
        start_it = int(state["iteration"])
        changed = [d for d in _config_diff(cfg, state["config"]) if not d.startswith(("train.", "compute.threads"))]
        if changed and ctx.is_main:
            warnings.warn(f"{ckpt}: resuming with a changed config: " + "; ".join(changed))
        rf = ckpt / rank_file(ctx.rank)
        if rf.is_file() and int(state.get("world_size", -1)) == ctx.world_size:
            rs = load_file(rf)
            consumed, loader_state, rng_state = int(rs["batches_consumed"]), rs.get("loader"), rs["rng"]
        elif ctx.is_main:
            warnings.warn(f"{ckpt}: saved with world size {state.get('world_size')}, now {ctx.world_size}: data "
                          "position and RNG streams restart (the resume is not exact)")
    if ctx.is_main:
        (out / "config.yaml").write_text(to_yaml(cfg))

    # -- data ------------------------------------------------------------------------------------------------
    if build_loader is None:
        mixture = (cfg.get("data") or {}).get("mixture")
        if not mixture:
            raise ConfigError("no build_loader and no data.mixture: pass a loader or set data.mixture=PATH")
        build_loader = mixture_loader(mixture)
    loader, state_obj = _split_loader(build_loader(cfg, ctx.rank, ctx.world_size))
    if loader_state is not None and state_obj is not None:
        state_obj.load_state_dict(loader_state)
        batches = _Batches(loader, consumed)
    else:
        batches = _Batches(loader, 0)
        for _ in range(consumed):
            batches.next()
    if rng_state is not None:
        set_rng_state(rng_state)
    else:
        _seed_training_rng(seed, ctx.rank)

    end_it = total if max_steps is None else min(total, start_it + int(max_steps))
    show = bool(tr["progress"]) if progress is None else progress
    log = _Log(out, ctx.is_main, start_it, progress=show and ctx.is_main, total=total,
               tensorboard=bool(tr["tensorboard"]))
    knn_sets = _KnnSets(knn_data, teacher.preset, tr) if knn_data is not None else None

    def run_knn(it: int) -> None:
        if knn_sets is None:
            return
        if ctx.is_main:
            rec: dict[str, Any] = {"iter": it}
            for r in runs:
                enc = Encoder(r.ema, name=r.spec.id, input_size=r.model.global_size).eval()
                k = knn_sets.monitor(r.model.global_size)(enc, device=ctx.device, autocast=autocast)
                r.knn.append({"iter": it, **k})
                rec.update({f"{r.spec.id}/{n}": v for n, v in k.items()})
            log.record(rec)
            if log.bar is not None:
                log.bar.write(f"kNN @ {it}: " + "  ".join(f"{r.spec.id} {r.knn[-1]['knn_top1']:.1f}" for r in runs))
        ctx.barrier()

    def checkpoint(next_it: int) -> Path:
        def train_state() -> dict[str, Any] | None:
            if not ctx.is_main:
                return None
            students = {r.spec.id: {"model": r.model.state_dict(), "ema": r.ema.state_dict(),
                                    "optimizer": r.opt.state_dict(),
                                    "scaler": r.scaler.state_dict() if r.scaler is not None else {}} for r in runs}
            return {"format": DISTILL_FORMAT, "kind": "distill", "iteration": next_it, "students": students,
                    "config": cfg, "teacher_digest": digest, "teacher_source": teacher.source,
                    "world_size": ctx.world_size, "strategy": strategy}

        loader_sd = state_obj.state_dict() if state_obj is not None else None
        rank_state = {"rng": get_rng_state(), "loader": loader_sd, "batches_consumed": batches.consumed,
                      "rank": ctx.rank, "world_size": ctx.world_size}
        return save_checkpoint(out, next_it, rank=ctx.rank, world_size=ctx.world_size, train_state=train_state,
                               rank_state=rank_state, barrier=ctx.barrier, keep=int(tr["keep_checkpoints"]))

    if start_it == 0 and end_it > 0:
        run_knn(0)

    # -- loop --------------------------------------------------------------------------------------------------
    log_every, ckpt_every, knn_every = int(tr["log_every"]), int(tr["checkpoint_every"]), int(tr["knn_every"])
    last_ckpt: Path | None = ckpt
    t_log, n_log = time.perf_counter(), 0
    t_loop = time.perf_counter()
    ng, nl = int(c["n_global"]), int(c["n_local"])
    for it in range(start_it, end_it):
        batch = batches.next()  # _Batches keeps the loader off the training RNG (exact resume with drop path)
        g_src = batch["global_crops"].to(ctx.device, non_blocking=True)
        l_src = batch["local_crops"].to(ctx.device, non_blocking=True) if nl else None
        _check_batch(g_src, l_src, plan, ng, nl)
        temp = base_sched.teacher_temp(it)
        views: dict[tuple[str, int], Tensor] = {}

        def view(kind: str, size: int) -> Tensor:
            if (kind, size) not in views:
                views[(kind, size)] = resize_crops(g_src if kind == "g" else l_src, size)  # type: ignore[arg-type]
            return views[(kind, size)]

        n_img = g_src.shape[0]
        pidx = sample_patches(n_img, plan.teacher_grid ** 2, patch_fraction,
                              torch.Generator().manual_seed(derive(seed, "ibot-patches", it, ctx.rank)))
        if pidx is not None:
            pidx = pidx.to(ctx.device)
        cls_t, patch_t = teacher_targets(teacher, view("g", plan.teacher_global), temp, sk_iters, autocast, pidx)
        step_vals: dict[str, Tensor] = {}
        sched_vals: dict[str, float] = {}
        for r in runs:
            vals, sch = r.step(it, view("g", r.model.global_size), view("l", r.model.local_size) if nl else None,
                               pidx, cls_t, patch_t, losses_fn, autocast)
            step_vals.update({f"{r.spec.id}/{k}": v for k, v in vals.items()})
            sched_vals.update({f"{r.spec.id}/lr": sch["lr"], f"{r.spec.id}/wd": sch["wd"],
                               f"{r.spec.id}/ema_momentum": sch["momentum"]})
        n_log += 1
        log.step()

        if (it + 1) % log_every == 0 or it + 1 == end_it:
            vals = _reduce_mean(step_vals, ctx)
            bad = [k for k, v in vals.items() if k.endswith("/loss") and not math.isfinite(v)]
            if bad:
                raise FloatingPointError(f"iteration {it}: non-finite loss for {bad} ({vals})")
            dt = time.perf_counter() - t_log
            sps = int(tr["batch_size_global"]) * n_log / dt if dt > 0 else 0.0
            vals.update(sched_vals)
            log.record({"iter": it, **vals, "teacher_temp": temp, "samples_per_s": sps})
            log.postfix(**{r.spec.id: f"{vals[f'{r.spec.id}/loss']:.3f}" for r in runs})
            for r in runs:
                pre = f"{r.spec.id}/"
                r.last = {k[len(pre):]: v for k, v in vals.items() if k.startswith(pre)}
            t_log, n_log = time.perf_counter(), 0
        if ckpt_every > 0 and (it + 1) % ckpt_every == 0 and it + 1 != end_it:
            last_ckpt = checkpoint(it + 1)
        if knn_every > 0 and (it + 1) % knn_every == 0 and it + 1 != end_it:
            run_knn(it + 1)

    loop_seconds = time.perf_counter() - t_loop
    done = max(end_it, start_it)
    steps = max(end_it - start_it, 0)
    if end_it > start_it:
        last_ckpt = checkpoint(end_it)
        run_knn(end_it)

    # -- export --------------------------------------------------------------------------------------------------
    exports: dict[str, str] = {}
    if ctx.is_main:
        for r in runs:
            path = export_encoder(out / "export" / r.spec.id, r.ema, name=r.spec.name, preset=teacher.preset,
                                  input_size=r.model.global_size,
                                  meta={"student": r.spec.id, "iteration": done, "finished": done >= total,
                                        "teacher": teacher.source, "teacher_sha256": digest,
                                        "teacher_heads": teacher.heads_origin,
                                        "crops": {"global": r.model.global_size, "local": r.model.local_size}})
            exports[r.spec.id] = str(path.parent)
    ctx.barrier()
    log.close()
    students = {r.spec.id: {"name": r.spec.name, "kind": r.model.kind, "params": count_parameters(r.ema),
                            "global_size": r.model.global_size, "local_size": r.model.local_size,
                            "export": exports.get(r.spec.id), "last": r.last, "knn": r.knn} for r in runs}
    return {"out_dir": str(out), "start_iteration": start_it, "iteration": done, "total_iterations": total,
            "finished": done >= total, "steps": steps, "seconds": time.perf_counter() - t_start,
            "loop_seconds": loop_seconds, "iters_per_s": steps / loop_seconds if loop_seconds > 0 else 0.0,
            "teacher": {"source": teacher.source, "sha256": digest, "heads": teacher.heads_origin,
                        "preset": teacher.preset, "img_size": plan.teacher_global, "grid": plan.teacher_grid},
            "teacher_forwards": teacher.forward_count, "plan": plan.__dict__, "students": students,
            "checkpoint": str(last_ckpt) if last_ckpt else None, "rank": ctx.rank, "world_size": ctx.world_size,
            "strategy": strategy, "device": str(ctx.device)}


def _check_batch(g: Tensor, l: Tensor | None, plan: CropPlan, ng: int, nl: int) -> None:
    if tuple(g.shape[-2:]) != (plan.loader_global, plan.loader_global):
        raise ValueError(f"the loader's global crops are {tuple(g.shape[-2:])}, the crop plan needs "
                         f"{plan.loader_global}x{plan.loader_global} (crops.loader_global_size)")
    if g.shape[0] % ng:
        raise ValueError(f"batch: {g.shape[0]} global crops do not divide into {ng} per image")
    if nl:
        if l is None or tuple(l.shape[-2:]) != (plan.loader_local, plan.loader_local):
            raise ValueError(f"the loader's local crops are {None if l is None else tuple(l.shape[-2:])}, the crop "
                             f"plan needs {plan.loader_local}x{plan.loader_local} (crops.loader_local_size)")
        if l.shape[0] != nl * (g.shape[0] // ng):
            raise ValueError(f"batch: {l.shape[0]} local crops for {g.shape[0] // ng} images, expected {nl} each")


# ---------------------------------------------------------------------------------------------------------
# CLI entry (the lead's ``defm-data distill`` calls this)

def distill_command(teacher: str, students: str | Sequence[str] | None, data: str | None, out: str | os.PathLike, *,
                    config: str = "distill_tiny", overrides: Sequence[str] = (), teacher_model: str | None = None,
                    knn_train: str | None = None, knn_val: str | None = None, max_steps: int | None = None,
                    resume: bool = True, progress: bool | None = None) -> dict[str, Any]:
    """``defm-data distill --teacher PATH --students a,b,c --data MIXTURE --out RUN [--config C] [key=value ...]``."""
    ov = list(overrides)
    if students:
        names = [s.strip() for s in students.split(",")] if isinstance(students, str) else list(students)
        ov.append("students=[" + ",".join(n for n in names if n) + "]")
    cfg = load_distill_config(config, ov)
    cfg["teacher"]["path"] = str(teacher)
    if teacher_model:
        cfg["teacher"]["model"] = teacher_model
    if data:
        cfg["data"]["mixture"] = str(data)
    knn = {"train": knn_train, "val": knn_val} if knn_train and knn_val else None
    return distill(cfg, None, out, resume=resume, knn_data=knn, max_steps=max_steps, progress=progress)


__all__ = ["DISTILL_DEFAULTS", "CropPlan", "DistillLosses", "DistillStudent", "FrozenTeacher", "StudentSpec",
           "build_student", "sample_patches", "student_kind", "build_teacher", "crop_plan", "distill", "distill_command", "load_distill_config",
           "mixture_loader", "module_digest", "parse_students", "resize_crops", "teacher_targets"]
