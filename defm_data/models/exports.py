"""Exported encoders: safetensors weights + a JSON config, written atomically and read back strictly.

Two exports share the mechanism:

* an **encoder export** (``model.safetensors`` + ``model.json``, format ``defm-encoder``): any encoder, e.g. a
  distilled student; the JSON holds the registry name and constructor options (CNN) or the ViT config, the input
  preset and size, and the caller's metadata;
* a **backbone export** (``teacher_backbone.safetensors`` + ``teacher_backbone.json``): the pretraining teacher's
  ViT in the DINOv2 / release key layout, ``{"model": ViT config, ...metadata}``.

Reading checks the config against the weights before building anything: the safetensors header holds every
tensor's shape, so a small JSON that asks for a huge network is refused (:class:`EncoderLoadError`, naming the
file and the first mismatches) instead of allocating it. ViT shapes are computed from the config
(:func:`~defm_data.models.vit.vit_state_shapes`) without building anything. A CNN student's options are bounded
first (``width_mult`` ≤ 1: narrow builds only shrink a released architecture; BiFPN width and depth within a few
times the release's), so the network built to compare its shapes is never larger than a full-size release model.
"""
from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any, Mapping

from torch import Tensor, nn

from ..errors import DefmError
from ..format.bounded import load_json
from ..util import atomic_path, atomic_write_text
from .registry import UnknownModelError, get_model
from .release import load_release_state_dict
from .vit import DinoVisionTransformer, ViTConfig, build_vit, load_backbone_state_dict, vit_state_shapes
from .weights import WeightsError, format_report, safetensors_shapes, shape_report

ENCODER_FORMAT = "defm-encoder"
ENCODER_FORMAT_VERSION = 1
EXPORT_WEIGHTS = "model.safetensors"
EXPORT_CONFIG = "model.json"
BACKBONE_WEIGHTS = "teacher_backbone.safetensors"
BACKBONE_CONFIG = "teacher_backbone.json"
#: CNN constructor options an export may set, with their accepted ranges (a hostile JSON cannot ask for more)
_CNN_OPTIONS = {"width_mult": (1e-3, 1.0), "bifpn_width": (1, 1024), "n_blocks": (1, 8)}
_BLOCK = re.compile(r"^blocks\.(\d+)\.")


class EncoderLoadError(DefmError, ValueError):
    """A path or name that cannot be turned into an encoder; the message names the file and the reason."""


# ---------------------------------------------------------------------------------------------------------
# writing

def _write(out_dir: str | os.PathLike, tensors: Mapping[str, Tensor], doc: Mapping[str, Any], weights_name: str,
           config_name: str, metadata: Mapping[str, str]) -> Path:
    from safetensors.torch import save_file

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    flat = {k: v.detach().to("cpu").contiguous().clone() for k, v in tensors.items()}
    with atomic_path(out / weights_name) as tmp:
        save_file(flat, str(tmp), metadata=dict(metadata))
    atomic_write_text(out / config_name, json.dumps(dict(doc), indent=2) + "\n")
    return out / weights_name


def encoder_config(model: nn.Module, name: str) -> dict[str, Any]:
    """Everything needed to rebuild ``model``: its registry name and constructor options (CNN) or ViT config."""
    if isinstance(model, DinoVisionTransformer):
        vit_cfg = model.cfg.to_json()
        vit_cfg["drop_path"] = 0.0  # inference: drop path never applies
        return {"kind": "vit", "name": name, "vit": vit_cfg}
    cfg = dict(getattr(model, "config", None) or {})
    if "name" not in cfg:
        raise TypeError(f"cannot export a {type(model).__name__}: neither a ViT nor a registered CNN student")
    return {"kind": "cnn", "name": cfg.pop("name"), "options": cfg}


def export_encoder(out_dir: str | os.PathLike, model: nn.Module, *, name: str, preset: str = "defm",
                   input_size: int | None = None, meta: Mapping[str, Any] | None = None) -> Path:
    """Write ``model.safetensors`` (the state dict, our key layout = the release's) and ``model.json``."""
    doc = {"format": ENCODER_FORMAT, "version": ENCODER_FORMAT_VERSION, "model": encoder_config(model, name),
           "preset": preset, "input_size": int(input_size) if input_size else None, **dict(meta or {})}
    return _write(out_dir, model.state_dict(), doc, EXPORT_WEIGHTS, EXPORT_CONFIG, {"format": ENCODER_FORMAT})


def export_backbone(out_dir: str | os.PathLike, state_dict: Mapping[str, Tensor], vit_cfg: Mapping[str, Any],
                    meta: Mapping[str, Any] | None = None) -> Path:
    """Write ``teacher_backbone.safetensors`` (DINOv2 / release key layout) and ``teacher_backbone.json``."""
    return _write(out_dir, state_dict, {"model": dict(vit_cfg), **(meta or {})}, BACKBONE_WEIGHTS, BACKBONE_CONFIG,
                  {"format": "pt", "layout": "dinov2"})


# ---------------------------------------------------------------------------------------------------------
# checking a config against the weights' header

def _header(weights: Path) -> dict[str, tuple[int, ...]]:
    try:
        return {k: shape for k, (_, shape) in safetensors_shapes(weights).items()}
    except (WeightsError, OSError) as e:
        raise EncoderLoadError(str(e)) from e


def _refuse_mismatch(where: str, expected: Mapping[str, tuple[int, ...]], header: Mapping[str, tuple[int, ...]],
                     weights: Path) -> None:
    report = shape_report(expected, header)
    if any(report.values()):
        raise EncoderLoadError(format_report(f"{where}: the config does not match {weights.name}", report, limit=8))


def _vit_config(raw: Any, where: str) -> ViTConfig:
    if not isinstance(raw, Mapping):
        raise EncoderLoadError(f"{where}: the ViT config is not a mapping")
    try:
        cfg = ViTConfig.from_json({**raw, "drop_path": 0.0})
    except (TypeError, ValueError) as e:
        raise EncoderLoadError(f"{where}: bad ViT config ({e})") from e
    for key in ("embed_dim", "depth", "num_heads", "patch_size", "img_size", "in_chans", "n_registers"):
        v = getattr(cfg, key)
        if not isinstance(v, int) or isinstance(v, bool) or v < (0 if key == "n_registers" else 1):
            raise EncoderLoadError(f"{where}: ViT config {key}={v!r} is not a positive integer")
    return cfg


def check_vit_weights(cfg: ViTConfig, weights: Path, where: str) -> None:
    """Refuse a ViT config whose tensors differ from the weights file's header (cheap checks first, so a config
    asking for millions of blocks is refused before its key table is even written down)."""
    header = _header(weights)
    blocks = {int(m.group(1)) for k in header if (m := _BLOCK.match(k))}
    width = header.get("cls_token", (0,))[-1]
    if cfg.depth != len(blocks) or cfg.embed_dim != width:
        raise EncoderLoadError(f"{where}: the config asks for a ViT of depth {cfg.depth} and width {cfg.embed_dim}; "
                               f"{weights.name} holds {len(blocks)} blocks of width {width}")
    _refuse_mismatch(where, vit_state_shapes(cfg), header, weights)


def build_checked_cnn(name: str, options: Mapping[str, Any], weights: Path, where: str) -> nn.Module:
    """The CNN student of an export, refused when its options are out of range or its tensors differ from the
    weights file's header."""
    bad = sorted(set(options) - set(_CNN_OPTIONS))
    if bad:
        raise EncoderLoadError(f"{where}: unknown CNN option(s) {bad}; expected some of {sorted(_CNN_OPTIONS)}")
    for key, (lo, hi) in _CNN_OPTIONS.items():
        v = options.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi):
            raise EncoderLoadError(f"{where}: CNN option {key}={v!r} is outside [{lo}, {hi}]")
    header = _header(weights)
    model = build_cnn(name, options, where)
    _refuse_mismatch(where, {k: tuple(v.shape) for k, v in model.state_dict().items()}, header, weights)
    return model


def build_cnn(name: str, options: Mapping[str, Any], where: str) -> nn.Module:
    try:
        entry = get_model(str(name))
    except UnknownModelError as e:
        raise EncoderLoadError(f"{where}: {e}") from e
    if entry.kind != "cnn":
        raise EncoderLoadError(f"{where}: {name!r} is not a CNN")
    return entry.constructor(**dict(options))


# ---------------------------------------------------------------------------------------------------------
# reading

def _read_json(path: Path) -> dict[str, Any]:
    doc = load_json(path, what="model JSON", error=EncoderLoadError)
    if not isinstance(doc, dict):
        raise EncoderLoadError(f"{path}: not a JSON object")
    return doc


def _load_into(model: nn.Module, weights: Path) -> None:
    from safetensors.torch import load_file

    sd = load_file(str(weights))
    if isinstance(model, DinoVisionTransformer):
        load_backbone_state_dict(model, sd, strict=True, source=str(weights))
    else:
        load_release_state_dict(model, sd, source=str(weights))


def read_encoder_export(d: Path, weights: Path | None = None) -> tuple[nn.Module, dict[str, Any]]:
    """(model in eval mode, the export's JSON) of an encoder export directory."""
    cfg_path = d / EXPORT_CONFIG
    w = weights or d / EXPORT_WEIGHTS
    if not w.is_file():
        raise EncoderLoadError(f"{d}: {EXPORT_CONFIG} present but {w.name} is missing")
    doc = _read_json(cfg_path)
    version = doc.get("version", 0)
    if doc.get("format") != ENCODER_FORMAT or not isinstance(version, int) or version > ENCODER_FORMAT_VERSION:
        raise EncoderLoadError(f"{cfg_path}: not a {ENCODER_FORMAT} v<={ENCODER_FORMAT_VERSION} export "
                               f"(format={doc.get('format')!r}, version={version!r})")
    spec = doc.get("model")
    kind = spec.get("kind") if isinstance(spec, Mapping) else None
    if kind == "vit":
        cfg = _vit_config(spec.get("vit"), str(cfg_path))
        check_vit_weights(cfg, w, str(cfg_path))
        model: nn.Module = build_vit(cfg)
    elif kind == "cnn":
        options = spec.get("options") or {}
        if not isinstance(options, Mapping):
            raise EncoderLoadError(f"{cfg_path}: model.options is not a mapping")
        model = build_checked_cnn(str(spec.get("name")), options, w, str(cfg_path))
    else:
        raise EncoderLoadError(f"{cfg_path}: unknown encoder kind {kind!r} (expected 'cnn' or 'vit')")
    _load_into(model, w)
    return model.eval(), doc


def read_backbone_export(d: Path, weights: Path | None = None) -> tuple[DinoVisionTransformer, dict[str, Any]]:
    """(ViT in eval mode, the export's JSON) of a pretraining backbone export directory."""
    cfg_path = d / BACKBONE_CONFIG
    w = weights or d / BACKBONE_WEIGHTS
    if not w.is_file():
        raise EncoderLoadError(f"{d}: {BACKBONE_CONFIG} present but {w.name} is missing")
    doc = _read_json(cfg_path)
    cfg = _vit_config(doc.get("model"), str(cfg_path))
    check_vit_weights(cfg, w, str(cfg_path))
    model = build_vit(cfg)
    _load_into(model, w)
    return model.eval(), doc
