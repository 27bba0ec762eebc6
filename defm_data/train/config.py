"""Training configs: packaged YAML (``tiny``, ``vits14``, ``vitl14``; ``distill_*`` for distillation) over code
defaults, plus ``key=value`` overrides.

One schema with shared sections: :func:`optim_section`, :func:`compute_section` and :func:`train_section` are the
optimiser, device and run-bookkeeping sections of both the pretraining schema :data:`DEFAULTS` (DINOv2's
``ssl_default_config`` semantics, in iterations rather than epochs: DINOv2's "epoch" is 1250 iterations) and the
distillation schema (:data:`defm_data.train.distill.DISTILL_DEFAULTS`), which only change a few defaults. A YAML file
or an override may only set keys that exist in the schema, and values are coerced to the default's type, so a typo
(``optim.base_rl``) or ``optim.base_lr=1e-3`` read by YAML as a string fails or converts instead of silently
training with the wrong setting.
"""
from __future__ import annotations

import copy
import math
from importlib import resources
from pathlib import Path
from typing import Any, Iterable, Mapping

import yaml

from ..errors import DefmError
from ..format.bounded import parse_yaml, read_bounded
from ..format.limits import MAX_CONFIG_BYTES
from ..models.checkpoints import train_img_size as img_size  # noqa: F401  (the CLI and the demo read it here)


def optim_section(**overrides: Any) -> dict[str, Any]:
    """AdamW, schedules and clipping (DINOv2's defaults; ``overrides`` change single defaults)."""
    return _section({
        "iterations": 125000,
        "base_lr": 0.004,
        "scaling_rule": "sqrt_wrt_1024",  # | "none": base_lr is the peak lr
        "min_lr": 1.0e-6,
        "warmup_iters": 12500,
        "weight_decay": 0.04,
        "weight_decay_end": 0.4,
        "layerwise_decay": 0.9,
        "patch_embed_lr_mult": 0.2,
        "clip_grad": 3.0,
        "freeze_last_layer_iters": 1250,
        "adamw_beta1": 0.9,
        "adamw_beta2": 0.999,
    }, overrides, "optim")


def compute_section(**overrides: Any) -> dict[str, Any]:
    return _section({
        "precision": "fp16",  # fp32 | bf16 (autocast) | fp16 (autocast + grad scaler; CUDA only, fp32 on CPU)
        "strategy": "auto",  # auto (ddp when world > 1) | none | ddp | fsdp
        "device": "auto",  # auto (cuda when available) | cpu | cuda
        "threads": 0,  # torch CPU threads per process; 0 = leave torch's default
    }, overrides, "compute")


def train_section(**overrides: Any) -> dict[str, Any]:
    """Seed, batch, loader workers and the run's cadence (logging, checkpoints, kNN monitor)."""
    return _section({
        "seed": 0,
        "batch_size_global": 1024,  # summed over ranks; must divide by the world size
        "num_workers": 8,  # for the caller's build_loader (the loop does not read it)
        "log_every": 10,
        "checkpoint_every": 5000,
        "keep_checkpoints": 3,
        "knn_every": 10000,  # 0: never (the end-of-run evaluation still runs when knn data is given)
        "knn_k": 20,
        "knn_temperature": 0.07,
        "knn_batch_size": 256,
        "tensorboard": False,
        "progress": True,
    }, overrides, "train")


def _section(defaults: dict[str, Any], overrides: Mapping[str, Any], name: str) -> dict[str, Any]:
    unknown = set(overrides) - set(defaults)
    if unknown:
        raise KeyError(f"{name} section: no keys {sorted(unknown)}")
    return {**defaults, **overrides}


DEFAULTS: dict[str, Any] = {
    "student": {
        "arch": "vit_large14",
        "embed_dim": 0,  # 0: the arch's width / depth / heads (set them for a custom size)
        "depth": 0,
        "num_heads": 0,
        "ffn": "swiglu",  # "mlp" (GELU fc1/fc2) | "swiglu" (DINOv2 swiglufused, w12/w3)
        "n_registers": 0,
        "layerscale": 1.0e-5,
        "drop_path": 0.3,  # uniform over blocks, student only
        "img_size": 0,  # 0: the global crop size (the pos-embed grid is trained at that size)
        "patch_size": 14,
        "qkv_bias": True,
        "interpolate_offset": 0.1,
        "interpolate_antialias": False,
    },
    "dino": {
        "loss_weight": 1.0,
        "head_n_prototypes": 65536,
        "head_hidden_dim": 2048,
        "head_bottleneck_dim": 256,
        "head_nlayers": 3,
        "koleo_loss_weight": 0.1,
    },
    "ibot": {
        "loss_weight": 1.0,
        "separate_head": False,
        "head_n_prototypes": 65536,
        "head_hidden_dim": 2048,
        "head_bottleneck_dim": 256,
        "head_nlayers": 3,
        "mask_sample_probability": 0.5,
        "mask_ratio_min_max": [0.1, 0.5],
    },
    "centering": "sinkhorn_knopp",  # | "centering" (softmax with a momentum centre)
    "center_momentum": 0.9,
    "sinkhorn_iterations": 3,
    "student_temp": 0.1,
    "teacher": {
        "momentum_teacher": 0.992,
        "final_momentum_teacher": 1.0,
        "warmup_teacher_temp": 0.04,
        "teacher_temp": 0.07,
        "warmup_teacher_temp_iters": 37500,  # 30 DINOv2 epochs
    },
    "optim": optim_section(),
    "crops": {
        "n_global": 2,
        "global_size": 224,
        "global_scale": [0.32, 1.0],
        "n_local": 8,
        "local_size": 98,
        "local_scale": [0.05, 0.32],
    },
    "compute": compute_section(),
    "train": train_section(),
    # free-form, read by the build_loader; preset is the transform every reader of a run assumes (load_encoder)
    "data": {"preset": "paper"},
}

_FREE_FORM = ("data",)


class ConfigError(DefmError, ValueError):
    pass


def packaged_configs() -> list[str]:
    root = resources.files("defm_data") / "configs"
    # distill_*.yaml are distillation configs (defm_data.train.distill.load_distill_config), not pretraining ones
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".yaml") and not p.name.startswith("distill_"))


def _read_yaml(name_or_path: str | Path) -> tuple[dict[str, Any], str]:
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        text, where = read_bounded(p, MAX_CONFIG_BYTES, what="config file", error=ConfigError), str(p)
    else:
        res = resources.files("defm_data") / "configs" / f"{name_or_path}.yaml"
        if not res.is_file():
            raise ConfigError(f"unknown config {name_or_path!r}: not a file and not one of the packaged configs "
                              f"({', '.join(packaged_configs())})")
        text, where = res.read_text(), f"defm_data/configs/{name_or_path}.yaml"
    data = parse_yaml(text, where, what="config file", error=ConfigError) or {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: a config must be a mapping, got {type(data).__name__}")
    return data, where


def _coerce(value: Any, default: Any, key: str, where: str) -> Any:
    if default is None:
        return value
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{where}: {key} must be true/false, got {value!r}")
    if isinstance(default, int):
        if isinstance(value, bool):
            raise ConfigError(f"{where}: {key} must be an integer, got {value!r}")
        if isinstance(value, int):
            return value
        try:
            f = float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: {key} must be an integer, got {value!r}") from None
        if not f.is_integer():
            raise ConfigError(f"{where}: {key} must be an integer, got {value!r}")
        return int(f)
    if isinstance(default, float):
        try:
            f = float(value)  # YAML 1.1 reads "1e-3" as a string
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: {key} must be a number, got {value!r}") from None
        if not math.isfinite(f):
            raise ConfigError(f"{where}: {key} must be finite, got {value!r}")
        return f
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{where}: {key} must be a string, got {value!r}")
        return value
    if isinstance(default, list):
        if not isinstance(value, list):
            raise ConfigError(f"{where}: {key} must be a list, got {value!r}")
        if default and len(value) != len(default):
            raise ConfigError(f"{where}: {key} must have {len(default)} items, got {value!r}")
        return [_coerce(v, d, key, where) for v, d in zip(value, default)] if default else value
    return value


def merge_into(base: dict[str, Any], update: Mapping[str, Any], where: str, prefix: str = "") -> None:
    """``update`` into ``base`` in place: known keys only (free-form sections excepted), values coerced to the
    default's type; ``where`` names the source in errors."""
    free = prefix.split(".")[0] in _FREE_FORM
    for k, v in update.items():
        key = f"{prefix}{k}"
        if free and not (isinstance(base.get(k), dict) and isinstance(v, Mapping)):
            base[k] = copy.deepcopy(v)  # free-form section: whatever the caller's build_loader reads
            continue
        if k not in base:
            raise ConfigError(f"{where}: unknown key {key!r}; known here: {', '.join(sorted(base))}")
        if isinstance(base[k], dict):
            if not isinstance(v, Mapping):
                raise ConfigError(f"{where}: {key} must be a mapping, got {v!r}")
            merge_into(base[k], v, where, key + ".")
        else:
            base[k] = _coerce(v, base[k], key, where)


def parse_override(text: str) -> tuple[list[str], Any]:
    if "=" not in text:
        raise ConfigError(f"override {text!r} is not key=value (e.g. optim.base_lr=1.0e-3)")
    key, raw = text.split("=", 1)
    path = [p for p in key.strip().split(".") if p]
    if not path:
        raise ConfigError(f"override {text!r} has an empty key")
    value = parse_yaml(raw, f"override {key.strip()}", what="value", error=ConfigError) if raw.strip() else ""
    return path, value


def apply_overrides(cfg: dict[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    for text in overrides:
        path, value = parse_override(text)
        nested: Any = value
        for p in reversed(path):
            nested = {p: nested}
        merge_into(cfg, nested, f"override {text!r}")
    return cfg


def merge_config(defaults: Mapping[str, Any], name_or_path: str | Path | Mapping[str, Any]) -> dict[str, Any]:
    """A copy of ``defaults`` ← a packaged YAML name / YAML path / mapping (keys checked, values coerced)."""
    cfg = copy.deepcopy(dict(defaults))
    if isinstance(name_or_path, Mapping):
        merge_into(cfg, name_or_path, "config mapping")
    else:
        data, where = _read_yaml(name_or_path)
        merge_into(cfg, data, where)
    return cfg


def load_config(name_or_path: str | Path | Mapping[str, Any] = "tiny", overrides: Iterable[str] = ()) -> dict[str, Any]:
    """DEFAULTS ← packaged YAML name / YAML path / mapping ← ``key=value`` overrides; validated."""
    cfg = merge_config(DEFAULTS, name_or_path)
    apply_overrides(cfg, overrides)
    validate(cfg)
    return cfg


def validate_shared(cfg: Mapping[str, Any], strategies: tuple[str, ...]) -> None:
    """Checks of the shared sections (and ``crops.n_*``, which both schemas have)."""
    c, o, t = cfg["crops"], cfg["optim"], cfg["train"]
    if c["n_global"] < 1 or c["n_local"] < 0:
        raise ConfigError("crops.n_global must be >= 1 and crops.n_local >= 0")
    if o["warmup_iters"] > o["iterations"]:
        raise ConfigError(f"optim.warmup_iters={o['warmup_iters']} exceeds optim.iterations={o['iterations']}")
    if t["log_every"] < 1:
        raise ConfigError(f"train.log_every must be >= 1, got {t['log_every']}")
    zero_means = {"checkpoint_every": "only at the end", "knn_every": "never", "keep_checkpoints": "keep all"}
    for key, meaning in zero_means.items():
        if t[key] < 0:
            raise ConfigError(f"train.{key} must be >= 0 (0 = {meaning}), got {t[key]}")
    if t["batch_size_global"] < 1:
        raise ConfigError("train.batch_size_global must be >= 1")
    if cfg["compute"]["precision"] not in ("fp32", "bf16", "fp16"):
        raise ConfigError(f"compute.precision must be fp32, bf16 or fp16, got {cfg['compute']['precision']!r}")
    if cfg["compute"]["strategy"] not in strategies:
        raise ConfigError(f"compute.strategy must be {', '.join(strategies[:-1])} or {strategies[-1]}, got "
                          f"{cfg['compute']['strategy']!r}")


def validate(cfg: Mapping[str, Any]) -> None:
    c = cfg["crops"]
    p = int(cfg["student"]["patch_size"])
    for key in ("global_size", "local_size"):
        if c[key] % p:
            raise ConfigError(f"crops.{key}={c[key]} must be a multiple of the patch size {p}")
    validate_shared(cfg, ("auto", "none", "ddp", "fsdp"))
    if cfg["centering"] not in ("sinkhorn_knopp", "centering"):
        raise ConfigError(f"centering must be sinkhorn_knopp or centering, got {cfg['centering']!r}")
    lo, hi = cfg["ibot"]["mask_ratio_min_max"]
    if not 0 <= lo <= hi <= 1:
        raise ConfigError(f"ibot.mask_ratio_min_max must satisfy 0 <= min <= max <= 1, got {[lo, hi]}")


def per_rank_batch_size(cfg: Mapping[str, Any], world_size: int) -> int:
    b = int(cfg["train"]["batch_size_global"])
    if b % world_size:
        raise ConfigError(f"train.batch_size_global={b} does not divide by the world size {world_size}")
    return b // world_size


def to_yaml(cfg: Mapping[str, Any]) -> str:
    return yaml.safe_dump(dict(cfg), sort_keys=False)
