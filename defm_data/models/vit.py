"""Vision Transformers in the DINOv2 / DeFM-release parameter layout, with the iBOT mask token.

Key layout (so the released checkpoints load strictly after :func:`remap_release_state_dict`)::

    cls_token (1, 1, D)   pos_embed (1, 1 + (img_size/p)^2, D)   mask_token (1, D)   register_tokens (1, R, D)?
    patch_embed.proj.{weight,bias}
    blocks.{i}.norm1 / attn.qkv / attn.proj / ls1.gamma / norm2 / mlp.(fc1, fc2 | w12, w3) / ls2.gamma
    norm.{weight,bias}

Attention, LayerScale, DropPath and the GELU Mlp are timm's (their parameter names match); the SwiGLU FFN is
written here because the release packs it as ``w12`` (dim → 2·hidden, first half gated by SiLU) and ``w3``.
Positional embeddings are resampled for other input sizes the way DINOv2 does it (bicubic on the 16×16 grid with
``scale_factor = (n + 0.1) / 16``, no antialias), so a 98-pixel local crop gets a 7×7 grid.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from functools import partial
from typing import Any, Mapping

import torch
import torch.nn.functional as F
from timm.layers import Attention, DropPath, LayerScale, Mlp
from torch import nn

from ..errors import DefmError
from .measure import count_parameters  # noqa: F401  (part of this module's names)
from .registry import register_model
from .weights import format_report, remap_release_state_dict, shape_report

FFN_TYPES = ("mlp", "swiglu")


@dataclass(frozen=True)
class ViTConfig:
    """Everything needed to rebuild a backbone (saved next to exported weights as JSON)."""

    embed_dim: int
    depth: int
    num_heads: int
    patch_size: int = 14
    img_size: int = 224
    in_chans: int = 3
    mlp_ratio: float = 4.0
    ffn: str = "mlp"  # "mlp" (GELU, fc1/fc2) or "swiglu" (DINOv2 "swiglufused": w12/w3, hidden rounded)
    n_registers: int = 0
    layerscale: float | None = 1e-5
    drop_path: float = 0.0
    qkv_bias: bool = True
    proj_bias: bool = True
    ffn_bias: bool = True
    interpolate_offset: float = 0.1
    interpolate_antialias: bool = False
    arch: str = ""

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> "ViTConfig":
        known = set(cls.__dataclass_fields__)
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown ViT config field(s) {sorted(unknown)}; known: {sorted(known)}")
        return cls(**dict(data))


#: name → (embed_dim, depth, num_heads). Patch 14 throughout (the DINOv2 / DeFM family).
ARCHS: dict[str, tuple[int, int, int]] = {
    "vit_tiny14": (128, 4, 2),  # CPU tests and the demo (about 0.8 M parameters), not a published size
    "vit_small14": (384, 12, 6),
    "vit_base14": (768, 12, 12),
    "vit_large14": (1024, 24, 16),
    "vit_giant14": (1536, 40, 24),  # DINOv2 "giant2"
}


def swiglu_hidden_dim(dim: int, mlp_ratio: float = 4.0) -> int:
    """Hidden width of DINOv2's fused SwiGLU: 2/3 of the MLP width, rounded up to a multiple of 8."""
    return (int(int(dim * mlp_ratio) * 2 / 3) + 7) // 8 * 8


class SwiGLUFFN(nn.Module):
    """``w3(silu(a) * b)`` with ``[a, b] = w12(x)`` split in halves (the release's packing)."""

    def __init__(self, dim: int, hidden: int, bias: bool = True):
        super().__init__()
        self.w12 = nn.Linear(dim, 2 * hidden, bias=bias)
        self.w3 = nn.Linear(hidden, dim, bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a, b = self.w12(x).chunk(2, dim=-1)
        return self.w3(F.silu(a) * b)


class PatchEmbed(nn.Module):
    """Non-overlapping p×p patches → D (a strided conv), flattened to (B, N, D)."""

    def __init__(self, patch_size: int, in_chans: int, embed_dim: int):
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _, _, h, w = x.shape
        p = self.patch_size
        if h % p or w % p:
            raise ValueError(f"input {h}x{w} is not a multiple of the patch size {p} (crop or resize it first)")
        return self.proj(x).flatten(2).transpose(1, 2)


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale: x + ls1(attn(norm1 x)), then x + ls2(mlp(norm2 x))."""

    def __init__(self, cfg: ViTConfig, drop_path: float):
        super().__init__()
        d = cfg.embed_dim
        self.norm1 = nn.LayerNorm(d, eps=1e-6)
        self.attn = Attention(d, num_heads=cfg.num_heads, qkv_bias=cfg.qkv_bias, proj_bias=cfg.proj_bias)
        self.ls1 = LayerScale(d, init_values=cfg.layerscale) if cfg.layerscale else nn.Identity()
        self.drop_path1 = DropPath(drop_path) if drop_path > 0 else nn.Identity()
        self.norm2 = nn.LayerNorm(d, eps=1e-6)
        if cfg.ffn == "swiglu":
            self.mlp: nn.Module = SwiGLUFFN(d, swiglu_hidden_dim(d, cfg.mlp_ratio), bias=cfg.ffn_bias)
        elif cfg.ffn == "mlp":
            self.mlp = Mlp(d, hidden_features=int(d * cfg.mlp_ratio), act_layer=nn.GELU, bias=cfg.ffn_bias)
        else:
            raise ValueError(f"unknown ffn {cfg.ffn!r}; expected one of {FFN_TYPES}")
        self.ls2 = LayerScale(d, init_values=cfg.layerscale) if cfg.layerscale else nn.Identity()
        self.drop_path2 = DropPath(drop_path) if drop_path > 0 else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.drop_path1(self.ls1(self.attn(self.norm1(x))))
        return x + self.drop_path2(self.ls2(self.mlp(self.norm2(x))))


class DinoVisionTransformer(nn.Module):
    def __init__(self, cfg: ViTConfig):
        super().__init__()
        if cfg.img_size % cfg.patch_size:
            raise ValueError(f"img_size {cfg.img_size} is not a multiple of patch_size {cfg.patch_size}")
        if cfg.embed_dim % cfg.num_heads:
            raise ValueError(f"embed_dim {cfg.embed_dim} is not divisible by num_heads {cfg.num_heads}")
        self.cfg = cfg
        d = cfg.embed_dim
        self.embed_dim = d
        self.patch_size = cfg.patch_size
        self.n_registers = cfg.n_registers
        grid = cfg.img_size // cfg.patch_size
        self.patch_embed = PatchEmbed(cfg.patch_size, cfg.in_chans, d)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + grid * grid, d))
        self.register_tokens = nn.Parameter(torch.zeros(1, cfg.n_registers, d)) if cfg.n_registers else None
        self.mask_token = nn.Parameter(torch.zeros(1, d))
        # uniform drop path (DINOv2's drop_path_uniform): every block drops with the same rate. timm's per-sample
        # DropPath; DINOv2 switches to an equivalent-in-expectation batch-subset variant above 0.1 for speed.
        self.blocks = nn.ModuleList([Block(cfg, cfg.drop_path) for _ in range(cfg.depth)])
        self.norm = nn.LayerNorm(d, eps=1e-6)
        self.init_weights()

    def init_weights(self) -> None:
        """DINOv2's init: trunc-normal(0.02) pos-embed and Linear weights, tiny cls/registers, zero mask token."""
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        if self.register_tokens is not None:
            nn.init.normal_(self.register_tokens, std=1e-6)
        nn.init.zeros_(self.mask_token)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    # -- tokens ------------------------------------------------------------------------------------------
    def interpolate_pos_encoding(self, n_tokens: int, h: int, w: int, dtype: torch.dtype) -> torch.Tensor:
        """The positional embedding for an h×w input (pixels), resampled from the training grid if needed."""
        n_patch = n_tokens - 1
        n_grid = self.pos_embed.shape[1] - 1
        if n_patch == n_grid and h == w:
            return self.pos_embed.to(dtype)
        pos = self.pos_embed.float()
        cls_pos, patch_pos = pos[:, :1], pos[:, 1:]
        d = pos.shape[-1]
        h0, w0 = h // self.patch_size, w // self.patch_size
        m = int(math.isqrt(n_grid))
        if m * m != n_grid:
            raise ValueError(f"pos_embed has {n_grid} patch positions, not a square grid")
        grid = patch_pos.reshape(1, m, m, d).permute(0, 3, 1, 2)
        off = self.cfg.interpolate_offset
        if off:
            # DINOv2 passes a scale factor (not a size): the output size is floor(m * s) = n, but sampling
            # positions follow s = (n + off) / m, which is what the released weights were trained with.
            grid = F.interpolate(grid, scale_factor=((h0 + off) / m, (w0 + off) / m), mode="bicubic",
                                 antialias=self.cfg.interpolate_antialias)
        else:
            grid = F.interpolate(grid, size=(h0, w0), mode="bicubic", antialias=self.cfg.interpolate_antialias)
        if grid.shape[-2:] != (h0, w0):
            raise RuntimeError(f"pos-embed resampling gave {tuple(grid.shape[-2:])}, expected {(h0, w0)}")
        patch_pos = grid.permute(0, 2, 3, 1).reshape(1, h0 * w0, d)
        return torch.cat((cls_pos, patch_pos), dim=1).to(dtype)

    def prepare_tokens(self, x: torch.Tensor, masks: torch.Tensor | None = None) -> torch.Tensor:
        b, _, h, w = x.shape
        x = self.patch_embed(x)
        if masks is not None:
            if masks.shape != x.shape[:2]:
                raise ValueError(f"masks have shape {tuple(masks.shape)}, expected (B, N) = {tuple(x.shape[:2])}")
            # iBOT: masked patches become the learned mask token *before* the positional embedding is added
            x = torch.where(masks.unsqueeze(-1), self.mask_token.to(x.dtype).unsqueeze(0), x)
        x = torch.cat((self.cls_token.expand(b, -1, -1).to(x.dtype), x), dim=1)
        x = x + self.interpolate_pos_encoding(x.shape[1], h, w, x.dtype)
        if self.register_tokens is not None:
            x = torch.cat((x[:, :1], self.register_tokens.expand(b, -1, -1).to(x.dtype), x[:, 1:]), dim=1)
        return x

    def forward_features(self, x: torch.Tensor, masks: torch.Tensor | None = None) -> dict[str, torch.Tensor | None]:
        x = self.prepare_tokens(x, masks)
        for blk in self.blocks:
            x = blk(x)
        x_norm = self.norm(x)
        r = self.n_registers
        return {
            "x_norm_clstoken": x_norm[:, 0],
            "x_norm_regtokens": x_norm[:, 1:r + 1],
            "x_norm_patchtokens": x_norm[:, r + 1:],
            "x_prenorm": x,
            "masks": masks,
        }

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The normalised cls token (the global embedding)."""
        return self.forward_features(x)["x_norm_clstoken"]


# ---------------------------------------------------------------------------------------------------------
# registry

def vit_config(arch: str, **overrides: Any) -> ViTConfig:
    if arch not in ARCHS:
        raise ValueError(f"unknown backbone {arch!r}; known: {', '.join(ARCHS)}")
    d, depth, heads = ARCHS[arch]
    cfg = ViTConfig(embed_dim=d, depth=depth, num_heads=heads, arch=arch)
    unknown = set(overrides) - set(ViTConfig.__dataclass_fields__)
    if unknown:
        raise ValueError(f"unknown option(s) for {arch}: {sorted(unknown)}")
    cfg = replace(cfg, **overrides)
    if cfg.ffn not in FFN_TYPES:
        raise ValueError(f"unknown ffn {cfg.ffn!r}; expected one of {FFN_TYPES}")
    return cfg


def build_vit(arch_or_cfg: str | ViTConfig | Mapping[str, Any], **overrides: Any) -> DinoVisionTransformer:
    """``build_vit("vit_small14", ffn="swiglu")``, or from a :class:`ViTConfig` / its JSON dict."""
    if isinstance(arch_or_cfg, str):
        cfg = vit_config(arch_or_cfg, **overrides)
    elif isinstance(arch_or_cfg, ViTConfig):
        cfg = replace(arch_or_cfg, **overrides)
    else:
        cfg = replace(ViTConfig.from_json(arch_or_cfg), **overrides)
    return DinoVisionTransformer(cfg)


def vit_tiny14(**kw: Any) -> DinoVisionTransformer:
    return build_vit("vit_tiny14", **kw)


def vit_small14(**kw: Any) -> DinoVisionTransformer:
    return build_vit("vit_small14", **kw)


def vit_base14(**kw: Any) -> DinoVisionTransformer:
    return build_vit("vit_base14", **kw)


def vit_large14(**kw: Any) -> DinoVisionTransformer:
    return build_vit("vit_large14", **kw)


def vit_giant14(**kw: Any) -> DinoVisionTransformer:
    return build_vit("vit_giant14", **kw)


for _arch in ARCHS:
    register_model(_arch, partial(build_vit, _arch), kind="vit")


def vit_state_shapes(cfg: ViTConfig) -> dict[str, tuple[int, ...]]:
    """{state-dict key: shape} of :func:`build_vit` ``(cfg)``, computed without building it (so a config can be
    checked against a weights file before any tensor is allocated)."""
    d, p, g = cfg.embed_dim, cfg.patch_size, cfg.img_size // cfg.patch_size
    out: dict[str, tuple[int, ...]] = {"cls_token": (1, 1, d), "pos_embed": (1, 1 + g * g, d), "mask_token": (1, d),
                                       "patch_embed.proj.weight": (d, cfg.in_chans, p, p),
                                       "patch_embed.proj.bias": (d,), "norm.weight": (d,), "norm.bias": (d,)}
    if cfg.n_registers:
        out["register_tokens"] = (1, cfg.n_registers, d)
    if cfg.ffn == "swiglu":
        h = swiglu_hidden_dim(d, cfg.mlp_ratio)
        ffn = {"mlp.w12.weight": (2 * h, d), "mlp.w3.weight": (d, h)}
        ffn_bias = {"mlp.w12.bias": (2 * h,), "mlp.w3.bias": (d,)}
    else:
        h = int(d * cfg.mlp_ratio)
        ffn = {"mlp.fc1.weight": (h, d), "mlp.fc2.weight": (d, h)}
        ffn_bias = {"mlp.fc1.bias": (h,), "mlp.fc2.bias": (d,)}
    block = {"norm1.weight": (d,), "norm1.bias": (d,), "attn.qkv.weight": (3 * d, d), "attn.proj.weight": (d, d),
             "norm2.weight": (d,), "norm2.bias": (d,), **ffn}
    if cfg.qkv_bias:
        block["attn.qkv.bias"] = (3 * d,)
    if cfg.proj_bias:
        block["attn.proj.bias"] = (d,)
    if cfg.ffn_bias:
        block.update(ffn_bias)
    if cfg.layerscale:
        block.update({"ls1.gamma": (d,), "ls2.gamma": (d,)})
    for i in range(cfg.depth):
        out.update({f"blocks.{i}.{k}": v for k, v in block.items()})
    return out


# ---------------------------------------------------------------------------------------------------------
# loading released weights

class CheckpointMismatch(DefmError, ValueError):
    """A state dict that does not fit the model; the message lists every problem."""


def load_backbone_state_dict(model: nn.Module, sd: Mapping[str, Any], *, strict: bool = True,
                             source: str = "checkpoint") -> dict[str, list[str]]:
    """Load (after :func:`remap_release_state_dict`) and report missing / unexpected / shape-mismatched keys.

    With ``strict`` any problem raises :class:`CheckpointMismatch` naming ``source`` and every offending key;
    otherwise the matching tensors are loaded and the report is returned.
    """
    sd = remap_release_state_dict(sd)
    own = model.state_dict()
    report = shape_report({k: v.shape for k, v in own.items()}, {k: v.shape for k, v in sd.items()})
    if strict and any(report.values()):
        raise CheckpointMismatch(format_report(source, report))
    mismatched = report["shape_mismatch"]
    bad = {m.split(":")[0] for m in mismatched}
    model.load_state_dict({k: v for k, v in sd.items() if k in own and k not in bad}, strict=False)
    return report
