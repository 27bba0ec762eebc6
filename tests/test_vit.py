"""ViT backbone (DINOv2 / DeFM-release layout) and DINO head."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from defm_data.models.heads import DINOHead
from defm_data.models.vit import (ARCHS, CheckpointMismatch, ViTConfig, build_vit, count_parameters,
                                  load_backbone_state_dict, remap_release_state_dict, swiglu_hidden_dim)

torch.set_num_threads(1)


def small(**kw):
    torch.manual_seed(0)
    base = dict(embed_dim=32, depth=3, num_heads=2, img_size=56)
    base.update(kw)
    return build_vit(ViTConfig(**base))


def test_swiglu_hidden_matches_release():
    assert swiglu_hidden_dim(1024) == 2736  # DeFM ViT-L release
    assert swiglu_hidden_dim(384) == 1024  # DeFM ViT-S release
    assert swiglu_hidden_dim(1536) == 4096  # DINOv2 giant2


def analytic_count(d: int, depth: int, ffn: str, grid: int = 16, p: int = 14) -> int:
    """Parameter count written out from the layer list (independent of the module code)."""
    embed = 3 * p * p * d + d + d + (1 + grid * grid) * d + d  # patch conv w+b, cls, pos, mask token
    attn = (d * 3 * d + 3 * d) + (d * d + d)
    if ffn == "swiglu":
        h = (int(4 * d * 2 / 3) + 7) // 8 * 8
        mlp = (d * 2 * h + 2 * h) + (h * d + d)
    else:
        mlp = (d * 4 * d + 4 * d) + (4 * d * d + d)
    block = 4 * d + attn + 2 * d + mlp  # two LayerNorms, attention, two LayerScales, FFN
    return embed + depth * block + 2 * d


@pytest.mark.parametrize("arch,ffn,published", [("vit_small14", "swiglu", 22.1e6), ("vit_large14", "swiglu", 307e6),
                                                ("vit_small14", "mlp", 22.1e6), ("vit_base14", "mlp", 86.6e6)])
def test_parameter_counts(arch, ffn, published):
    with torch.device("meta"):  # no memory, no init cost: ViT-L in milliseconds
        m = build_vit(arch, ffn=ffn)
    d, depth, _ = ARCHS[arch]
    n = count_parameters(m)
    assert n == analytic_count(d, depth, ffn)
    # published figures use a 37x37 pos-embed (518 px); at 224 px the count is 0.5-1.4 M lower
    assert abs(n - published) / published < 0.05


def test_state_dict_layout():
    m = small(ffn="swiglu", n_registers=4)
    sd = m.state_dict()
    d, h = 32, swiglu_hidden_dim(32)
    assert sd["cls_token"].shape == (1, 1, d)
    assert sd["pos_embed"].shape == (1, 1 + 4 * 4, d)
    assert sd["mask_token"].shape == (1, d)
    assert sd["register_tokens"].shape == (1, 4, d)
    assert sd["patch_embed.proj.weight"].shape == (d, 3, 14, 14)
    assert sd["blocks.2.mlp.w12.weight"].shape == (2 * h, d)
    assert sd["blocks.2.mlp.w3.weight"].shape == (d, h)
    for k in ("norm1.weight", "attn.qkv.weight", "attn.qkv.bias", "attn.proj.weight", "ls1.gamma", "norm2.bias",
              "ls2.gamma"):
        assert f"blocks.0.{k}" in sd
    assert "norm.weight" in sd and "norm.bias" in sd
    assert torch.allclose(sd["blocks.0.ls1.gamma"], torch.full((d,), 1e-5))
    mlp_keys = set(small(ffn="mlp").state_dict())
    assert {"blocks.0.mlp.fc1.weight", "blocks.0.mlp.fc2.weight"} <= mlp_keys
    assert "register_tokens" not in mlp_keys


def test_forward_features_shapes_and_registers():
    m = small(n_registers=2).eval()
    x = torch.randn(3, 3, 56, 56)
    out = m.forward_features(x)
    assert out["x_norm_clstoken"].shape == (3, 32)
    assert out["x_norm_regtokens"].shape == (3, 2, 32)
    assert out["x_norm_patchtokens"].shape == (3, 16, 32)
    assert out["x_prenorm"].shape == (3, 1 + 2 + 16, 32)
    assert torch.equal(m(x), out["x_norm_clstoken"])
    with pytest.raises(ValueError, match="multiple of the patch size"):
        m.forward_features(torch.randn(1, 3, 50, 56))


def test_pos_embed_interpolation():
    m = small(img_size=224)  # 16x16 grid, like the release
    n = m.pos_embed.shape[1]
    assert m.interpolate_pos_encoding(n, 224, 224, torch.float32) is not None
    assert torch.equal(m.interpolate_pos_encoding(n, 224, 224, torch.float32), m.pos_embed)
    pe = m.interpolate_pos_encoding(1 + 49, 98, 98, torch.float32)  # a 98 px local crop → 7x7
    assert pe.shape == (1, 50, 32)
    assert torch.equal(pe[:, 0], m.pos_embed[:, 0])  # the cls position is never resampled
    assert m.interpolate_pos_encoding(1 + 16 * 7, 224, 98, torch.float32).shape == (1, 1 + 112, 32)
    with torch.no_grad():  # bicubic resampling keeps a constant grid constant
        m.pos_embed[:, 1:] = torch.arange(32.0)
    pe = m.interpolate_pos_encoding(1 + 49, 98, 98, torch.float32)
    assert torch.allclose(pe[0, 1:], torch.arange(32.0).expand(49, 32), atol=1e-4)
    out = m.forward_features(torch.randn(2, 3, 98, 98))
    assert out["x_norm_patchtokens"].shape == (2, 49, 32)


def test_pos_embed_offset_changes_sampling():
    """DINOv2 samples with scale (n + 0.1)/16, not n/16: the result differs from a size-based resize."""
    torch.manual_seed(0)
    a = small(img_size=224, interpolate_offset=0.1)
    b = small(img_size=224, interpolate_offset=0.0)
    b.load_state_dict(a.state_dict())
    pa = a.interpolate_pos_encoding(50, 98, 98, torch.float32)
    pb = b.interpolate_pos_encoding(50, 98, 98, torch.float32)
    grid = a.pos_embed[:, 1:].reshape(1, 16, 16, 32).permute(0, 3, 1, 2)
    ref = F.interpolate(grid, size=(7, 7), mode="bicubic", antialias=False).permute(0, 2, 3, 1).reshape(1, 49, 32)
    assert torch.allclose(pb[:, 1:], ref, atol=1e-6)
    assert not torch.allclose(pa, pb, atol=1e-4)


def test_mask_token_replaces_patches_before_pos_embed():
    m = small()
    with torch.no_grad():
        m.mask_token.copy_(torch.randn(1, 32))
    x = torch.randn(2, 3, 56, 56)
    masks = torch.zeros(2, 16, dtype=torch.bool)
    masks[0, [1, 5]] = True
    masks[1, 15] = True
    tok = m.prepare_tokens(x, masks)
    plain = m.prepare_tokens(x)
    pos = m.pos_embed[0]
    for b, i in [(0, 1), (0, 5), (1, 15)]:
        assert torch.allclose(tok[b, 1 + i], m.mask_token[0] + pos[1 + i], atol=1e-6)
    keep = ~masks
    assert torch.equal(tok[:, 1:][keep], plain[:, 1:][keep])
    assert torch.equal(tok[:, 0], plain[:, 0])


def test_remap_release_state_dict_chunked_and_wrapped():
    src = small(ffn="swiglu").eval()
    chunks = {0: [0], 1: [1, 2]}  # DINOv2 block_chunks: chunk c holds global block ids
    release = {}
    for k, v in src.state_dict().items():
        if k.startswith("blocks."):
            i = int(k.split(".")[1])
            c = next(c for c, ids in chunks.items() if i in ids)
            k = f"blocks.{c}.{k[len('blocks.'):]}"
        release[f"teacher.backbone.{k}"] = v.clone()
    release["teacher.dino_head.mlp.0.weight"] = torch.zeros(3, 3)  # heads are dropped
    remapped = remap_release_state_dict({"model": release})
    assert set(remapped) == set(src.state_dict())
    dst = small(ffn="swiglu")
    torch.manual_seed(1)
    dst.init_weights()
    report = load_backbone_state_dict(dst, {"model": release})
    assert report == {"missing": [], "unexpected": [], "shape_mismatch": []}
    x = torch.randn(1, 3, 56, 56)
    assert torch.equal(dst.eval()(x), src(x))


def test_strict_loader_lists_every_problem():
    m = small()
    sd = dict(m.state_dict())
    del sd["norm.bias"]
    sd["blocks.0.mlp.w12.weight"] = torch.zeros(1)
    sd["pos_embed"] = torch.zeros(1, 257, 32)
    with pytest.raises(CheckpointMismatch) as e:
        load_backbone_state_dict(m, sd, source="release.pth")
    msg = str(e.value)
    assert "release.pth" in msg and "norm.bias" in msg and "blocks.0.mlp.w12.weight" in msg
    assert "pos_embed: checkpoint (1, 257, 32) vs model (1, 17, 32)" in msg
    report = load_backbone_state_dict(m, sd, strict=False)
    assert report["missing"] == ["norm.bias"] and report["unexpected"] == ["blocks.0.mlp.w12.weight"]


def test_registry_and_errors():
    for name in ("vit_tiny14", "vit_small14", "vit_base14", "vit_large14", "vit_giant14"):
        assert name in ARCHS
    with pytest.raises(ValueError, match="unknown backbone"):
        build_vit("vit_huge99")
    with pytest.raises(ValueError, match="unknown ffn"):
        build_vit("vit_tiny14", ffn="geglu")
    cfg = small(ffn="swiglu", n_registers=1).cfg
    assert ViTConfig.from_json(cfg.to_json()) == cfg


def test_dino_head():
    torch.manual_seed(0)
    h = DINOHead(32, 100, nlayers=3, hidden_dim=64, bottleneck_dim=16)
    g = h.last_layer.parametrizations.weight.original0
    assert torch.equal(g, torch.ones(100, 1)) and not g.requires_grad
    assert [type(m).__name__ for m in h.mlp] == ["Linear", "GELU", "Linear", "GELU", "Linear"]
    assert h.mlp[4].out_features == 16 and h.last_layer.bias is None
    w = torch.cat([h.mlp[0].weight.flatten(), h.mlp[2].weight.flatten()]).detach()
    assert abs(float(w.std()) - 0.02) < 0.002
    x = torch.randn(10, 32) * 5
    y = h(x)
    assert y.shape == (10, 100)
    # unit-norm bottleneck against unit-norm prototypes: every logit is a cosine
    z = F.normalize(h.mlp(x), dim=-1)
    proto = F.normalize(h.last_layer.parametrizations.weight.original1, dim=1)
    assert torch.allclose(y.detach(), (z @ proto.t()).detach(), atol=1e-5)
    assert float(y.detach().abs().max()) <= 1 + 1e-5
    y.sum().backward()
    assert g.grad is None
