"""Schedules at known steps, parameter groups, and the config loader."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from defm_data.train.config import ConfigError, load_config, packaged_configs, per_rank_batch_size
from defm_data.train.meta_arch import build_ssl_model
from defm_data.train.param_groups import apply_schedules, layer_id, param_groups
from defm_data.train.schedules import CosineScheduler, build_schedules, scaled_lr


def reference_schedule(base, final, total, warmup, start, freeze=0):
    """DINOv2's array construction, written out with numpy: zeros, linspace warm-up, cosine."""
    parts = [np.zeros(freeze), np.linspace(start, base, warmup)]
    n = total - warmup - freeze
    k = np.arange(n)
    parts.append(final + 0.5 * (base - final) * (1 + np.cos(np.pi * k / n)))
    return np.concatenate(parts)


@pytest.mark.parametrize("base,final,total,warmup,start,freeze", [
    (1.0, 0.1, 50, 10, 0.0, 0), (0.04, 0.2, 37, 0, 0.0, 0), (2e-4, 1e-6, 40, 7, 1e-5, 5), (0.07, 0.07, 9, 9, 0.04, 0)])
def test_cosine_scheduler_matches_array_definition(base, final, total, warmup, start, freeze):
    s = CosineScheduler(base, final, total, warmup, start, freeze)
    ref = reference_schedule(base, final, total, warmup, start, freeze)
    assert len(ref) == total
    for it in range(total):
        assert math.isclose(s(it), ref[it], rel_tol=1e-12, abs_tol=1e-15), it
    assert s(total) == final and s(10 * total) == final  # past the end: the final value


def test_cosine_known_points():
    s = CosineScheduler(1.0, 0.0, 110, warmup_iters=11, start_warmup_value=0.0)
    assert s(0) == 0.0
    assert s(5) == pytest.approx(0.5)
    assert s(10) == 1.0  # linspace: the last warm-up step is already the peak
    assert s(11) == 1.0  # cosine starts at the peak
    assert s(11 + 99 // 2) == pytest.approx(0.5 * (1 + math.cos(math.pi * 49 / 99)))
    assert s(109) == pytest.approx(0.5 * (1 + math.cos(math.pi * 98 / 99)))
    with pytest.raises(ValueError):
        CosineScheduler(1.0, 0.0, 10, warmup_iters=11)


def test_paper_run_schedules_at_known_steps():
    cfg = load_config("vitl14")
    s = build_schedules(cfg)
    assert s.lr(0) == 0.0
    assert s.lr(99_999) == pytest.approx(1.5e-4)  # peak lr, no batch scaling (see the YAML's note)
    assert s.lr(100_000 + 262_500) == pytest.approx(1e-6 + 0.5 * (1.5e-4 - 1e-6))  # half way down the cosine
    assert s.lr(625_000) == pytest.approx(1e-6)
    assert s.weight_decay(0) == pytest.approx(0.04)
    assert s.weight_decay(312_500) == pytest.approx(0.12)
    assert s.weight_decay(625_000) == pytest.approx(0.2)
    assert s.momentum(0) == pytest.approx(0.994)
    assert s.momentum(312_500) == pytest.approx(0.997)
    assert s.momentum(625_000) == 1.0
    assert s.teacher_temp(0) == pytest.approx(0.04)
    assert s.teacher_temp(18_749) == pytest.approx(0.04 + 0.03 * 18_749 / 37_499)
    assert s.teacher_temp(37_499) == pytest.approx(0.07)
    assert s.teacher_temp(400_000) == pytest.approx(0.07)
    assert s.last_layer_lr(1249) == 0.0  # frozen for the first DINOv2 "epoch"
    assert s.last_layer_lr(1250) == s.lr(1250) > 0


def test_lr_scaling_rule():
    o = {"base_lr": 0.004, "scaling_rule": "sqrt_wrt_1024"}
    assert scaled_lr(o, 1024) == pytest.approx(0.004)
    assert scaled_lr(o, 4096) == pytest.approx(0.008)
    assert scaled_lr({"base_lr": 1.5e-4, "scaling_rule": "none"}, 3072) == 1.5e-4
    with pytest.raises(ValueError, match="scaling_rule"):
        scaled_lr({"base_lr": 1.0, "scaling_rule": "linear"}, 1)


def _tiny_student(*overrides):
    cfg = load_config("tiny", ["student.embed_dim=16", "student.num_heads=2", "dino.head_n_prototypes=8",
                               "dino.head_hidden_dim=8", "ibot.head_n_prototypes=8", "ibot.head_hidden_dim=8",
                               *overrides])
    torch.manual_seed(0)
    return build_ssl_model(cfg)


def test_layer_ids_and_multipliers():
    L = 4
    assert layer_id("backbone.pos_embed", L) == 0
    assert layer_id("backbone.patch_embed.proj.weight", L) == 0
    assert layer_id("backbone.mask_token", L) == 0 and layer_id("backbone.cls_token", L) == 0
    assert layer_id("backbone.register_tokens", L) == 0
    assert layer_id("backbone.blocks.0.attn.qkv.weight", L) == 1
    assert layer_id("backbone.blocks.3.mlp.fc2.bias", L) == 4
    assert layer_id("backbone.norm.weight", L) == 5 and layer_id("dino_head.mlp.0.weight", L) == 5

    model = _tiny_student("ibot.separate_head=true")
    named = dict(model.named_parameters())
    groups = param_groups(model.named_parameters(), num_layers=4, layerwise_decay=0.9, patch_embed_lr_mult=0.2)
    where = {id(p): g for g in groups for p in g["params"]}

    def grp(name):
        return where[id(named[name])]

    assert grp("backbone.pos_embed")["lr_multiplier"] == pytest.approx(0.9 ** 5)
    assert grp("backbone.pos_embed")["wd_multiplier"] == 1.0
    assert grp("backbone.patch_embed.proj.weight")["lr_multiplier"] == pytest.approx(0.2 * 0.9 ** 5)
    assert grp("backbone.blocks.0.attn.qkv.weight")["lr_multiplier"] == pytest.approx(0.9 ** 4)
    assert grp("backbone.blocks.3.attn.qkv.weight")["lr_multiplier"] == pytest.approx(0.9)
    assert grp("backbone.norm.weight")["lr_multiplier"] == 1.0
    for name in ("backbone.blocks.1.attn.qkv.bias", "backbone.blocks.1.norm1.weight", "backbone.blocks.1.ls1.gamma",
                 "backbone.norm.bias", "dino_head.mlp.0.bias"):
        assert grp(name)["wd_multiplier"] == 0.0, name
    assert grp("dino_head.mlp.0.weight")["wd_multiplier"] == 1.0
    v = "dino_head.last_layer.parametrizations.weight.original1"
    assert grp(v)["is_last_layer"] and grp("ibot_head.last_layer.parametrizations.weight.original1")["is_last_layer"]
    assert not grp("dino_head.mlp.0.weight")["is_last_layer"]
    assert id(named["dino_head.last_layer.parametrizations.weight.original0"]) not in where  # fixed g = 1
    n_trainable = sum(1 for p in model.parameters() if p.requires_grad)
    assert sum(len(g["params"]) for g in groups) == n_trainable

    opt = torch.optim.AdamW(groups, lr=0.0)
    apply_schedules(opt, lr=1e-3, wd=0.1, last_layer_lr=0.0)
    for g in opt.param_groups:
        assert g["lr"] == pytest.approx(0.0 if g["is_last_layer"] else 1e-3 * g["lr_multiplier"])
        assert g["weight_decay"] == pytest.approx(0.1 * g["wd_multiplier"])


def test_packaged_configs_and_paper_values():
    assert {"tiny", "vits14", "vitl14"} <= set(packaged_configs())
    c = load_config("vitl14")
    assert c["student"]["arch"] == "vit_large14" and c["student"]["ffn"] == "swiglu"
    assert c["student"]["drop_path"] == 0.4 and c["optim"]["layerwise_decay"] == 1.0
    assert (c["crops"]["n_global"], c["crops"]["global_size"], c["crops"]["n_local"], c["crops"]["local_size"]) == \
        (2, 224, 8, 98)
    assert c["train"]["batch_size_global"] == 3072 and c["optim"]["iterations"] == 625_000
    assert c["optim"]["base_lr"] == 1.5e-4 and c["optim"]["warmup_iters"] == 100_000
    assert c["dino"]["head_n_prototypes"] == 131072 and c["dino"]["head_bottleneck_dim"] == 384
    assert c["ibot"]["separate_head"] and c["ibot"]["head_n_prototypes"] == 131072
    assert c["centering"] == "sinkhorn_knopp" and c["teacher"]["momentum_teacher"] == 0.994
    assert (c["optim"]["weight_decay"], c["optim"]["weight_decay_end"]) == (0.04, 0.2)
    assert c["compute"]["precision"] == "fp16"
    assert per_rank_batch_size(c, 96) == 32
    with pytest.raises(ConfigError, match="does not divide"):
        per_rank_batch_size(c, 7)


def test_overrides_coercion_and_errors(tmp_path):
    c = load_config("tiny", ["optim.base_lr=1e-3", "train.batch_size_global=64", "ibot.separate_head=false",
                             "crops.local_scale=[0.1, 0.3]", "data.mixture=mix.yaml", "data.weights={a: 1}"])
    assert c["optim"]["base_lr"] == 1e-3 and isinstance(c["optim"]["base_lr"], float)  # YAML 1.1 reads a str
    assert c["train"]["batch_size_global"] == 64 and c["ibot"]["separate_head"] is False
    assert c["crops"]["local_scale"] == [0.1, 0.3]
    # free-form section for build_loader, on top of the default transform preset
    assert c["data"] == {"preset": "paper", "mixture": "mix.yaml", "weights": {"a": 1}}
    with pytest.raises(ConfigError, match="unknown key 'optim.base_rl'"):
        load_config("tiny", ["optim.base_rl=1.0"])
    with pytest.raises(ConfigError, match="must be an integer"):
        load_config("tiny", ["train.batch_size_global=3.5"])
    with pytest.raises(ConfigError, match="multiple of the patch size"):
        load_config("tiny", ["crops.local_size=50"])
    with pytest.raises(ConfigError, match="key=value"):
        load_config("tiny", ["optim.base_lr"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("optim:\n  warmup_iters: 10\n  nope: 1\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: unknown key 'optim.nope'"):
        load_config(bad)
    good = tmp_path / "mine.yaml"
    good.write_text("student:\n  arch: vit_small14\n")
    assert load_config(good)["student"]["arch"] == "vit_small14"
    with pytest.raises(ConfigError, match="packaged configs"):
        load_config("no_such_config")
