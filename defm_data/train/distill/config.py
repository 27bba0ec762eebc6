"""The distillation config: the schema (the shared ``optim`` / ``compute`` / ``train`` sections of
:mod:`defm_data.train.config` with distillation's defaults, plus the teacher, students, heads, losses, EMA and
crops), packaged YAML (``distill_tiny``, ``distill_vitl14``) and overrides, and the student list."""
from __future__ import annotations

import copy
import os
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

from ...models.students import list_students
from ..config import (ConfigError, apply_overrides, compute_section, merge_config, optim_section, parse_override,
                      train_section, validate_shared, merge_into)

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
    "optim": optim_section(iterations=200000, base_lr=1.0e-3, scaling_rule="none", warmup_iters=10000,
                           weight_decay_end=0.2, layerwise_decay=1.0),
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
    "compute": compute_section(),
    "train": train_section(batch_size_global=2048),
    "data": {},  # free-form: the loader's (mixture, multicrop options ...)
}

_STUDENT_KEYS = {"name", "id", "optim"}


def load_distill_config(name_or_path: str | os.PathLike | Mapping[str, Any] = "distill_tiny",
                        overrides: Iterable[str] = ()) -> dict[str, Any]:
    """DISTILL_DEFAULTS ← packaged YAML (``distill_tiny``, ``distill_vitl14``) / YAML path / mapping ← overrides.

    ``students=[resnet18,vit_s14]`` (or ``--students a,b,c`` in the CLI) replaces the list."""
    cfg = merge_config(DISTILL_DEFAULTS, name_or_path)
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
    t = cfg["teacher"]
    if t["heads"] not in ("auto", "checkpoint", "random"):
        raise ConfigError(f"teacher.heads must be auto, checkpoint or random, got {t['heads']!r}")
    if t["preset"] not in ("", "defm", "paper"):
        raise ConfigError(f"teacher.preset must be '', defm or paper, got {t['preset']!r}")
    parse_students(cfg)  # names, ids, options
    # students are small and the teacher frozen: DDP, never FSDP
    validate_shared(cfg, ("auto", "none", "ddp"))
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
        merge_into(o, optim, f"students[{i}].optim")  # unknown keys fail here
        specs.append(StudentSpec(sid, name, {k: v for k, v in item.items() if k not in _STUDENT_KEYS}, optim))
    return specs
