"""CNN backbones of the DeFM students: torchvision networks, GroupNorm instead of BatchNorm, three taps.

Facts followed (``shared/reference/defm_dinov2_reference.md`` §1, and the release's model files):

* Backbones are torchvision's, always built with ``weights=None`` (the release's default ``pretrained=True`` would
  download ImageNet weights; we never do).
* Every ``BatchNorm2d`` is swapped for ``GroupNorm`` after construction. The group count starts at 32 and is halved
  until it divides the channel count (down to 1). The release does exactly this for RegNet and EfficientNet; for
  ResNet it uses a plain ``GroupNorm(32)``, which is the same thing because every full-size ResNet channel count is a
  multiple of 32 (64 x 2^k, x4 for bottlenecks). Only our narrow CPU builds (``width_mult < 1``) can make the halving
  rule fire for a ResNet; there we halve instead of failing.
* Taps at strides 8/16/32 via ``create_feature_extractor``: ResNet ``layer2/3/4``, RegNet
  ``trunk_output.block2/3/4``, EfficientNet ``features.3/4/6``; returned as ``c3``/``c4``/``c5``. The extractor keeps
  only the modules the traced graph reaches, so the classifier (and EfficientNet's ``features.7``/``features.8``)
  are not part of the student: its state dict and parameter count stop at the C5 tap.

``width_mult != 1`` builds a narrower network of the same family with the same module names (for CPU tests only;
such a model cannot load a released checkpoint). It is derived from the families' published design parameters
(ResNet stage widths; RegNet ``w_0, w_a, w_m, group_width``; EfficientNet's B0 stage table and compound scaling).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Literal

import torch
from torch import nn
from torchvision import models as tvm
from torchvision.models.efficientnet import EfficientNet, MBConvConfig
from torchvision.models.feature_extraction import create_feature_extractor
from torchvision.models.regnet import BlockParams, RegNet
from torchvision.models.resnet import BasicBlock, Bottleneck, ResNet

Family = Literal["resnet", "regnet", "efficientnet"]

#: graph nodes tapped per family, in stride order 8, 16, 32
FAMILY_TAPS: dict[str, tuple[str, str, str]] = {
    "resnet": ("layer2", "layer3", "layer4"),
    "regnet": ("trunk_output.block2", "trunk_output.block3", "trunk_output.block4"),
    "efficientnet": ("features.3", "features.4", "features.6"),
}
#: names of the three taps in the extractor's output dict (the release's names)
TAP_NAMES: tuple[str, str, str] = ("c3", "c4", "c5")
TAP_STRIDES: tuple[int, int, int] = (8, 16, 32)
#: side of the dummy input used to confirm the tap channels (a multiple of 32, small so probing is cheap)
PROBE_SIZE = 64


@dataclass(frozen=True)
class BackboneSpec:
    """One torchvision backbone: its public builder (full size) and the design parameters for narrow builds."""

    name: str
    family: Family
    builder: Callable[..., nn.Module]
    # resnet: (block, layers); regnet: dict of BlockParams.from_init_params args; efficientnet: (width, depth, dropout)
    design: tuple | dict


# RegNet design parameters (Radosavovic et al. 2020, Table/appendix values, as used by torchvision).
_REGNET_DESIGN = {
    "regnet_y_400mf": dict(depth=16, w_0=48, w_a=27.89, w_m=2.09, group_width=8, se_ratio=0.25),
    "regnet_y_800mf": dict(depth=14, w_0=56, w_a=38.84, w_m=2.4, group_width=16, se_ratio=0.25),
    "regnet_y_1_6gf": dict(depth=27, w_0=48, w_a=20.71, w_m=2.65, group_width=24, se_ratio=0.25),
    "regnet_x_400mf": dict(depth=22, w_0=24, w_a=24.48, w_m=2.54, group_width=16, se_ratio=None),
}

BACKBONES: dict[str, BackboneSpec] = {
    s.name: s
    for s in [
        BackboneSpec("resnet18", "resnet", tvm.resnet18, (BasicBlock, (2, 2, 2, 2))),
        BackboneSpec("resnet34", "resnet", tvm.resnet34, (BasicBlock, (3, 4, 6, 3))),
        BackboneSpec("resnet50", "resnet", tvm.resnet50, (Bottleneck, (3, 4, 6, 3))),
        *[
            BackboneSpec(name, "regnet", getattr(tvm, name), design)
            for name, design in _REGNET_DESIGN.items()
        ],
        # EfficientNet compound scaling (width, depth) and classifier dropout (Tan & Le 2019)
        BackboneSpec("efficientnet_b0", "efficientnet", tvm.efficientnet_b0, (1.0, 1.0, 0.2)),
        BackboneSpec("efficientnet_b2", "efficientnet", tvm.efficientnet_b2, (1.1, 1.2, 0.3)),
        BackboneSpec("efficientnet_b4", "efficientnet", tvm.efficientnet_b4, (1.4, 1.8, 0.4)),
        BackboneSpec("efficientnet_b6", "efficientnet", tvm.efficientnet_b6, (1.8, 2.6, 0.5)),
    ]
}

# EfficientNet-B0 stages (Tan & Le 2019, Table 1): expand ratio, kernel, stride, in, out, layers.
_EFFICIENTNET_B0_STAGES = (
    (1, 3, 1, 32, 16, 1),
    (6, 3, 2, 16, 24, 2),
    (6, 5, 2, 24, 40, 2),
    (6, 3, 2, 40, 80, 3),
    (6, 5, 1, 80, 112, 3),
    (6, 5, 2, 112, 192, 4),
    (6, 3, 1, 192, 320, 1),
)


def backbone_spec(name: str) -> BackboneSpec:
    try:
        return BACKBONES[name]
    except KeyError:
        raise KeyError(f"defm_data/models/cnn.py: unknown backbone {name!r}; known: {sorted(BACKBONES)}") from None


def gn_groups(channels: int, max_groups: int = 32) -> int:
    """Largest power-of-two divisor of ``max_groups`` that divides ``channels`` (32, 16, ..., 1)."""
    groups = max_groups
    while groups > 1 and channels % groups:
        groups //= 2
    return groups


def replace_batchnorm(module: nn.Module, max_groups: int = 32) -> nn.Module:
    """Swap every BatchNorm2d (and SyncBatchNorm) in ``module`` for a GroupNorm, in place; returns ``module``.

    GroupNorm starts at weight 1 / bias 0, the same as torchvision's BatchNorm init, so nothing else changes. Its
    eps is GroupNorm's default 1e-5, as in the release (which also equals the replaced BatchNorms' eps).
    """
    for child_name, child in module.named_children():
        if isinstance(child, (nn.BatchNorm2d, nn.SyncBatchNorm)):
            c = child.num_features
            setattr(module, child_name, nn.GroupNorm(gn_groups(c, max_groups), c))
        else:
            replace_batchnorm(child, max_groups)
    return module


def scale_width(channels: float) -> int:
    """Round a scaled channel count to a multiple of 8 (at least 8), as the families themselves quantise widths."""
    return max(8, int(round(channels / 8)) * 8)


def _init_resnet(model: nn.Module) -> None:
    # torchvision's ResNet init: He (fan_out) for convs, ones/zeros for norms; repeated because we rebuilt stages
    for m in model.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, (nn.BatchNorm2d, nn.GroupNorm)):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


def _resnet_stage(block: type, inplanes: int, planes: int, blocks: int, stride: int) -> tuple[nn.Sequential, int]:
    out = planes * block.expansion
    downsample = None
    if stride != 1 or inplanes != out:
        # torchvision's key layout: downsample.0 = 1x1 conv, downsample.1 = norm
        downsample = nn.Sequential(
            nn.Conv2d(inplanes, out, 1, stride=stride, bias=False), nn.BatchNorm2d(out)
        )
    layers = [block(inplanes, planes, stride, downsample)]
    layers += [block(out, planes) for _ in range(1, blocks)]
    return nn.Sequential(*layers), out


def _narrow_resnet(block: type, layers: tuple[int, ...], width_mult: float) -> nn.Module:
    model = ResNet(block, list(layers))
    base = scale_width(64 * width_mult)
    model.conv1 = nn.Conv2d(3, base, kernel_size=7, stride=2, padding=3, bias=False)
    model.bn1 = nn.BatchNorm2d(base)
    inplanes = base
    for i, n in enumerate(layers):
        stage, inplanes = _resnet_stage(block, inplanes, base * 2**i, n, 1 if i == 0 else 2)
        setattr(model, f"layer{i + 1}", stage)
    model.fc = nn.Linear(inplanes, model.fc.out_features)
    _init_resnet(model)
    return model


def _narrow_regnet(design: dict, width_mult: float) -> nn.Module:
    d = dict(design)
    d["w_0"] = scale_width(d["w_0"] * width_mult)  # BlockParams requires w_0 % 8 == 0
    d["w_a"] = d["w_a"] * width_mult
    return RegNet(BlockParams.from_init_params(**d), stem_width=scale_width(32 * width_mult))


def _narrow_efficientnet(width: float, depth: float, dropout: float, width_mult: float) -> nn.Module:
    stages = [MBConvConfig(*row, width_mult=width * width_mult, depth_mult=depth) for row in _EFFICIENTNET_B0_STAGES]
    return EfficientNet(stages, dropout=dropout)


def build_scaled_backbone(name: str, width_mult: float) -> nn.Module:
    """The torchvision network ``name`` built from its design parameters with all widths x ``width_mult``.

    At ``width_mult=1`` this has the same keys and shapes as the torchvision builder (checked by the tests); it
    still uses BatchNorm (see :func:`build_backbone`).
    """
    if width_mult <= 0:
        raise ValueError(f"defm_data/models/cnn.py: width_mult must be > 0, got {width_mult}")
    spec = backbone_spec(name)
    if spec.family == "resnet":
        block, layers = spec.design
        return _narrow_resnet(block, layers, width_mult)
    if spec.family == "regnet":
        return _narrow_regnet(spec.design, width_mult)
    width, depth, dropout = spec.design
    return _narrow_efficientnet(width, depth, dropout, width_mult)


def build_backbone(name: str, width_mult: float = 1.0, max_groups: int = 32) -> nn.Module:
    """The full torchvision network (classifier included), random init, BatchNorm replaced by GroupNorm."""
    spec = backbone_spec(name)
    model = spec.builder(weights=None) if width_mult == 1.0 else build_scaled_backbone(name, width_mult)
    return replace_batchnorm(model, max_groups)


@torch.no_grad()
def probe_channels(extractor: nn.Module, size: int = PROBE_SIZE) -> tuple[int, ...]:
    """Channels of each tap, read from a dummy forward (so they are never assumed); eval mode, mode restored."""
    param = next(extractor.parameters())
    was_training = extractor.training
    extractor.eval()  # EfficientNet's stochastic depth would otherwise draw random numbers
    try:
        out = extractor(torch.zeros(1, 3, size, size, device=param.device, dtype=param.dtype))
    finally:
        extractor.train(was_training)
    return tuple(int(out[k].shape[1]) for k in TAP_NAMES)


def build_tapped_backbone(name: str, width_mult: float = 1.0) -> tuple[nn.Module, tuple[int, int, int]]:
    """(feature extractor returning {"c3","c4","c5"}, their channels). The extractor's state-dict keys are the
    torchvision module paths up to the C5 tap (the release's ``backbone.*`` layout)."""
    model = build_backbone(name, width_mult)
    nodes = dict(zip(FAMILY_TAPS[backbone_spec(name).family], TAP_NAMES))
    extractor = create_feature_extractor(model, return_nodes=nodes)
    channels = probe_channels(extractor)
    return extractor, channels  # type: ignore[return-value]
