"""The distillation students: the CNN+BiFPN student module and the student names of the model registry.

    model = create_student("resnet18")                     # full size, as released
    model = create_student("resnet18", width_mult=0.25)    # narrow, for CPU tests (cannot load released weights)
    model = create_student("vit_s14")                      # a ViT student (defm_data.models.vit, SwiGLU)

CNN student (reference §1 "CNN students"; names match the released checkpoints, see release.py):

* ``backbone``   torchvision network with GroupNorm, cut at the C5 tap by ``create_feature_extractor``
* ``fpn``        :class:`~defm_data.models.bifpn.BiFPN` over C3/C4/C5 (the release calls it ``fpn``)
* ``norm_cls``   LayerNorm(C5, eps 1e-6) on the average-pooled *backbone* C5 map (not the BiFPN's)
* ``norm_patch`` LayerNorm(W, eps 1e-6) over channels, one module shared by P3, P4 and P5

``forward(x)`` returns ``{"global": (B, C5), "dense": {"p3": (B, W, H/8, W/8), "p4": ... H/16, "p5": ... H/32}}``;
``p4`` is the map matched to the teacher's patch tokens (iBOT loss): a 256x256 crop gives 16x16, the ViT-L/14 grid
at 224. ``forward_no_bifpn(x)`` returns the same structure with the raw backbone taps as ``dense``.
:func:`student_outputs` gives ViT students the same format (``p4`` = their patch-token grid), so a
distillation loop needs no branches.

Parameter counts (:func:`~defm_data.models.measure.count_parameters`) are everything the student holds: the
backbone up to the C5 tap (no classifier; for EfficientNet also no ``features.7``/``features.8``), the BiFPN and the
two LayerNorms, the interpretation that reproduces the paper's table (the figures: ``docs/models.md``).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any

from torch import Tensor, nn

from .bifpn import INPUT_MULTIPLE, BiFPN
from .cnn import TAP_NAMES, backbone_spec, build_tapped_backbone, scale_width
from .measure import count_parameters
from .registry import UnknownModelError, get_model, list_models, register_model
from .vit import build_vit

LN_EPS = 1e-6
DENSE_KEYS: tuple[str, str, str] = ("p3", "p4", "p5")


def list_students() -> list[str]:
    """Every registered student name (what a distillation config's ``students:`` accepts)."""
    return list_models(student=True)


def create_student(name: str, **kwargs: Any) -> nn.Module:
    """Build the student ``name`` with random init (never downloads anything)."""
    if name not in list_students():
        raise UnknownModelError(f"unknown student {name!r}; known: {list_students()}")
    return get_model(name).constructor(**kwargs)


@dataclass(frozen=True)
class CNNStudentSpec:
    name: str
    backbone: str
    bifpn_width: int  # the released model's BiFPN width (defm/configs/*.yaml ``out_channels``)
    paper_params_m: float | None  # DeFM paper, Tab. (kNN/linear) "Params (M)"; None where the paper gives none


CNN_STUDENTS: dict[str, CNNStudentSpec] = {
    s.name: s
    for s in [
        CNNStudentSpec("resnet18", "resnet18", 128, 11.7),
        # The paper lists 21.8 M; the released config uses width 256 (23.29 M). Width 128 would give 21.84 M.
        CNNStudentSpec("resnet34", "resnet34", 256, 21.8),
        CNNStudentSpec("resnet50", "resnet50", 256, 26.2),
        CNNStudentSpec("regnet_y_400mf", "regnet_y_400mf", 64, 4.1),
        CNNStudentSpec("regnet_y_800mf", "regnet_y_800mf", 128, 6.3),
        CNNStudentSpec("regnet_y_1_6gf", "regnet_y_1_6gf", 256, 12.4),
        # Not released and not in the paper's table; our choice: 64, like the other 400MF RegNet.
        CNNStudentSpec("regnet_x_400mf", "regnet_x_400mf", 64, None),
        CNNStudentSpec("efficientnet_b0", "efficientnet_b0", 64, 3.01),
        CNNStudentSpec("efficientnet_b2", "efficientnet_b2", 128, 4.95),
        CNNStudentSpec("efficientnet_b4", "efficientnet_b4", 256, 14.16),
        CNNStudentSpec("efficientnet_b6", "efficientnet_b6", 256, 28.98),
    ]
}

#: the paper's parameter counts (millions) for every student it lists, ViTs included
PAPER_PARAMS_M: dict[str, float] = {
    **{s.name: s.paper_params_m for s in CNN_STUDENTS.values() if s.paper_params_m is not None},
    "vit_s14": 22.1,
}


class CNNStudent(nn.Module):
    """torchvision backbone (GroupNorm, taps C3/C4/C5) + BiFPN + LayerNorms; see the module docstring."""

    patch_stride: int = 16  # stride of the "p4" map that plays the role of the ViT patch grid

    def __init__(self, backbone: str, bifpn_width: int, width_mult: float = 1.0, n_blocks: int = 1,
                 name: str | None = None):
        super().__init__()
        extractor, channels = build_tapped_backbone(backbone, width_mult)
        self.backbone = extractor
        self.global_pool = nn.AdaptiveAvgPool2d(1)
        self.fpn = BiFPN(channels, bifpn_width, n_blocks=n_blocks)
        self.norm_cls = nn.LayerNorm(channels[-1], eps=LN_EPS)
        self.norm_patch = nn.LayerNorm(bifpn_width, eps=LN_EPS)
        self.tap_channels: tuple[int, int, int] = channels
        self.embed_dim = channels[-1]
        self.dense_dim = int(bifpn_width)
        # enough to rebuild this exact architecture with create_student(**config) (export / load by name)
        self.config = {"name": name or backbone, "width_mult": float(width_mult), "bifpn_width": int(bifpn_width),
                       "n_blocks": int(n_blocks)}

    def _taps(self, x: Tensor) -> list[Tensor]:
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"defm_data/models/students.py: expected a (B, 3, H, W) batch, got {tuple(x.shape)}")
        h, w = x.shape[-2:]
        if h % INPUT_MULTIPLE or w % INPUT_MULTIPLE:
            raise ValueError(
                f"defm_data/models/students.py: input {h}x{w} is not a multiple of {INPUT_MULTIPLE}; "
                "pad it with defm_data.models.bifpn.pad_to_multiple"
            )
        feats = self.backbone(x)
        return [feats[k] for k in TAP_NAMES]

    def _global(self, c5: Tensor, norm: bool) -> Tensor:
        g = self.global_pool(c5).flatten(1)
        return self.norm_cls(g) if norm else g

    def _norm_dense(self, f: Tensor) -> Tensor:
        # LayerNorm over channels: move C last, normalise, move back
        return self.norm_patch(f.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)

    def forward(self, x: Tensor, norm: bool = True) -> dict:
        taps = self._taps(x)
        dense = self.fpn(taps)
        if norm:
            dense = [self._norm_dense(f) for f in dense]
        return {"global": self._global(taps[-1], norm), "dense": dict(zip(DENSE_KEYS, dense))}

    def forward_no_bifpn(self, x: Tensor, norm: bool = True) -> dict:
        """Global feature as in :meth:`forward`, ``dense`` = the raw backbone taps (C3, C4, C5 as p3, p4, p5)."""
        taps = self._taps(x)
        return {"global": self._global(taps[-1], norm), "dense": dict(zip(DENSE_KEYS, taps))}


def make_cnn_student(spec: CNNStudentSpec, width_mult: float = 1.0, bifpn_width: int | None = None,
                     n_blocks: int = 1) -> CNNStudent:
    """The CNN student of ``spec``; full size (the release's) unless ``width_mult`` narrows it."""
    if bifpn_width is None:
        # narrow builds shrink the BiFPN with the backbone, multiple of 8 like the backbones' widths
        bifpn_width = spec.bifpn_width if width_mult == 1.0 else scale_width(spec.bifpn_width * width_mult)
    backbone_spec(spec.backbone)  # fail early, with the list of known backbones
    return CNNStudent(spec.backbone, bifpn_width, width_mult=width_mult, n_blocks=n_blocks, name=spec.name)


#: ViT students -> (defm_data.models.vit arch, default options). The released DeFM ViT-S/14 uses the fused SwiGLU
#: FFN (``mlp.w12``/``mlp.w3``); ``vit_t14`` is the CPU-test stand-in (not in the paper).
VIT_STUDENTS: dict[str, tuple[str, dict[str, Any]]] = {
    "vit_s14": ("vit_small14", {"ffn": "swiglu"}),
    "vit_t14": ("vit_tiny14", {"ffn": "swiglu"}),
}


def _make_vit_student(arch: str, defaults: dict[str, Any], **kwargs: Any) -> nn.Module:
    return build_vit(arch, **{**defaults, **kwargs})


for _spec in CNN_STUDENTS.values():
    register_model(_spec.name, partial(make_cnn_student, _spec), kind="cnn", student=True)
for _name, (_arch, _defaults) in VIT_STUDENTS.items():
    register_model(_name, partial(_make_vit_student, _arch, _defaults), kind="vit", student=True)


def student_outputs(model: nn.Module, x: Tensor) -> dict:
    """One output format for every student: ``{"global": (B, D), "dense": {..., "p4": (B, D', h, w)}}``.

    ``dense["p4"]`` is always the map matched to the teacher's patch tokens: the BiFPN F/16 map of a CNN, the
    normalised patch tokens of a ViT (laid out on its patch grid, (B, D, H/14, W/14)).
    """
    if isinstance(model, CNNStudent):
        return model(x)
    feats = model.forward_features(x)
    tokens = feats["x_norm_patchtokens"]
    p = int(model.patch_size)
    h, w = x.shape[-2] // p, x.shape[-1] // p
    grid = tokens.transpose(1, 2).reshape(tokens.shape[0], tokens.shape[-1], h, w)
    return {"global": feats["x_norm_clstoken"], "dense": {"p4": grid}}


__all__ = [
    "CNNStudent", "CNNStudentSpec", "CNN_STUDENTS", "PAPER_PARAMS_M", "VIT_STUDENTS", "count_parameters",
    "create_student", "list_students", "make_cnn_student", "student_outputs",
]
