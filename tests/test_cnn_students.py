"""CNN+BiFPN students, the student registry and released-DeFM CNN checkpoint compatibility.

Full-size models are built only where sizes matter (parameter counts, tap channels, key layouts) and never run at
224; forward checks use narrow models (``width_mult``) on 64x64 inputs.
"""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from defm_data.models.bifpn import BiFPN, WeightedFusion, pad_to_multiple
from defm_data.models.cnn import BACKBONES, build_scaled_backbone, gn_groups
from defm_data.models.release import (
    KEY_RENAMES,
    RELEASE_CNN_MODELS,
    ReleaseLoadError,
    load_release_cnn,
    load_release_state_dict,
    read_checkpoint,
    release_cnn_layout,
    rename_keys,
    student_name,
)
from defm_data.models.students import (
    CNN_STUDENTS,
    PAPER_PARAMS_M,
    CNNStudent,
    count_parameters,
    create_student,
    list_students,
    student_outputs,
)

# Expected tap channels from shared/reference/defm_dinov2_reference.md §1 (None: the reference gives no value).
REFERENCE_TAP_CHANNELS = {
    "resnet18": (128, 256, 512),
    "resnet34": (128, 256, 512),
    "resnet50": (512, 1024, 2048),
    "regnet_y_400mf": (None, None, 440),
    "regnet_y_800mf": (None, None, 784),
    "regnet_y_1_6gf": (None, None, 888),
    "efficientnet_b0": (40, 80, 192),
    "efficientnet_b2": (48, 88, 208),
    "efficientnet_b4": (56, 112, 272),
    "efficientnet_b6": (72, 144, 344),
}
# BiFPN widths from the same section (regnet_x_400mf: our documented choice)
REFERENCE_WIDTHS = {
    "efficientnet_b0": 64, "efficientnet_b2": 128, "efficientnet_b4": 256, "efficientnet_b6": 256,
    "regnet_y_400mf": 64, "regnet_y_800mf": 128, "regnet_y_1_6gf": 256, "regnet_x_400mf": 64,
    "resnet18": 128, "resnet34": 256, "resnet50": 256,
}


@pytest.fixture(autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _narrow(name: str, width_mult: float = 0.25, seed: int = 0) -> CNNStudent:
    torch.manual_seed(seed)
    return create_student(name, width_mult=width_mult)


# ---------------------------------------------------------------------------------------------------- full size


@pytest.mark.parametrize("name", sorted(CNN_STUDENTS))
def test_full_size_student_architecture(name):
    model = create_student(name)
    norms = [m for m in model.modules() if isinstance(m, (nn.BatchNorm2d, nn.GroupNorm))]
    assert norms and all(isinstance(m, nn.GroupNorm) for m in norms), "a BatchNorm survived"
    for m in norms:
        assert m.num_channels % m.num_groups == 0
        assert m.num_groups == gn_groups(m.num_channels)
        if BACKBONES[name].family == "resnet":
            assert m.num_groups == 32  # the release's plain GroupNorm(32)

    ref = REFERENCE_TAP_CHANNELS.get(name)
    if ref is not None:
        for got, want in zip(model.tap_channels, ref):
            assert want is None or got == want
    assert model.embed_dim == model.tap_channels[-1] == model.norm_cls.normalized_shape[0]
    assert model.dense_dim == REFERENCE_WIDTHS[name] == model.norm_patch.normalized_shape[0]
    assert model.patch_stride == 16

    # no classifier in the student (create_feature_extractor stops at C5)
    keys = model.state_dict().keys()
    assert not any(k.startswith(("backbone.fc.", "backbone.classifier.", "backbone.features.7.",
                                 "backbone.features.8.")) for k in keys)

    # the released layout, written down independently of CNNStudent, is exactly our state dict
    if name in RELEASE_CNN_MODELS.values():
        ours = {k: tuple(v.shape) for k, v in model.state_dict().items()}
        assert release_cnn_layout(name) == ours


@pytest.mark.parametrize("name", sorted(k for k in PAPER_PARAMS_M if k in CNN_STUDENTS and k != "resnet34"))
def test_parameter_counts_match_paper(name):
    n = count_parameters(create_student(name)) / 1e6
    assert abs(n - PAPER_PARAMS_M[name]) / PAPER_PARAMS_M[name] < 0.05, f"{name}: {n:.2f} M"


def test_resnet34_paper_count_corresponds_to_width_128():
    # the paper's 21.8 M is the BiFPN-128 ResNet-34; the released config (our default) uses 256
    assert CNN_STUDENTS["resnet34"].bifpn_width == 256
    n128 = count_parameters(create_student("resnet34", bifpn_width=128)) / 1e6
    assert abs(n128 - 21.8) / 21.8 < 0.05
    n256 = count_parameters(create_student("resnet34")) / 1e6
    assert abs(n256 - 21.8) / 21.8 > 0.05  # documented discrepancy, not hidden


def test_counting_the_classifier_would_not_match_the_paper():
    # the interpretation check: backbone+classifier+BiFPN overshoots EfficientNet-B0's 3.01 M by far
    model = create_student("efficientnet_b0")
    full_tv = sum(p.numel() for p in BACKBONES["efficientnet_b0"].builder(weights=None).parameters())
    with_head = (full_tv + count_parameters(model.fpn)) / 1e6
    assert abs(with_head - 3.01) / 3.01 > 0.5
    assert abs(count_parameters(model) / 1e6 - 3.01) / 3.01 < 0.05


@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_scaled_builder_at_width_one_equals_torchvision(name):
    ours = {k: tuple(v.shape) for k, v in build_scaled_backbone(name, 1.0).state_dict().items()}
    ref = {k: tuple(v.shape) for k, v in BACKBONES[name].builder(weights=None).state_dict().items()}
    assert ours == ref


def test_vit_s14_delegates_to_vit_module():
    pytest.importorskip("defm_data.models.vit")
    model = create_student("vit_s14")
    n = count_parameters(model) / 1e6
    assert abs(n - PAPER_PARAMS_M["vit_s14"]) / PAPER_PARAMS_M["vit_s14"] < 0.05, f"{n:.2f} M"


# ---------------------------------------------------------------------------------------------------- forward


@pytest.mark.parametrize("name", ["resnet18", "resnet50", "regnet_y_400mf", "regnet_x_400mf", "efficientnet_b0"])
def test_forward_shapes_and_norms(name):
    model = _narrow(name).eval()
    x = torch.randn(2, 3, 64, 96)
    with torch.no_grad():
        out = model(x)
        raw = model.forward_no_bifpn(x, norm=False)
    c5 = model.tap_channels[-1]
    assert out["global"].shape == (2, c5) == (2, model.embed_dim)
    for key, stride in (("p3", 8), ("p4", 16), ("p5", 32)):
        assert out["dense"][key].shape == (2, model.dense_dim, 64 // stride, 96 // stride)
    for key, c in zip(("p3", "p4", "p5"), model.tap_channels):
        assert raw["dense"][key].shape[1] == c

    # global = LayerNorm(mean over H, W of the backbone C5) - not of the BiFPN output
    pooled = raw["dense"]["p5"].mean(dim=(2, 3))
    assert torch.allclose(raw["global"], pooled, atol=1e-6)
    expect = F.layer_norm(pooled, (c5,), model.norm_cls.weight, model.norm_cls.bias, eps=1e-6)
    assert torch.allclose(out["global"], expect, atol=1e-5)
    # dense: one LayerNorm over channels (fresh affine = identity) -> zero mean, unit variance per pixel
    for f in out["dense"].values():
        assert torch.allclose(f.mean(dim=1), torch.zeros(()), atol=1e-4)
        assert torch.allclose(f.var(dim=1, unbiased=False), torch.ones(()), atol=1e-2)


def test_256_crop_gives_the_vit_l14_patch_grid():
    model = _narrow("resnet18", 0.125).eval()
    with torch.no_grad():
        p4 = model(torch.randn(1, 3, 256, 256))["dense"]["p4"]
    assert p4.shape[-2:] == (16, 16) == (224 // 14, 224 // 14)


def test_inputs_must_be_multiples_of_32_and_padding_helper():
    model = _narrow("efficientnet_b0").eval()
    x = torch.rand(1, 3, 50, 70) + 1.0
    with pytest.raises(ValueError, match="pad_to_multiple"):
        model(x)
    padded = pad_to_multiple(x)
    assert padded.shape[-2:] == (64, 96)
    assert torch.equal(padded[..., :50, :70], x)
    assert padded[..., 50:, :].abs().sum() == 0 and padded[..., :, 70:].abs().sum() == 0
    assert pad_to_multiple(padded) is padded
    with torch.no_grad():
        assert model(padded)["dense"]["p4"].shape[-2:] == (4, 6)


def test_every_parameter_is_trained():
    # ResNet: no squeeze-excitation, whose 2-unit bottleneck in narrow RegNets can be all-dead at init
    model = _narrow("resnet18")
    out = model(torch.randn(2, 3, 64, 64))
    g = torch.Generator().manual_seed(1)
    loss = (out["global"] * torch.randn(out["global"].shape, generator=g)).sum()
    for f in out["dense"].values():
        loss = loss + (f * torch.randn(f.shape, generator=g)).sum()
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_construction_and_forward_are_deterministic():
    a, b = _narrow("efficientnet_b0", seed=3), _narrow("efficientnet_b0", seed=3)
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert ka == kb and torch.equal(va, vb)
    x = torch.randn(1, 3, 64, 64)
    a.eval(), b.eval()
    with torch.no_grad():
        assert torch.equal(a(x)["dense"]["p4"], b(x)["dense"]["p4"])
    c = _narrow("efficientnet_b0", seed=4)
    assert not torch.equal(c.fpn.proj[0].weight, a.fpn.proj[0].weight)


# ---------------------------------------------------------------------------------------------------- BiFPN


def test_weighted_fusion_is_fast_normalised():
    fuse = WeightedFusion(2)
    a, b = torch.randn(1, 4, 2, 2), torch.randn(1, 4, 2, 2)
    assert torch.allclose(fuse([a, b]), (a + b) / (2 + 1e-6))  # weights start at 1
    with torch.no_grad():
        fuse.weights.copy_(torch.tensor([3.0, -1.0]))  # relu drops the negative weight
    assert torch.allclose(fuse([a, b]), 3 * a / (3 + 1e-6))


def test_bifpn_matches_the_definition():
    torch.manual_seed(0)
    bifpn = BiFPN([6, 10, 14], width=8)
    with torch.no_grad():  # distinct fusion weights, so a swapped node index would show
        for i, m in enumerate(list(bifpn.blocks[0].fuse_topdown) + list(bifpn.blocks[0].fuse_bottomup)):
            m.weights.copy_(torch.tensor([1.0 + i, 0.5 + 2 * i]))
    feats = [torch.randn(2, 6, 16, 16), torch.randn(2, 10, 8, 8), torch.randn(2, 14, 4, 4)]
    with torch.no_grad():
        got = bifpn(feats)

        def fuse(m, a, b):
            w = m.weights.clamp(min=0)
            return (w[0] * a + w[1] * b) / (w.sum() + 1e-6)

        layer = bifpn.blocks[0]
        f = [bifpn.proj[i](feats[i]) for i in range(3)]
        td2 = f[2]
        td1 = fuse(layer.fuse_topdown[1], f[1], F.interpolate(td2, scale_factor=2, mode="nearest"))
        td0 = fuse(layer.fuse_topdown[0], f[0], F.interpolate(td1, scale_factor=2, mode="nearest"))
        o0 = td0
        o1 = fuse(layer.fuse_bottomup[0], td1, F.max_pool2d(o0, 2))
        o2 = fuse(layer.fuse_bottomup[1], td2, F.max_pool2d(o1, 2))
        want = [layer.convs[i](o) for i, o in enumerate((o0, o1, o2))]
    for g, w in zip(got, want):
        assert g.shape == w.shape and torch.allclose(g, w, atol=1e-6)
    assert bifpn.proj[0].bias is not None and layer.convs[0].bias is not None


def test_bifpn_rejects_levels_that_do_not_halve():
    bifpn = BiFPN([4, 4, 4], width=4)
    bad = [torch.randn(1, 4, 10, 10), torch.randn(1, 4, 5, 5), torch.randn(1, 4, 3, 3)]
    with pytest.raises(ValueError, match="pad the input"):
        bifpn(bad)
    with pytest.raises(ValueError, match="level 1 must be"):
        bifpn([torch.randn(1, 4, 8, 8), torch.randn(1, 3, 4, 4), torch.randn(1, 4, 2, 2)])


# ---------------------------------------------------------------------------------------------------- registry


def test_registry_names_and_config_roundtrip():
    names = list_students()
    for required in ["resnet18", "resnet34", "resnet50", "regnet_y_400mf", "regnet_y_800mf", "regnet_y_1_6gf",
                     "regnet_x_400mf", "efficientnet_b0", "efficientnet_b2", "efficientnet_b4",
                     "efficientnet_b6", "vit_s14"]:
        assert required in names
    with pytest.raises(KeyError, match="resnet18"):
        create_student("resnet19")
    model = _narrow("regnet_x_400mf", 0.5)
    cfg = dict(model.config)
    again = create_student(cfg.pop("name"), **cfg)
    assert {k: v.shape for k, v in again.state_dict().items()} == {k: v.shape for k, v in model.state_dict().items()}


# ---------------------------------------------------------------------------------------------------- release


def _release_state_dict(name: str, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {k: torch.randn(shape, generator=g) for k, shape in release_cnn_layout(name).items()}


@pytest.mark.parametrize("hub", ["defm_resnet18", "defm_regnet_y_400mf", "defm_efficientnet_b0"])
def test_release_layout_loads_strictly(hub):
    sd = _release_state_dict(hub)
    model = create_student(student_name(hub))
    load_release_state_dict(model, {"model": sd})
    own = model.state_dict()
    assert set(own) == set(sd)
    for k, v in sd.items():
        assert torch.equal(own[k], v), k


def test_wrapper_prefixes_are_renamed_by_the_table():
    sd = _release_state_dict("efficientnet_b0")
    wrapped = {"module." + k: v for k, v in sd.items()}
    assert rename_keys(wrapped, KEY_RENAMES).keys() == sd.keys()
    model = create_student("efficientnet_b0")
    load_release_state_dict(model, {"model": wrapped})
    assert torch.equal(model.norm_patch.weight, sd["norm_patch.weight"])
    with pytest.raises(ValueError, match="collide"):
        rename_keys({"module.a": torch.zeros(1), "a": torch.zeros(1)})


def test_corrupted_release_state_dict_reports_bad_keys():
    sd = _release_state_dict("resnet18")
    sd.pop("fpn.proj.1.weight")
    sd.pop("backbone.layer3.0.conv1.weight")
    sd["fpn.blocks.0.fuse_middle.0.weights"] = torch.ones(2)
    sd["norm_cls.weight"] = torch.ones(384)
    model = create_student("resnet18")
    before = model.fpn.proj[0].weight.clone()
    with pytest.raises(ReleaseLoadError) as info:
        load_release_state_dict(model, sd, source="defm_resnet18.pth")
    err = info.value
    assert err.missing == ["backbone.layer3.0.conv1.weight", "fpn.proj.1.weight"]
    assert err.unexpected == ["fpn.blocks.0.fuse_middle.0.weights"]
    assert err.mismatched == [("norm_cls.weight", (384,), (512,))]
    text = str(err)
    for needle in ["defm_resnet18.pth", "fpn.proj.1.weight", "fuse_middle", "(384,) vs (512,)"]:
        assert needle in text
    assert torch.equal(model.fpn.proj[0].weight, before), "a failed load must not touch the model"


def test_narrow_student_cannot_take_release_weights():
    with pytest.raises(ReleaseLoadError) as info:
        load_release_state_dict(_narrow("efficientnet_b0"), _release_state_dict("efficientnet_b0"))
    assert info.value.mismatched and not info.value.missing and not info.value.unexpected


def test_read_and_load_release_checkpoint_files(tmp_path):
    from safetensors.torch import save_file

    sd = _release_state_dict("defm_efficientnet_b0", seed=5)
    pth = tmp_path / "defm_efficientnet_b0.pth"
    torch.save({"model": sd}, pth)
    model = load_release_cnn("defm_efficientnet_b0", pth)
    assert torch.equal(model.fpn.blocks[0].convs[2].weight, sd["fpn.blocks.0.convs.2.weight"])
    st = tmp_path / "b0.safetensors"
    save_file(sd, str(st))
    assert read_checkpoint(st).keys() == sd.keys()
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        read_checkpoint(tmp_path / "missing.pth")
    with pytest.raises(KeyError, match="defm_resnet18"):
        student_name("defm_resnet101")


class _NotATensor:  # a pickled object that weights_only loading must refuse
    pass


def test_pickled_objects_are_refused(tmp_path):
    bad = tmp_path / "evil.pth"
    torch.save({"model": {"x": torch.zeros(1)}, "extra": _NotATensor()}, bad)
    with pytest.raises(ValueError, match="evil.pth"):
        read_checkpoint(bad)


def test_gn_group_rule():
    assert [gn_groups(c) for c in (64, 88, 104, 440, 96, 7, 48)] == [32, 8, 8, 8, 32, 1, 16]
    assert gn_groups(200) == 8 and gn_groups(200, max_groups=4) == 4


def test_student_outputs_is_uniform_across_cnn_and_vit():
    cnn = _narrow("resnet18").eval()
    x = torch.randn(1, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(student_outputs(cnn, x)["dense"]["p4"], cnn(x)["dense"]["p4"])
    pytest.importorskip("defm_data.models.vit")
    torch.manual_seed(0)
    vit = create_student("vit_t14").eval()
    assert any(k.endswith("mlp.w12.weight") for k in vit.state_dict())  # the release's SwiGLU FFN
    x = torch.randn(2, 3, 56, 84)
    with torch.no_grad():
        out = student_outputs(vit, x)
        feats = vit.forward_features(x)
    assert out["global"].shape == (2, vit.embed_dim)
    assert out["dense"]["p4"].shape == (2, vit.embed_dim, 4, 6)
    # token n sits at grid row n // 6, column n % 6
    assert torch.equal(out["dense"]["p4"][:, :, 1, 2], feats["x_norm_patchtokens"][:, 1 * 6 + 2])
