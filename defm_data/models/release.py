"""Released DeFM models: their architectures (registered as ``defm_<name>``), the CNN checkpoints' key layout,
and strict loading with a report of what did not match.

Released ViTs (``defm/configs/defm_vit_*.yaml``): :data:`RELEASE_VIT_MODELS` gives each one's arch and the options
that differ from :class:`~defm_data.models.vit.ViTConfig`'s defaults; :data:`RELEASE_VIT_COMMON` what they share.
Their checkpoints load through :func:`~defm_data.models.weights.remap_release_state_dict`.

Assumed layout of ``leggedrobotics/defm`` ``defm_<student>.pth`` (hub names in :data:`RELEASE_CNN_MODELS`), read
off the release's module definitions (``defm/models/{resnet,regnet,efficientnet}_bifpn.py``, ``defm/models/bifpn.py``,
``defm/configs/*.yaml``; no checkpoint was available to inspect). The release saves the state dict of its
``*BiFPN`` module, possibly wrapped as ``{"model": state_dict}`` (its loader unwraps that key):

    backbone.<torchvision path>                 torchvision network wrapped by create_feature_extractor, BatchNorm
                                                swapped for GroupNorm (so weight/bias only, no running stats), and
                                                only the modules up to the C5 tap: no ``fc`` (ResNet, RegNet), no
                                                ``features.7``/``features.8``/``classifier`` (EfficientNet)
    fpn.proj.{0,1,2}.{weight,bias}              1x1 conv C_i -> W                  (W, C_i, 1, 1), (W,)
    fpn.blocks.0.fuse_topdown.{0,1}.weights     top-down fusion of level 0, 1      (2,)
    fpn.blocks.0.fuse_bottomup.{0,1}.weights    bottom-up fusion of level 1, 2     (2,)
    fpn.blocks.0.convs.{0,1,2}.{weight,bias}    3x3 conv per output level          (W, W, 3, 3), (W,)
    norm_cls.{weight,bias}                      LayerNorm of the pooled C5         (C5,)
    norm_patch.{weight,bias}                    LayerNorm of P3/P4/P5 (shared)     (W,)

W is the BiFPN width of the release config (``students.CNN_STUDENTS``). Our :class:`~.students.CNNStudent` uses these
same module names (``backbone``, ``fpn``, ``norm_cls``, ``norm_patch``), so no parameter needs renaming; the one
explicit rename table, :data:`~defm_data.models.weights.KEY_RENAMES`, only strips training wrappers (DDP
``module.``, ``torch.compile`` ``_orig_mod.``). :func:`release_cnn_layout` writes the layout above down as
{key: shape} from a plain torchvision network plus the BiFPN/norm table, independently of
:class:`~.students.CNNStudent`.

Never unpickles: ``.pth`` files are read with ``torch.load(weights_only=True)``.
"""
from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Any, Mapping, Sequence

from torch import Tensor, nn

from ..errors import DefmError
from .cnn import FAMILY_TAPS, backbone_spec
from .registry import register_model
from .students import CNN_STUDENTS, make_cnn_student
from .vit import DinoVisionTransformer, build_vit
from .weights import KEY_RENAMES, read_weights, rename_keys, unwrap_state_dict

#: release hub / file name (``<name>.pth``) -> our student name
RELEASE_CNN_MODELS: dict[str, str] = {
    f"defm_{name}": name
    for name in (
        "resnet18", "resnet34", "resnet50",
        "regnet_y_400mf", "regnet_y_800mf", "regnet_y_1_6gf",
        "efficientnet_b0", "efficientnet_b2", "efficientnet_b4", "efficientnet_b6",
    )
}

#: released DeFM ViTs: arch and the options that differ from ViTConfig's defaults
RELEASE_VIT_MODELS: dict[str, tuple[str, dict[str, Any]]] = {
    "defm_vit_s14": ("vit_small14", {"ffn": "swiglu"}),
    "defm_vit_l14": ("vit_large14", {"ffn": "swiglu"}),
}
#: what every released ViT shares (patch 14, LayerScale 1e-5, biases, no registers, 16x16 pos-embed grid, offset 0.1)
RELEASE_VIT_COMMON: dict[str, Any] = {"patch_size": 14, "img_size": 224, "layerscale": 1e-5, "n_registers": 0,
                                      "interpolate_offset": 0.1, "interpolate_antialias": False, "drop_path": 0.0}

#: torchvision modules past the C5 tap, absent from the release (create_feature_extractor never reaches them)
_DROPPED_MODULES: dict[str, tuple[str, ...]] = {
    "resnet": ("fc",),
    "regnet": ("fc",),
    "efficientnet": ("features.7", "features.8", "classifier"),
}
_BATCHNORM_BUFFERS = ("running_mean", "running_var", "num_batches_tracked")


class ReleaseLoadError(DefmError, ValueError):
    """A checkpoint does not match the model key for key and shape for shape."""

    def __init__(self, source: str, missing: list[str], unexpected: list[str],
                 mismatched: list[tuple[str, tuple[int, ...], tuple[int, ...]]], limit: int = 40):
        self.missing, self.unexpected, self.mismatched = missing, unexpected, mismatched

        def block(title: str, rows: list[str]) -> str:
            if not rows:
                return ""
            more = f"\n    ... and {len(rows) - limit} more" if len(rows) > limit else ""
            return f"\n  {title} ({len(rows)}):\n    " + "\n    ".join(rows[:limit]) + more

        msg = (
            f"defm_data/models/release.py: {source} does not match the model strictly"
            + block("missing from the checkpoint", missing)
            + block("unexpected in the checkpoint", unexpected)
            + block("shape mismatch (checkpoint vs model)",
                    [f"{k}: {tuple(a)} vs {tuple(b)}" for k, a, b in mismatched])
        )
        super().__init__(msg)


def load_release_state_dict(model: nn.Module, sd: Any, renames: Sequence[tuple[str, str]] = KEY_RENAMES,
                            source: str = "state dict") -> None:
    """Unwrap ``{"model": ...}``, rename with ``renames``, and load strictly into ``model``.

    Raises :class:`ReleaseLoadError` naming every missing, unexpected and shape-mismatched key before anything is
    copied, so a failed load leaves ``model`` untouched.
    """
    ckpt = rename_keys(unwrap_state_dict(sd, source), renames)
    own = model.state_dict()
    missing = sorted(k for k in own if k not in ckpt)
    unexpected = sorted(k for k in ckpt if k not in own)
    mismatched = sorted(
        (k, tuple(ckpt[k].shape), tuple(own[k].shape)) for k in own if k in ckpt and ckpt[k].shape != own[k].shape
    )
    if missing or unexpected or mismatched:
        raise ReleaseLoadError(source, missing, unexpected, mismatched)
    model.load_state_dict(ckpt, strict=True)


def read_checkpoint(path: str | Path) -> dict[str, Tensor]:
    """Tensors of a ``.safetensors`` or ``.pth`` file (the latter with ``weights_only=True``: never unpickles code)."""
    return unwrap_state_dict(read_weights(path), str(path))


def release_vit(name: str, **overrides: Any) -> DinoVisionTransformer:
    """The released ViT architecture ``name`` (random init); ``overrides`` change single options (tests)."""
    arch, opts = RELEASE_VIT_MODELS[name]
    return build_vit(arch, **{**RELEASE_VIT_COMMON, **opts, **overrides})


def student_name(name: str) -> str:
    """Our student name for a release name (``defm_resnet18`` -> ``resnet18``); our names pass through."""
    if name in RELEASE_CNN_MODELS:
        return RELEASE_CNN_MODELS[name]
    if name in CNN_STUDENTS:
        return name
    raise KeyError(
        f"defm_data/models/release.py: {name!r} is not a released DeFM CNN; known: {sorted(RELEASE_CNN_MODELS)}"
    )


def load_release_cnn(name: str, path: str | Path) -> nn.Module:
    """Build the full-size student for a release name and load ``path`` into it strictly."""
    model = make_cnn_student(CNN_STUDENTS[student_name(name)])
    load_release_state_dict(model, read_checkpoint(path), source=str(path))
    return model


def _tap_channels(tv_sd: Mapping[str, Tensor], prefix: str) -> int:
    # each tapped stage ends with a norm after its last conv; that norm's weight length is the stage's width
    last = [k for k, v in tv_sd.items() if k.startswith(prefix + ".") and k.endswith(".weight") and v.ndim == 1]
    if not last:
        raise KeyError(f"defm_data/models/release.py: no norm weight under {prefix!r}")
    return int(tv_sd[last[-1]].shape[0])


def release_cnn_layout(name: str) -> dict[str, tuple[int, ...]]:
    """{key: shape} of the released checkpoint ``name`` (release or student name), written from the layout in the
    module docstring: a plain torchvision network's keys (BatchNorm buffers and post-C5 modules dropped) under
    ``backbone.``, then the BiFPN and norm tables."""
    spec = CNN_STUDENTS[student_name(name)]
    family = backbone_spec(spec.backbone).family
    tv_sd = backbone_spec(spec.backbone).builder(weights=None).state_dict()
    dropped = _DROPPED_MODULES[family]
    layout: dict[str, tuple[int, ...]] = {}
    for key, value in tv_sd.items():
        if key.rsplit(".", 1)[-1] in _BATCHNORM_BUFFERS or any(key.startswith(m + ".") for m in dropped):
            continue
        layout[f"backbone.{key}"] = tuple(value.shape)
    channels = [_tap_channels(tv_sd, tap) for tap in FAMILY_TAPS[family]]
    w = spec.bifpn_width
    for i, c in enumerate(channels):
        layout[f"fpn.proj.{i}.weight"] = (w, c, 1, 1)
        layout[f"fpn.proj.{i}.bias"] = (w,)
    for i in range(len(channels) - 1):
        layout[f"fpn.blocks.0.fuse_topdown.{i}.weights"] = (2,)
        layout[f"fpn.blocks.0.fuse_bottomup.{i}.weights"] = (2,)
    for i in range(len(channels)):
        layout[f"fpn.blocks.0.convs.{i}.weight"] = (w, w, 3, 3)
        layout[f"fpn.blocks.0.convs.{i}.bias"] = (w,)
    layout["norm_cls.weight"] = layout["norm_cls.bias"] = (channels[-1],)
    layout["norm_patch.weight"] = layout["norm_patch.bias"] = (w,)
    return layout


for _name in RELEASE_VIT_MODELS:
    register_model(_name, partial(release_vit, _name), kind="vit", release=True)
for _name, _student in RELEASE_CNN_MODELS.items():
    register_model(_name, partial(make_cnn_student, CNN_STUDENTS[_student]), kind="cnn", release=True)
