"""Ready-to-use encoders: ``load_encoder(name_or_path)`` for our exports, our training runs and the released layout.

What ``name_or_path`` may be (never a download; every file is read with ``weights_only`` / safetensors):

* a distilled-student export directory (``model.json`` + ``model.safetensors``, written by :func:`export_encoder`),
  its ``.safetensors`` file, or a distillation run directory (``<run>/export/<student>/``; with several students
  pass ``<run>/export/<student>`` or ``student=``);
* a pretraining export (``teacher_backbone.json`` + ``.safetensors``, see :mod:`defm_data.models.exports`), its
  ``.safetensors`` file, or a pretraining run directory (its ``export/``);
* a released DeFM name with ``checkpoint=PATH`` (``load_encoder("defm_vit_s14", checkpoint="defm_vit_s14.pth")``),
  or the ``.pth`` itself when its file stem is a release name. ViTs go through
  :func:`~defm_data.models.weights.remap_release_state_dict` (chunked blocks, ``w12``/``w3``, mask token), CNNs
  through :mod:`defm_data.models.release`; both load strictly and list every missing / unexpected / mis-shaped key;
* a registry name (:func:`~defm_data.models.registry.list_models`: ``resnet18``, ``vit_s14``, ``vit_small14``,
  ``defm_vit_l14`` ...) for a random initialisation (tests), with ``**model_kwargs`` passed to the constructor and
  optionally ``checkpoint=`` to load.

The returned :class:`~defm_data.models.encoder.Encoder` holds the network, its kind (``vit`` / ``cnn``), its
transform preset (``defm`` for the released weights and, unless the export says otherwise, ours), its native input
size and its input order: ``release`` for a released name or checkpoint (channels at native size, then a bilinear
resize, CNN padding to 32: the authors' pipeline), ``metres`` for everything trained here (the multi-crop's order).
Exports are checked against their weights' shapes before anything is built (:mod:`defm_data.models.exports`).

:func:`load_teacher_parts` is the distillation teacher's loader: the same sources, plus the DINO / iBOT heads when
the checkpoint has them (our trainer's checkpoints do; a backbone export or a released ``.pth`` usually does not).
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from torch import Tensor, nn

from ..data.transforms import PRESETS
from .checkpoints import TRAIN_FILE, find_latest, load_file, pretrain_vit_config
from .encoder import DEFAULT_PRESET, Encoder, check_input_size, model_kind
from .exports import (BACKBONE_CONFIG, BACKBONE_WEIGHTS, EXPORT_CONFIG, EXPORT_WEIGHTS,  # noqa: F401
                      EncoderLoadError, export_encoder, read_backbone_export, read_encoder_export)
from .heads import DINOHead
from .registry import UnknownModelError, create_model, get_model, is_model, list_models
from .release import RELEASE_VIT_MODELS, load_release_state_dict, release_vit
from .vit import DinoVisionTransformer, build_vit, load_backbone_state_dict
from .weights import KEY_RENAMES, WeightsError, format_report, read_weights, shape_report, split_heads

#: the pretraining trainer's backbone export (names kept for callers of this module)
TEACHER_EXPORT_WEIGHTS = BACKBONE_WEIGHTS
TEACHER_EXPORT_CONFIG = BACKBONE_CONFIG


def preset_from_train_config(cfg: Any) -> str | None:
    """The transform preset a pretraining config used, if its free-form ``data`` section says
    (``data.preset``, ``data.transform`` / ``data.transform.preset``, ``data.multicrop.transform.preset``)."""
    data = cfg.get("data") if isinstance(cfg, Mapping) else None
    if not isinstance(data, Mapping):
        return None
    mc = data.get("multicrop")
    for cand in (data.get("preset"), data.get("transform"), mc.get("transform") if isinstance(mc, Mapping) else None):
        if isinstance(cand, Mapping):
            cand = cand.get("preset")
        if isinstance(cand, str) and cand:
            return cand
    return None


_MLP_W = re.compile(r"^mlp\.(\d+)\.weight$")


def head_from_state(sd: Mapping[str, Tensor], source: str) -> DINOHead:
    """Build a :class:`DINOHead` whose shapes are read off ``sd`` and load ``sd`` into it strictly."""
    idx = sorted(int(m.group(1)) for k in sd if (m := _MLP_W.match(k)))
    v_key = "last_layer.parametrizations.weight.original1"
    if not idx or v_key not in sd:
        raise EncoderLoadError(f"{source}: not a DINO head state (keys: {sorted(sd)[:8]} ...)")
    first, last = sd[f"mlp.{idx[0]}.weight"], sd[f"mlp.{idx[-1]}.weight"]
    head = DINOHead(int(first.shape[1]), int(sd[v_key].shape[0]), nlayers=len(idx),
                    hidden_dim=int(first.shape[0]) if len(idx) > 1 else 2048, bottleneck_dim=int(last.shape[0]),
                    mlp_bias=f"mlp.{idx[0]}.bias" in sd)
    report = shape_report({k: v.shape for k, v in head.state_dict().items()}, {k: v.shape for k, v in sd.items()})
    if any(report.values()):
        raise EncoderLoadError(format_report(f"{source}: head state does not match a DINO head", report))
    head.load_state_dict(dict(sd), strict=True)
    return head


def release_names() -> list[str]:
    return list_models(release=True)


def known_names() -> list[str]:
    return list_models()


def build_named(name: str, **model_kwargs: Any) -> nn.Module:
    """Random-init network of a registered name (:func:`defm_data.models.registry.create_model`)."""
    try:
        return create_model(name, **model_kwargs)
    except UnknownModelError:
        raise EncoderLoadError(f"unknown encoder name {name!r}: not a path and not one of {known_names()}") from None


def load_state_into(model: nn.Module, ckpt: str | os.PathLike,
                    source: str | None = None) -> dict[str, dict[str, Tensor]]:
    """Load a raw / release checkpoint file strictly into ``model``; returns the head states it also held."""
    src = source or str(ckpt)
    try:
        backbone, heads = split_heads(read_weights(ckpt))
    except WeightsError as e:
        raise EncoderLoadError(str(e)) from e
    if model_kind(model) == "cnn":
        load_release_state_dict(model, backbone, KEY_RENAMES, source=src)
    else:
        load_backbone_state_dict(model, backbone, strict=True, source=src)
    return heads


# ---------------------------------------------------------------------------------------------------------
# resolving a path

@dataclass
class Resolved:
    """What a path or name stands for, before anything is built."""

    kind: str  # "export" | "teacher_export" | "trainer_ckpt" | "weights" | "name"
    path: Path | None = None
    weights: Path | None = None
    name: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def _student_exports(run: Path) -> list[Path]:
    exp = run / "export"
    return sorted(p for p in exp.iterdir() if (p / EXPORT_CONFIG).is_file()) if exp.is_dir() else []


def resolve(name_or_path: str | os.PathLike, student: str | None = None) -> Resolved:
    p = Path(name_or_path)
    if p.is_file():
        if p.suffix == ".safetensors":
            for cfg_name, kind in ((EXPORT_CONFIG, "export"), (TEACHER_EXPORT_CONFIG, "teacher_export")):
                if (p.parent / cfg_name).is_file():
                    return Resolved(kind, p.parent, p)
            return Resolved("weights", p.parent, p)
        if p.name == TRAIN_FILE:  # a pretraining checkpoint's main file
            return Resolved("trainer_ckpt", p.parent)
        if p.suffix in (".pth", ".pt"):
            return Resolved("weights", p.parent, p)
        if p.name in (EXPORT_CONFIG, TEACHER_EXPORT_CONFIG):
            return resolve(p.parent, student)
        raise EncoderLoadError(f"{p}: not a checkpoint (.safetensors, .pth/.pt) nor an export's JSON")
    if p.is_dir():
        if (p / EXPORT_CONFIG).is_file():
            return Resolved("export", p)
        if (p / TRAIN_FILE).is_file():  # one pretraining checkpoint directory (ckpt-XXXXXXXX)
            return Resolved("trainer_ckpt", p)
        if (p / TEACHER_EXPORT_CONFIG).is_file():
            return Resolved("teacher_export", p)
        students = _student_exports(p)
        if students:
            if student is not None:
                match = [s for s in students if s.name == student]
                if not match:
                    raise EncoderLoadError(f"{p}: no exported student {student!r}; exported: "
                                           f"{[s.name for s in students]}")
                return Resolved("export", match[0])
            if len(students) == 1:
                return Resolved("export", students[0])
            raise EncoderLoadError(f"{p}: a distillation run with {len(students)} exported students "
                                   f"{[s.name for s in students]}; pass {p / 'export' / students[0].name} or "
                                   f"student='{students[0].name}'")
        if (p / "export" / TEACHER_EXPORT_CONFIG).is_file():
            return Resolved("teacher_export", p / "export")
        ck = find_latest(p)
        if ck is not None:
            return Resolved("trainer_ckpt", ck)
        raise EncoderLoadError(f"{p}: a directory with no {EXPORT_CONFIG}, {TEACHER_EXPORT_CONFIG}, export/ or "
                               "checkpoints/")
    if isinstance(name_or_path, str) and not any(sep in name_or_path for sep in ("/", os.sep)) \
            and p.suffix not in (".pth", ".pt", ".safetensors"):
        return Resolved("name", name=name_or_path)
    raise FileNotFoundError(f"defm_data/models/loading.py: {name_or_path}: no such file or directory")


def _infer_release_name(path: Path, name: str | None) -> str:
    if name:
        return name
    if is_model(path.stem):
        return path.stem
    raise EncoderLoadError(f"{path}: a raw checkpoint needs a model name to build the network; pass "
                           f"load_encoder(NAME, checkpoint='{path}') with NAME one of {release_names()} (or a "
                           "registry name), or name the file NAME.pth")


def _trainer_state(ckpt_dir: Path) -> dict[str, Any]:
    state = load_file(ckpt_dir / TRAIN_FILE)
    if "teacher" not in state or "config" not in state:
        raise EncoderLoadError(f"{ckpt_dir / TRAIN_FILE}: not a pretraining checkpoint (no teacher/config; a "
                               "distillation run exports its students under export/)")
    return state


def _vit_from_trainer_state(state: Mapping[str, Any], source: str) -> tuple[DinoVisionTransformer,
                                                                           dict[str, dict[str, Tensor]]]:
    model = build_vit(pretrain_vit_config(state["config"], drop_path=0.0))
    backbone, heads = split_heads(state["teacher"])
    load_backbone_state_dict(model, backbone, strict=True, source=source)
    return model.eval(), heads


# ---------------------------------------------------------------------------------------------------------
# public API

def _backbone_encoder(r: Resolved) -> tuple[Encoder, dict[str, Any]]:
    model, doc = read_backbone_export(r.path, r.weights)  # type: ignore[arg-type]
    enc = Encoder(model, kind="vit", name=str(doc["model"].get("arch") or "vit"),
                  preset=preset_from_train_config(doc.get("train_config")) or DEFAULT_PRESET,
                  source=str(r.weights or r.path), info={k: v for k, v in doc.items() if k != "train_config"})
    return enc, doc


def _export_encoder(r: Resolved) -> Encoder:
    model, doc = read_encoder_export(r.path, r.weights)  # type: ignore[arg-type]
    name = str(doc.get("student") or doc["model"].get("name") or r.path.name)  # type: ignore[union-attr]
    return Encoder(model, kind=model_kind(model), name=name, preset=str(doc.get("preset") or DEFAULT_PRESET),
                   input_size=doc.get("input_size"), source=str(r.path), info=doc)


def _named_encoder(name: str, checkpoint: str | os.PathLike | None, model_kwargs: Mapping[str, Any]) -> Encoder:
    model = build_named(name, **model_kwargs)
    src = f"{name} (random init)"
    if checkpoint is not None:
        load_state_into(model, checkpoint)
        src = str(checkpoint)
    # a released architecture is fed the way its authors feed it; everything else the way we train
    order = "release" if get_model(name).release else "metres"
    return Encoder(model.eval(), kind=model_kind(model), name=name, preset=DEFAULT_PRESET, source=src,
                   input_order=order)


def load_encoder(name_or_path: str | os.PathLike, *, checkpoint: str | os.PathLike | None = None,
                 preset: str | None = None, input_size: int | None = None, student: str | None = None,
                 device: Any = None, input_order: str | None = None, **model_kwargs: Any) -> Encoder:
    """A ready encoder in eval mode (see the module docstring for what ``name_or_path`` may be).

    ``checkpoint``: weights for a name (release ``.pth``, raw state dict, ``.safetensors``). ``preset``: override the
    transform preset. ``input_size``: override the native input side. ``student``: which student of a distillation
    run. ``input_order``: override ``release`` / ``metres``. ``model_kwargs``: constructor options for a name (e.g.
    ``width_mult=0.25``).
    """
    r = resolve(name_or_path, student)
    if model_kwargs and r.kind != "name":
        raise EncoderLoadError(f"{name_or_path}: constructor options {sorted(model_kwargs)} only apply to a name")
    if checkpoint is not None and r.kind not in ("name",):
        raise EncoderLoadError(f"{name_or_path}: checkpoint= only applies to a name (got a path already)")
    if r.kind == "export":
        enc = _export_encoder(r)
    elif r.kind == "teacher_export":
        enc, _ = _backbone_encoder(r)
    elif r.kind == "trainer_ckpt":
        state = _trainer_state(r.path)  # type: ignore[arg-type]
        model, _ = _vit_from_trainer_state(state, str(r.path))
        enc = Encoder(model, kind="vit", name=str(model.cfg.arch or "vit"),
                      preset=preset_from_train_config(state["config"]) or DEFAULT_PRESET, source=str(r.path),
                      info={"iteration": int(state.get("iteration", -1))})
    elif r.kind == "weights":
        enc = _named_encoder(_infer_release_name(r.weights, None), r.weights, {})  # type: ignore[arg-type]
    else:
        enc = _named_encoder(str(r.name), checkpoint, model_kwargs)
    if preset is not None:
        if preset not in PRESETS:
            raise EncoderLoadError(f"unknown preset {preset!r}; expected one of {PRESETS}")
        enc.preset = preset
    if input_size is not None:
        enc.input_size = check_input_size(input_size, enc.input_multiple, "input_size")
    if input_order is not None:
        enc = Encoder(enc.model, kind=enc.kind, name=enc.name, preset=enc.preset, input_size=enc.input_size,
                      input_order=input_order, source=enc.source, info=enc.info)
    if device is not None:
        enc = enc.to(device)
    return enc.eval()


@dataclass
class TeacherParts:
    """A frozen distillation teacher before its heads are chosen."""

    backbone: DinoVisionTransformer
    heads: dict[str, DINOHead]  # loaded heads ({} when the checkpoint has none); "ibot_head" absent = shared
    preset: str
    source: str
    train_config: dict[str, Any] | None = None


def load_teacher_parts(path: str | os.PathLike, *, model: str | None = None, preset: str | None = None,
                       **model_kwargs: Any) -> TeacherParts:
    """The teacher ViT (strictly loaded) and, where the checkpoint has them, its DINO / iBOT heads.

    ``path``: our pretraining run directory or checkpoint directory (backbone + heads), our backbone export (no
    heads), a ViT student export, or a released / raw ``.pth``/``.safetensors`` (``model`` = its name, e.g.
    ``defm_vit_l14``, else inferred from the file stem; ``model_kwargs`` go to its constructor). The preset is
    ``defm`` for the release.
    """
    p = Path(path)
    r = resolve(p)
    if r.kind == "teacher_export" and p.is_dir() and r.path == p / "export":
        ck = find_latest(p)  # a pretraining run: its latest checkpoint has the heads, the export has not
        if ck is not None:
            r = Resolved("trainer_ckpt", ck)
    if r.kind == "trainer_ckpt":
        state = _trainer_state(r.path)  # type: ignore[arg-type]
        backbone, head_sds = _vit_from_trainer_state(state, str(r.path))
        heads = {k: head_from_state(v, f"{r.path}:{k}") for k, v in head_sds.items()}
        return TeacherParts(backbone, heads, preset or preset_from_train_config(state["config"]) or DEFAULT_PRESET,
                            str(r.path), dict(state["config"]))
    if r.kind == "teacher_export":
        enc, doc = _backbone_encoder(r)
        return TeacherParts(enc.model, {}, preset or enc.preset, enc.source, doc.get("train_config"))
    if r.kind == "export":
        enc = _export_encoder(r)
        if enc.kind != "vit":
            raise EncoderLoadError(f"{r.path}: a {enc.kind} export cannot be a teacher (the teacher is a ViT)")
        return TeacherParts(enc.model, {}, preset or enc.preset, enc.source)
    if r.kind == "weights":
        name = _infer_release_name(r.weights, model)  # type: ignore[arg-type]
        vit = build_named(name, **model_kwargs)
        if not isinstance(vit, DinoVisionTransformer):
            raise EncoderLoadError(f"{name}: the teacher must be a ViT, not a {type(vit).__name__}")
        head_sds = load_state_into(vit, r.weights)  # type: ignore[arg-type]
        heads = {k: head_from_state(v, f"{r.weights}:{k}") for k, v in head_sds.items()}
        return TeacherParts(vit.eval(), heads, preset or DEFAULT_PRESET, str(r.weights))
    raise EncoderLoadError(f"{path}: a teacher must be a checkpoint or export path, not a name (random teachers: "
                           "pass a module to distill(teacher=...))")


__all__ = ["Encoder", "EncoderLoadError", "RELEASE_VIT_MODELS", "TeacherParts", "build_named", "export_encoder",
           "head_from_state", "load_encoder", "load_state_into", "load_teacher_parts", "model_kind",
           "read_weights", "release_vit", "split_heads"]
