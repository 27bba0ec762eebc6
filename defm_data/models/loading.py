"""Ready-to-use encoders: ``load_encoder(name_or_path)`` for our exports, our training runs and the released layout.

What ``name_or_path`` may be (never a download; every file is read with ``weights_only`` / safetensors):

* a distilled-student export directory (``model.json`` + ``model.safetensors``, written by :func:`export_encoder`),
  its ``.safetensors`` file, or a distillation run directory (``<run>/export/<student>/``; with several students
  pass ``<run>/export/<student>`` or ``student=``);
* a pretraining export (``teacher_backbone.json`` + ``.safetensors``, see :mod:`defm_data.train.checkpoint`), its
  ``.safetensors`` file, or a pretraining run directory (its ``export/``);
* a released DeFM name with ``checkpoint=PATH`` (``load_encoder("defm_vit_s14", checkpoint="defm_vit_s14.pth")``),
  or the ``.pth`` itself when its file stem is a release name. ViTs go through
  :func:`~defm_data.models.vit.remap_release_state_dict` (chunked blocks, ``w12``/``w3``, mask token), CNNs through
  :mod:`defm_data.models.release`; both load strictly and list every missing / unexpected / mis-shaped key;
* a registry name (student registry: ``resnet18``, ``vit_s14`` ...; ViT archs: ``vit_small14`` ...) for a random
  initialisation (tests), with ``**model_kwargs`` passed to the constructor and optionally ``checkpoint=`` to load.

The returned :class:`Encoder` holds the network, its kind (``vit`` / ``cnn``), its transform preset (``defm`` for the
released weights and, unless the export says otherwise, ours) and its native input size. ``encoder(x)`` gives the
global feature (normalised cls token of a ViT, LayerNorm'd pooled C5 of a CNN); ``encoder.features(x)`` the full
``{"global", "dense"}`` dict of :func:`~defm_data.models.students.student_outputs`.

:func:`load_teacher_parts` is the distillation teacher's loader: the same sources, plus the DINO / iBOT heads when
the checkpoint has them (our trainer's checkpoints do; a backbone export or a released ``.pth`` usually does not).
"""
from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import Tensor, nn

from .heads import DINOHead
from .students import CNNStudent, create_student, list_students, student_outputs
from .vit import ARCHS, DinoVisionTransformer, ViTConfig, build_vit, load_backbone_state_dict
from ..errors import DefmError

ENCODER_FORMAT = "defm-encoder"
ENCODER_FORMAT_VERSION = 1
EXPORT_WEIGHTS = "model.safetensors"
EXPORT_CONFIG = "model.json"
#: the pretraining trainer's backbone export (defm_data.train.checkpoint.EXPORT_*; repeated to keep imports light)
TEACHER_EXPORT_WEIGHTS = "teacher_backbone.safetensors"
TEACHER_EXPORT_CONFIG = "teacher_backbone.json"
DEFAULT_PRESET = "defm"
CNN_DEFAULT_INPUT = 256  # the CNN students' distillation crop (16x16 F/16 map)

#: released DeFM ViTs (``defm/configs/defm_vit_*.yaml``): arch and the options that differ from ViTConfig's defaults
RELEASE_VIT_MODELS: dict[str, tuple[str, dict[str, Any]]] = {
    "defm_vit_s14": ("vit_small14", {"ffn": "swiglu"}),
    "defm_vit_l14": ("vit_large14", {"ffn": "swiglu"}),
}
#: what every released ViT shares (patch 14, LayerScale 1e-5, biases, no registers, 16x16 pos-embed grid, offset 0.1)
RELEASE_VIT_COMMON: dict[str, Any] = {"patch_size": 14, "img_size": 224, "layerscale": 1e-5, "n_registers": 0,
                                      "interpolate_offset": 0.1, "interpolate_antialias": False, "drop_path": 0.0}


class EncoderLoadError(DefmError, ValueError):
    """A path or name that cannot be turned into an encoder; the message names the file and the reason."""


# ---------------------------------------------------------------------------------------------------------
# the encoder wrapper

def model_kind(model: nn.Module) -> str:
    if isinstance(model, CNNStudent):
        return "cnn"
    if isinstance(model, DinoVisionTransformer):
        return "vit"
    raise TypeError(f"defm_data/models/loading.py: not an encoder (CNNStudent or DinoVisionTransformer): "
                    f"{type(model).__name__}")


class Encoder(nn.Module):
    """An encoder with what is needed to feed it: ``kind``, ``preset`` (:class:`~defm_data.data.transforms.Log1p3Transform`
    preset), ``input_size`` (native square input side), ``input_multiple`` (patch size / 32), ``embed_dim``."""

    def __init__(self, model: nn.Module, *, name: str, preset: str = DEFAULT_PRESET, input_size: int | None = None,
                 source: str = "", info: Mapping[str, Any] | None = None):
        super().__init__()
        self.model = model
        self.kind = model_kind(model)
        self.name = name
        self.preset = preset
        self.source = source
        self.info = dict(info or {})
        if self.kind == "vit":
            self.input_multiple = int(model.patch_size)
            self.embed_dim = int(model.embed_dim)
            self.dense_dim = int(model.embed_dim)
            default_size = int(model.cfg.img_size)
        else:
            from .bifpn import INPUT_MULTIPLE

            self.input_multiple = INPUT_MULTIPLE
            self.embed_dim = int(model.embed_dim)
            self.dense_dim = int(model.dense_dim)
            default_size = CNN_DEFAULT_INPUT
        self.input_size = int(input_size or default_size)
        if self.input_size % self.input_multiple:
            raise EncoderLoadError(f"{source or name}: input size {self.input_size} is not a multiple of "
                                   f"{self.input_multiple}")

    @property
    def transform(self):
        from ..data.transforms import Log1p3Transform

        return Log1p3Transform(self.preset)

    def forward(self, x: Tensor) -> Tensor:
        """(B, 3, H, W) normalised input → (B, D) global feature."""
        return self.features(x)["global"]

    def features(self, x: Tensor) -> dict[str, Any]:
        return student_outputs(self.model, x)

    @torch.no_grad()
    def prepare(self, depths: Any, size: int | None = None, mode: str = "resize") -> Tensor:
        """Metric depth (a list of (H, W) arrays or a (B, H, W) array, metres, 0 = hole) → the (B, 3, S, S) input
        (nearest resize of the metres, then the preset; see :func:`defm_data.eval.embed.prepare_depth`)."""
        from ..eval.embed import prepare_depth

        p = next(self.model.parameters())
        return prepare_depth(depths, size or self.input_size, self.preset, mode=mode).to(p.device)

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "kind": self.kind, "preset": self.preset, "input_size": self.input_size,
                "embed_dim": self.embed_dim, "dense_dim": self.dense_dim, "source": self.source}

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self.describe().items())


# ---------------------------------------------------------------------------------------------------------
# our export format (distilled students; any encoder)

def encoder_config(model: nn.Module, name: str) -> dict[str, Any]:
    """Everything needed to rebuild ``model`` (its registry name and constructor options)."""
    kind = model_kind(model)
    if kind == "cnn":
        cfg = dict(model.config)
        return {"kind": "cnn", "name": cfg.pop("name"), "options": cfg}
    vit_cfg = model.cfg.to_json()
    vit_cfg["drop_path"] = 0.0  # inference: drop path never applies
    return {"kind": "vit", "name": name, "vit": vit_cfg}


def build_from_config(cfg: Mapping[str, Any], where: str = "config") -> nn.Module:
    kind = cfg.get("kind")
    if kind == "cnn":
        return create_student(str(cfg["name"]), **dict(cfg.get("options", {})))
    if kind == "vit":
        return build_vit(ViTConfig.from_json(cfg["vit"]))
    raise EncoderLoadError(f"{where}: unknown encoder kind {kind!r} (expected 'cnn' or 'vit')")


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(text)
    os.replace(tmp, path)


def export_encoder(out_dir: str | os.PathLike, model: nn.Module, *, name: str, preset: str = DEFAULT_PRESET,
                   input_size: int | None = None, meta: Mapping[str, Any] | None = None) -> Path:
    """Write ``model.safetensors`` (the state dict, our key layout = the release's) and ``model.json``."""
    from safetensors.torch import save_file

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().to("cpu").contiguous().clone() for k, v in model.state_dict().items()}
    tmp = out / (EXPORT_WEIGHTS + ".part")
    save_file(tensors, str(tmp), metadata={"format": ENCODER_FORMAT})
    os.replace(tmp, out / EXPORT_WEIGHTS)
    doc = {"format": ENCODER_FORMAT, "version": ENCODER_FORMAT_VERSION, "model": encoder_config(model, name),
           "preset": preset, "input_size": int(input_size) if input_size else None, **dict(meta or {})}
    _atomic_text(out / EXPORT_CONFIG, json.dumps(doc, indent=2) + "\n")
    return out / EXPORT_WEIGHTS


def _strict_load(model: nn.Module, sd: Mapping[str, Tensor], source: str) -> None:
    from .release import load_release_state_dict

    if isinstance(model, DinoVisionTransformer):
        load_backbone_state_dict(model, sd, strict=True, source=source)
    else:
        load_release_state_dict(model, dict(sd), source=source)


def _read_export(d: Path, weights: Path | None = None) -> Encoder:
    from safetensors.torch import load_file

    cfg_path = d / EXPORT_CONFIG
    w = weights or d / EXPORT_WEIGHTS
    if not w.is_file():
        raise EncoderLoadError(f"{d}: {EXPORT_CONFIG} present but {w.name} is missing")
    try:
        doc = json.loads(cfg_path.read_text())
    except json.JSONDecodeError as e:
        raise EncoderLoadError(f"{cfg_path}: not valid JSON ({e})") from e
    if doc.get("format") != ENCODER_FORMAT or int(doc.get("version", 0)) > ENCODER_FORMAT_VERSION:
        raise EncoderLoadError(f"{cfg_path}: not a {ENCODER_FORMAT} v<={ENCODER_FORMAT_VERSION} export "
                               f"(format={doc.get('format')!r}, version={doc.get('version')!r})")
    model = build_from_config(doc["model"], str(cfg_path))
    _strict_load(model, load_file(str(w)), str(w))
    name = str(doc.get("student") or doc["model"].get("name") or d.name)
    return Encoder(model.eval(), name=name, preset=str(doc.get("preset") or DEFAULT_PRESET),
                   input_size=doc.get("input_size"), source=str(d), info=doc)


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


def _read_teacher_export(d: Path, weights: Path | None = None) -> tuple[DinoVisionTransformer, dict[str, Any]]:
    from safetensors.torch import load_file

    cfg_path = d / TEACHER_EXPORT_CONFIG
    w = weights or d / TEACHER_EXPORT_WEIGHTS
    if not w.is_file():
        raise EncoderLoadError(f"{d}: {TEACHER_EXPORT_CONFIG} present but {w.name} is missing")
    doc = json.loads(cfg_path.read_text())
    vit_cfg = dict(doc["model"])
    vit_cfg["drop_path"] = 0.0
    model = build_vit(vit_cfg)
    load_backbone_state_dict(model, load_file(str(w)), strict=True, source=str(w))
    return model.eval(), doc


# ---------------------------------------------------------------------------------------------------------
# released / raw state dicts

_HEADS = ("dino_head", "ibot_head")
_WN_RENAMES = (("last_layer.weight_g", "last_layer.parametrizations.weight.original0"),
               ("last_layer.weight_v", "last_layer.parametrizations.weight.original1"))


def read_weights(path: str | os.PathLike) -> dict[str, Any]:
    """A ``.safetensors`` file, or a ``.pth``/``.pt`` read with ``torch.load(weights_only=True)`` (never unpickles
    code). Returns the loaded mapping as it is (wrappers included)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"defm_data/models/loading.py: no checkpoint at {p}")
    if p.suffix == ".safetensors":
        from safetensors.torch import load_file

        return dict(load_file(str(p)))
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # the unpickler's message does not name the file
        raise EncoderLoadError(f"{p}: cannot read as a weights-only checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(obj, Mapping):
        raise EncoderLoadError(f"{p}: holds a {type(obj).__name__}, not a state dict")
    return dict(obj)


def split_heads(sd: Mapping[str, Any]) -> tuple[dict[str, Tensor], dict[str, dict[str, Tensor]]]:
    """(backbone state dict, {"dino_head": sd, "ibot_head": sd}) from a release / DINOv2 / our trainer's state.

    Unwraps ``{"model"|"teacher"|"state_dict": ...}``, strips ``module.``; a full SSL checkpoint holding both
    ``student.*`` and ``teacher.*`` keys gives its teacher. Head keys (``dino_head.*``, ``ibot_head.*``) are split
    off with DINOv2's old weight-norm names (``weight_g``/``weight_v``) renamed to ours; everything else is left to
    :func:`~defm_data.models.vit.remap_release_state_dict` (``backbone.`` prefix, chunked blocks).
    """
    for wrapper in ("model", "teacher", "state_dict"):
        if wrapper in sd and isinstance(sd[wrapper], Mapping):
            sd = sd[wrapper]
    out = dict(sd)
    if any(k.startswith("teacher.") for k in out):
        out = {k[len("teacher."):]: v for k, v in out.items() if k.startswith("teacher.")}
    if out and all(k.startswith("module.") for k in out):
        out = {k[len("module."):]: v for k, v in out.items()}
    heads: dict[str, dict[str, Tensor]] = {}
    backbone: dict[str, Tensor] = {}
    for k, v in out.items():
        head = k.split(".", 1)[0]
        if head in _HEADS:
            rest = k[len(head) + 1:]
            for old, new in _WN_RENAMES:
                if rest == old:
                    rest = new
            heads.setdefault(head, {})[rest] = v
        else:
            backbone[k] = v
    return backbone, heads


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
    own = head.state_dict()
    missing, unexpected = sorted(set(own) - set(sd)), sorted(set(sd) - set(own))
    mism = sorted(f"{k}: checkpoint {tuple(sd[k].shape)} vs model {tuple(own[k].shape)}"
                  for k in set(own) & set(sd) if tuple(sd[k].shape) != tuple(own[k].shape))
    if missing or unexpected or mism:
        raise EncoderLoadError(f"{source}: head state does not match a DINO head: missing {missing}, unexpected "
                               f"{unexpected}, shape mismatch {mism}")
    head.load_state_dict(dict(sd), strict=True)
    return head


def release_vit(name: str, **overrides: Any) -> DinoVisionTransformer:
    """The released ViT architecture ``name`` (random init)."""
    if name not in RELEASE_VIT_MODELS:
        raise EncoderLoadError(f"unknown released ViT {name!r}; known: {sorted(RELEASE_VIT_MODELS)}")
    arch, opts = RELEASE_VIT_MODELS[name]
    return build_vit(arch, **{**RELEASE_VIT_COMMON, **opts, **overrides})


def _release_cnn_names() -> dict[str, str]:
    from .release import RELEASE_CNN_MODELS

    return RELEASE_CNN_MODELS


def release_names() -> list[str]:
    return sorted([*RELEASE_VIT_MODELS, *_release_cnn_names()])


def known_names() -> list[str]:
    return sorted({*release_names(), *list_students(), *ARCHS})


def build_named(name: str, **model_kwargs: Any) -> nn.Module:
    """Random-init network for a release name, a student registry name or a ViT arch name."""
    if name in RELEASE_VIT_MODELS:
        return release_vit(name, **model_kwargs)
    if name in _release_cnn_names():
        return create_student(_release_cnn_names()[name], **model_kwargs)
    if name in list_students():
        return create_student(name, **model_kwargs)
    if name in ARCHS:
        return build_vit(name, **model_kwargs)
    raise EncoderLoadError(f"unknown encoder name {name!r}: not a path and not one of {known_names()}")


def load_state_into(model: nn.Module, ckpt: str | os.PathLike, source: str | None = None) -> dict[str, dict[str, Tensor]]:
    """Load a raw / release checkpoint file strictly into ``model``; returns the head states it also held."""
    src = source or str(ckpt)
    backbone, heads = split_heads(read_weights(ckpt))
    if isinstance(model, CNNStudent):
        from .release import KEY_RENAMES, load_release_state_dict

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
        if p.name == "train.pt":  # a pretraining checkpoint's main file
            return Resolved("trainer_ckpt", p.parent)
        if p.suffix in (".pth", ".pt"):
            return Resolved("weights", p.parent, p)
        if p.name in (EXPORT_CONFIG, TEACHER_EXPORT_CONFIG):
            return resolve(p.parent, student)
        raise EncoderLoadError(f"{p}: not a checkpoint (.safetensors, .pth/.pt) nor an export's JSON")
    if p.is_dir():
        if (p / EXPORT_CONFIG).is_file():
            return Resolved("export", p)
        if (p / "train.pt").is_file():  # one pretraining checkpoint directory (ckpt-XXXXXXXX)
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
        from ..train.checkpoint import find_latest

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
    if path.stem in known_names():
        return path.stem
    raise EncoderLoadError(f"{path}: a raw checkpoint needs a model name to build the network; pass "
                           f"load_encoder(NAME, checkpoint='{path}') with NAME one of {release_names()} (or a "
                           "registry name), or name the file NAME.pth")


def _trainer_state(ckpt_dir: Path) -> dict[str, Any]:
    from ..train.checkpoint import TRAIN_FILE, load_file

    state = load_file(ckpt_dir / TRAIN_FILE)
    if "teacher" not in state or "config" not in state:
        raise EncoderLoadError(f"{ckpt_dir / TRAIN_FILE}: not a pretraining checkpoint (no teacher/config; a "
                               "distillation run exports its students under export/)")
    return state


def _vit_from_trainer_state(state: Mapping[str, Any], source: str) -> tuple[DinoVisionTransformer,
                                                                           dict[str, dict[str, Tensor]]]:
    from ..train.meta_arch import backbone_config

    model = build_vit(backbone_config(state["config"], drop_path=0.0))
    backbone, heads = split_heads(state["teacher"])
    load_backbone_state_dict(model, backbone, strict=True, source=source)
    return model.eval(), heads


# ---------------------------------------------------------------------------------------------------------
# public API

def load_encoder(name_or_path: str | os.PathLike, *, checkpoint: str | os.PathLike | None = None,
                 preset: str | None = None, input_size: int | None = None, student: str | None = None,
                 device: str | torch.device | None = None, **model_kwargs: Any) -> Encoder:
    """A ready encoder in eval mode (see the module docstring for what ``name_or_path`` may be).

    ``checkpoint``: weights for a name (release ``.pth``, raw state dict, ``.safetensors``). ``preset``: override the
    transform preset. ``input_size``: override the native input side. ``student``: which student of a distillation
    run. ``model_kwargs``: constructor options for a name (e.g. ``width_mult=0.25``).
    """
    r = resolve(name_or_path, student)
    if model_kwargs and r.kind != "name":
        raise EncoderLoadError(f"{name_or_path}: constructor options {sorted(model_kwargs)} only apply to a name")
    if checkpoint is not None and r.kind != "name":
        raise EncoderLoadError(f"{name_or_path}: checkpoint= only applies to a name (got a path already)")
    if r.kind == "export":
        enc = _read_export(r.path, r.weights)  # type: ignore[arg-type]
    elif r.kind == "teacher_export":
        model, doc = _read_teacher_export(r.path, r.weights)  # type: ignore[arg-type]
        enc = Encoder(model, name=str(doc["model"].get("arch") or "vit"),
                      preset=preset_from_train_config(doc.get("train_config")) or DEFAULT_PRESET,
                      source=str(r.weights or r.path), info={k: v for k, v in doc.items() if k != "train_config"})
    elif r.kind == "trainer_ckpt":
        state = _trainer_state(r.path)  # type: ignore[arg-type]
        model, _ = _vit_from_trainer_state(state, str(r.path))
        enc = Encoder(model, name=str(model.cfg.arch or "vit"),
                      preset=preset_from_train_config(state["config"]) or DEFAULT_PRESET, source=str(r.path),
                      info={"iteration": int(state.get("iteration", -1))})
    elif r.kind == "weights":
        name = _infer_release_name(r.weights, None)  # type: ignore[arg-type]
        return load_encoder(name, checkpoint=r.weights, preset=preset, input_size=input_size, device=device)
    else:
        name = str(r.name)
        model = build_named(name, **model_kwargs)
        src = f"{name} (random init)"
        if checkpoint is not None:
            load_state_into(model, checkpoint)
            src = str(checkpoint)
        enc = Encoder(model.eval(), name=name, preset=DEFAULT_PRESET, source=src)
    if preset is not None:
        from ..data.transforms import PRESETS

        if preset not in PRESETS:
            raise EncoderLoadError(f"unknown preset {preset!r}; expected one of {PRESETS}")
        enc.preset = preset
    if input_size is not None:
        if int(input_size) % enc.input_multiple:
            raise EncoderLoadError(f"input_size {input_size} is not a multiple of {enc.input_multiple}")
        enc.input_size = int(input_size)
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
        from ..train.checkpoint import find_latest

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
        backbone, doc = _read_teacher_export(r.path, r.weights)  # type: ignore[arg-type]
        return TeacherParts(backbone, {}, preset or preset_from_train_config(doc.get("train_config")) or DEFAULT_PRESET,
                            str(r.weights or r.path), doc.get("train_config"))
    if r.kind == "export":
        enc = _read_export(r.path, r.weights)  # type: ignore[arg-type]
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
