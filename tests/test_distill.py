"""Distillation: one shared teacher forward per batch, crop plan, EMA export round trip, exact resume, teacher
loading (our runs, exports, the release's key layout), load_encoder, embed_set; and (slow) the kNN gain.

The fast tests use a micro teacher (a 32-wide ViT at 28 px: a 2x2 patch grid, so CNN students get 32 px crops) and
four narrow students in one run on a synthetic set. The slow test pretrains a tiny teacher with the real trainer
and checks each distilled student's kNN against its random initialisation.
"""
from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from defm_data.models.heads import DINOHead
from defm_data.models.loading import (EncoderLoadError, load_encoder, load_teacher_parts, release_vit,
                                      split_heads)
from defm_data.models.vit import CheckpointMismatch, build_vit, swiglu_hidden_dim
from defm_data.train.checkpoint import TRAIN_FILE, find_latest, load_file
from defm_data.train.config import ConfigError
from defm_data.train.distill import (FrozenTeacher, build_teacher, cnn_local_size, crop_plan, distill,
                                     load_distill_config, mixture_loader, parse_students, student_kind)

torch.set_num_threads(1)

STUDENTS = ("[{name: resnet18, width_mult: 0.25}, {name: regnet_y_400mf, width_mult: 0.25}, "
            "{name: efficientnet_b0, width_mult: 0.25}, {name: vit_s14, embed_dim: 32, depth: 1, num_heads: 2}]")
MICRO = [f"students={STUDENTS}", "student_head.hidden_dim=32", "student_head.bottleneck_dim=16",
         "crops.local_size=14", "crops.n_local=2", "optim.iterations=4", "optim.warmup_iters=1",
         "optim.freeze_last_layer_iters=1", "teacher.warmup_teacher_temp_iters=2", "train.batch_size_global=4",
         "train.log_every=1", "train.checkpoint_every=2", "train.knn_every=0", "train.progress=false",
         "compute.threads=1", "ema.momentum=0.5", "ema.final_momentum=0.9"]


def micro_cfg(*extra: str) -> dict:
    return load_distill_config("distill_tiny", [*MICRO, *extra])


def micro_teacher(seed: int = 0) -> FrozenTeacher:
    torch.manual_seed(seed)
    vit = build_vit("vit_tiny14", embed_dim=32, depth=2, num_heads=2, img_size=28, layerscale=None)
    return FrozenTeacher(vit, DINOHead(32, 24, hidden_dim=32, bottleneck_dim=16),
                         DINOHead(32, 20, hidden_dim=32, bottleneck_dim=16), preset="defm", source="micro",
                         heads_origin="random")


@pytest.fixture(scope="module")
def data(tmp_path_factory, synthetic_set) -> Path:
    return synthetic_set(tmp_path_factory.mktemp("distill_sets"), "train", 16, 3)


@pytest.fixture(scope="module")
def run_a(tmp_path_factory, data) -> tuple[Path, dict]:
    """The reference multi-student run: 4 steps straight through (checkpoints at 2 and 4)."""
    out = tmp_path_factory.mktemp("run_a")
    summary = distill(micro_cfg(), mixture_loader(str(data), index_cache=False), out,
                      teacher=micro_teacher()).to_dict()
    return out, summary


def metrics(run: Path) -> dict[int, dict]:
    recs = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines() if ln.strip()]
    return {r["iter"]: r for r in recs if "teacher_temp" in r}


# -- config and crop plan ------------------------------------------------------------------------------------

def test_configs_and_students_override():
    tiny, big = load_distill_config("distill_tiny"), load_distill_config("distill_vitl14")
    assert [s.name for s in parse_students(tiny)] == ["resnet18", "regnet_y_400mf", "efficientnet_b0", "vit_s14"]
    assert big["optim"]["iterations"] == 200000 and big["train"]["batch_size_global"] == 2048
    assert big["optim"]["base_lr"] == 1e-3 and big["optim"]["scaling_rule"] == "none"
    cfg = load_distill_config("distill_vitl14", ["students=resnet18,vit_s14", "optim.base_lr=5e-4"])
    assert [s.id for s in parse_students(cfg)] == ["resnet18", "vit_s14"] and cfg["optim"]["base_lr"] == 5e-4
    with pytest.raises(ConfigError, match="unknown student 'resnet19'"):
        load_distill_config("distill_tiny", ["students=[resnet19]"])
    with pytest.raises(ConfigError, match="duplicate id 'resnet18'"):
        load_distill_config("distill_tiny", ["students=[resnet18, resnet18]"])
    with pytest.raises(ConfigError, match="unknown key 'base_rl'"):
        load_distill_config("distill_tiny", ["students=[{name: resnet18, optim: {base_rl: 1}}]"])
    two = load_distill_config("distill_tiny", ["students=[{name: resnet18, id: a}, {name: resnet18, id: b}]"])
    assert [s.id for s in parse_students(two)] == ["a", "b"]


def test_crop_plan_matches_the_paper_for_vit_l14():
    cfg = load_distill_config("distill_vitl14")
    vit = build_vit("vit_large14", embed_dim=16, depth=1, num_heads=1, ffn="swiglu")  # ViT-L/14 geometry, tiny
    t = FrozenTeacher(vit, DINOHead(16, 8, hidden_dim=8, bottleneck_dim=8))
    kinds = [student_kind(s) for s in parse_students(cfg)]
    plan = crop_plan(cfg, t, kinds, [14])
    assert (plan.teacher_global, plan.teacher_grid) == (224, 16)
    assert (plan.vit_global, plan.vit_local) == (224, 98)
    assert (plan.cnn_global, plan.cnn_local) == (256, 128)  # 16x16 F/16 map; 98*16/14 = 112 -> 128 (/32)
    assert (plan.loader_global, plan.loader_local) == (256, 128)
    assert cnn_local_size(56, 14) == 64 and cnn_local_size(98, 14) == 128
    only_vit = crop_plan(cfg, t, ["vit"], [14])
    assert (only_vit.loader_global, only_vit.loader_local) == (224, 98)
    with pytest.raises(ConfigError, match="cnn_global_size=112 is not a multiple of 32"):
        crop_plan(load_distill_config("distill_vitl14", ["crops.global_size=98"]), t, ["cnn"])


def test_patch_sampling_selects_the_same_rows_for_teacher_and_student():
    from defm_data.models.students import create_student
    from defm_data.train.distill import DistillStudent, sample_patches

    g = torch.Generator().manual_seed(0)
    idx = sample_patches(3, 16, 0.25, g)
    assert idx.shape == (12,) and torch.equal(idx, idx.sort().values)
    assert torch.equal(torch.bincount(idx // 16), torch.tensor([4, 4, 4]))
    assert sample_patches(3, 16, 1.0, g) is None
    t = micro_teacher()
    x = torch.randn(3, 3, 28, 28)
    full, part = t(x), t(x, sample_patches(3, 4, 0.5, torch.Generator().manual_seed(1)))
    sel = sample_patches(3, 4, 0.5, torch.Generator().manual_seed(1))
    torch.testing.assert_close(part["patch_logits"], full["patch_logits"][sel])
    torch.manual_seed(0)
    cnn = create_student("resnet18", width_mult=0.25)
    st = DistillStudent(cnn, DINOHead(cnn.embed_dim, 24, hidden_dim=32, bottleneck_dim=16),
                        DINOHead(cnn.dense_dim, 20, hidden_dim=32, bottleneck_dim=16), global_size=64,
                        local_size=32, target_grid=2)  # a 4x4 F/16 map, averaged down to the 2x2 teacher grid
    xs = torch.randn(3, 3, 64, 64)
    a, b = st(xs), st(xs, patch_index=sel)
    assert a["patch_logits"].shape == (12, 20)
    torch.testing.assert_close(b["patch_logits"], a["patch_logits"][sel])


# -- the multi-student run -------------------------------------------------------------------------------------

def test_one_teacher_forward_per_batch_shared_by_all_students(run_a):
    out, s = run_a
    assert s["steps"] == 4 and s["finished"]
    assert s["teacher_forwards"] == 4  # not 4 x 4 students
    assert s["plan"]["teacher_grid"] == 2 and s["plan"]["loader_global"] == 32
    sizes = {k: (v["kind"], v["global_size"], v["local_size"]) for k, v in s["students"].items()}
    assert sizes == {"resnet18": ("cnn", 32, 32), "regnet_y_400mf": ("cnn", 32, 32),
                     "efficientnet_b0": ("cnn", 32, 32), "vit_s14": ("vit", 28, 14)}
    m = metrics(out)
    assert sorted(m) == [0, 1, 2, 3]
    for sid in sizes:
        for it in m:
            for term in ("loss", "dino_local_crops_loss", "dino_global_crops_loss", "koleo_loss", "ibot_loss"):
                assert math.isfinite(m[it][f"{sid}/{term}"]), (sid, it, term)
        assert m[0][f"{sid}/lr"] == 0.0 and m[1][f"{sid}/lr"] == pytest.approx(1e-3)  # warm-up, own schedule
    # the iBOT targets are the teacher's 20-prototype head, the DINO targets its 24-prototype head
    ck = load_file(find_latest(out) / TRAIN_FILE)  # weights_only
    heads = ck["students"]["resnet18"]["model"]
    assert heads["dino_head.last_layer.parametrizations.weight.original1"].shape[0] == 24
    assert heads["ibot_head.last_layer.parametrizations.weight.original1"].shape[0] == 20


def test_ema_export_loads_back_bit_exactly(run_a):
    out, s = run_a
    ck = load_file(find_latest(out) / TRAIN_FILE)
    for sid, info in s["students"].items():
        enc = load_encoder(info["export"])
        assert enc.kind == info["kind"] and enc.preset == "defm" and enc.input_size == info["global_size"]
        ema, model = ck["students"][sid]["ema"], ck["students"][sid]["model"]
        got = enc.model.state_dict()
        assert sorted(got) == sorted(ema)
        assert all(torch.equal(got[k], ema[k]) for k in ema)
        # the export is the EMA, not the raw student
        raw = {k[len("backbone."):]: v for k, v in model.items() if k.startswith("backbone.")}
        assert any(not torch.equal(raw[k], ema[k]) for k in ema if raw[k].is_floating_point())
        x = torch.randn(2, 3, enc.input_size, enc.input_size)
        assert enc(x).shape == (2, enc.embed_dim)
    by_run = load_encoder(out, student="vit_s14")
    assert by_run.kind == "vit" and by_run.name == "vit_s14"
    with pytest.raises(EncoderLoadError, match="4 exported students"):
        load_encoder(out)


def test_exact_resume_and_teacher_guard(run_a, data, tmp_path):
    ref_out, _ = run_a
    build = mixture_loader(str(data), index_cache=False)
    first = distill(micro_cfg(), build, tmp_path, teacher=micro_teacher(), max_steps=2).to_dict()
    assert first["iteration"] == 2 and not first["finished"]
    second = distill(micro_cfg(), build, tmp_path, teacher=micro_teacher()).to_dict()
    assert second["start_iteration"] == 2 and second["iteration"] == 4 and second["teacher_forwards"] == 2
    a = load_file(find_latest(ref_out) / TRAIN_FILE)["students"]
    b = load_file(find_latest(tmp_path) / TRAIN_FILE)["students"]
    for sid in a:
        for part in ("model", "ema"):
            assert all(torch.equal(a[sid][part][k], b[sid][part][k]) for k in a[sid][part]), (sid, part)
    ma, mb = metrics(ref_out), metrics(tmp_path)
    assert sorted(mb) == [0, 1, 2, 3] and ma[3]["resnet18/loss"] == mb[3]["resnet18/loss"]
    with pytest.raises(ValueError, match="distilled from another teacher"):
        distill(micro_cfg("optim.iterations=6"), build, tmp_path, teacher=micro_teacher(seed=1))


# -- teachers ------------------------------------------------------------------------------------------------

def _trainer_run(out: Path) -> dict:
    from defm_data.train.config import load_config
    from defm_data.train.meta_arch import synthetic_batch
    from defm_data.train.trainer import train

    cfg = load_config("tiny", ["student.embed_dim=32", "student.depth=1", "student.num_heads=2",
                               "crops.global_size=28", "crops.local_size=14", "crops.n_local=2", "student.img_size=28",
                               "dino.head_n_prototypes=24", "dino.head_hidden_dim=32", "dino.head_bottleneck_dim=16",
                               "ibot.head_n_prototypes=20", "ibot.head_hidden_dim=32", "ibot.head_bottleneck_dim=16",
                               "optim.iterations=1", "optim.warmup_iters=0", "optim.freeze_last_layer_iters=0",
                               "train.batch_size_global=2", "train.knn_every=0", "train.progress=false",
                               "compute.threads=1"])
    batches = [synthetic_batch(cfg, 2, generator=torch.Generator().manual_seed(0))]
    return train(cfg, lambda c, r, w: batches, out)


def test_teacher_from_our_trainer_run_and_export(tmp_path, data, monkeypatch):
    _trainer_run(tmp_path / "pre")
    cfg = micro_cfg()
    t = build_teacher(cfg, tmp_path / "pre")  # the run dir: latest checkpoint, heads included
    assert t.heads_origin == "checkpoint" and t.img_size == 28
    assert (t.dino_head.out_dim, t.ibot_head.out_dim) == (24, 20)
    enc = load_encoder(tmp_path / "pre")  # the same run as a plain encoder (its export)
    assert all(torch.equal(enc.model.state_dict()[k], v) for k, v in t.backbone.state_dict().items())
    ck = load_encoder(find_latest(tmp_path / "pre") / TRAIN_FILE)  # or its checkpoint file
    assert all(torch.equal(ck.model.state_dict()[k], v) for k, v in t.backbone.state_dict().items())
    with pytest.warns(UserWarning, match="no teacher heads"):
        r = build_teacher(cfg, tmp_path / "pre" / "export")  # backbone only
    assert r.heads_origin == "random" and r.dino_head.out_dim == cfg["teacher"]["head_n_prototypes"]
    with pytest.raises(ConfigError, match="has no DINO/iBOT heads"):
        build_teacher(micro_cfg("teacher.heads=checkpoint"), tmp_path / "pre" / "export")
    # one bf16 step with half of the patches in the iBOT loss, no local crops, a plain list as the loader
    s = distill(micro_cfg("optim.iterations=1", "optim.warmup_iters=0", "crops.n_local=0", "ibot.patch_fraction=0.5",
                          "compute.precision=bf16"),
                lambda c, rank, w: [_batch_for(c)], tmp_path / "d", teacher=tmp_path / "pre").to_dict()
    assert s["teacher"]["heads"] == "checkpoint" and s["teacher_forwards"] == 1
    for v in s["students"].values():
        assert math.isfinite(v["last"]["ibot_loss"]) and v["last"]["dino_local_crops_loss"] == 0.0
    # the CLI: teacher path, data set (mixture), kNN sets, key=value overrides; it prints each student's kNN
    from typer.testing import CliRunner

    from defm_data.cli import app

    monkeypatch.setenv("DEFM_STREAM_CACHE", str(tmp_path / "index-cache"))  # not the user's ~/.cache
    args = ["distill", "--teacher", str(tmp_path / "pre"), "--data", str(data), "--out", str(tmp_path / "cli"),
            "--config", "distill_tiny", "--knn-train", str(data), "--knn-val", str(data), *MICRO,
            "optim.iterations=1", "optim.warmup_iters=0", "students=[{name: resnet18, width_mult: 0.25}]"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    knn = [r for r in (json.loads(ln) for ln in (tmp_path / "cli" / "metrics.jsonl").read_text().splitlines())
           if "resnet18/knn_top1" in r]
    assert [r["iter"] for r in knn] == [0, 1]
    line = next(ln for ln in res.output.splitlines() if ln.startswith("resnet18 "))
    assert f"kNN top-1 {knn[-1]['resnet18/knn_top1']:.1f}  top-5 {knn[-1]['resnet18/knn_top5']:.1f}" in line
    assert "1/1 iterations" in res.output and "teacher forwards 1" in res.output
    assert load_encoder(tmp_path / "cli").kind == "cnn"


def _batch_for(cfg: dict) -> dict:
    c = cfg["crops"]
    g = torch.Generator().manual_seed(0)
    n = int(cfg["train"]["batch_size_global"])
    return {"global_crops": torch.randn(2 * n, 3, c["loader_global_size"], c["loader_global_size"], generator=g),
            "local_crops": torch.zeros(0, 3, c["loader_local_size"], c["loader_local_size"])}


def release_vit_s14_layout() -> dict[str, tuple[int, ...]]:
    """The released ViT-S/14 checkpoint's keys and shapes, written from the release config (384 wide, 12 blocks,
    6 heads, patch 14, 16x16 pos grid + cls, fused SwiGLU hidden 1024, LayerScale, mask token, block_chunks 4)."""
    d, hid, n = 384, 1024, 12
    lay: dict[str, tuple[int, ...]] = {"cls_token": (1, 1, d), "pos_embed": (1, 257, d), "mask_token": (1, d),
                                       "patch_embed.proj.weight": (d, 3, 14, 14), "patch_embed.proj.bias": (d,),
                                       "norm.weight": (d,), "norm.bias": (d,)}
    per_chunk = n // 4
    for i in range(n):
        p = f"blocks.{i // per_chunk}.{i}."
        lay.update({p + "norm1.weight": (d,), p + "norm1.bias": (d,), p + "attn.qkv.weight": (3 * d, d),
                    p + "attn.qkv.bias": (3 * d,), p + "attn.proj.weight": (d, d), p + "attn.proj.bias": (d,),
                    p + "ls1.gamma": (d,), p + "norm2.weight": (d,), p + "norm2.bias": (d,),
                    p + "mlp.w12.weight": (2 * hid, d), p + "mlp.w12.bias": (2 * hid,),
                    p + "mlp.w3.weight": (d, hid), p + "mlp.w3.bias": (d,), p + "ls2.gamma": (d,)})
    return lay


def test_release_vit_layout_loads_strictly(tmp_path):
    assert swiglu_hidden_dim(384) == 1024 and swiglu_hidden_dim(1024) == 2736
    lay = release_vit_s14_layout()
    sd = {k: torch.full(shape, float(i)) for i, (k, shape) in enumerate(lay.items())}
    path = tmp_path / "defm_vit_s14.pth"
    torch.save({"model": sd}, path)
    enc = load_encoder("defm_vit_s14", checkpoint=path)
    assert enc.kind == "vit" and enc.preset == "defm" and enc.input_size == 224
    got = enc.model.state_dict()
    assert len(got) == len(lay)
    key = re.compile(r"^blocks\.\d+\.(\d+)\.")
    for i, k in enumerate(lay):
        assert torch.all(got[key.sub(r"blocks.\1.", k)] == float(i)), k  # every tensor landed on its own name
    same = load_encoder(path)  # the file stem names the model
    assert torch.equal(same.model.mask_token, enc.model.mask_token)
    parts = load_teacher_parts(path)
    assert parts.heads == {} and parts.preset == "defm"
    # a key missing and a stray one: strict loading names both
    bad = dict(sd)
    bad.pop("blocks.2.8.mlp.w3.weight")
    bad["blocks.0.0.mlp.fc1.weight"] = torch.zeros(1)
    torch.save(bad, tmp_path / "bad.pth")
    with pytest.raises(CheckpointMismatch) as e:
        load_encoder("defm_vit_s14", checkpoint=tmp_path / "bad.pth")
    assert "blocks.8.mlp.w3.weight" in str(e.value) and "blocks.0.mlp.fc1.weight" in str(e.value)
    assert "bad.pth" in str(e.value)


def test_dinov2_style_teacher_checkpoint_with_heads(tmp_path):
    """A full teacher state (backbone. / dino_head. / ibot_head., old weight-norm names) gives backbone + heads."""
    torch.manual_seed(0)
    vit = build_vit("vit_tiny14", embed_dim=32, depth=4, num_heads=2, ffn="swiglu", img_size=28)
    head = DINOHead(32, 24, hidden_dim=32, bottleneck_dim=16)
    state = {}
    for k, v in vit.state_dict().items():
        m = re.match(r"^blocks\.(\d+)\.(.*)$", k)
        state["backbone." + (f"blocks.{int(m.group(1)) // 2}.{m.group(1)}.{m.group(2)}" if m else k)] = v
    for k, v in head.state_dict().items():
        k = k.replace("parametrizations.weight.original0", "weight_g").replace("parametrizations.weight.original1",
                                                                                "weight_v")
        state["dino_head." + k] = v
    torch.save({"teacher": state}, tmp_path / "teacher.pth")
    backbone, heads = split_heads(torch.load(tmp_path / "teacher.pth", weights_only=True))
    assert sorted(heads) == ["dino_head"]
    parts = load_teacher_parts(tmp_path / "teacher.pth", model="vit_tiny14", embed_dim=32, depth=4, num_heads=2,
                               ffn="swiglu", img_size=28)
    assert all(torch.equal(parts.backbone.state_dict()[k], v) for k, v in vit.state_dict().items())
    x = torch.randn(3, 32)
    assert torch.equal(parts.heads["dino_head"](x), head(x))
    t = build_teacher(micro_cfg(), FrozenTeacher(parts.backbone, parts.heads["dino_head"]))
    assert t.ibot_head is t.dino_head  # a shared head serves both losses


# -- load_encoder / embed ---------------------------------------------------------------------------------------

def test_load_encoder_names_and_release_cnn(tmp_path):
    from defm_data.models.release import release_cnn_layout

    import defm_data

    assert defm_data.load_encoder is load_encoder
    enc = load_encoder("resnet18", width_mult=0.25)
    assert enc.kind == "cnn" and enc.input_size == 256 and enc.input_multiple == 32
    assert enc(torch.randn(1, 3, 64, 64)).shape == (1, enc.embed_dim)
    assert load_encoder("vit_small14").embed_dim == 384 and release_vit("defm_vit_l14", depth=1).embed_dim == 1024
    with pytest.raises(EncoderLoadError, match="unknown encoder name 'resnet19'"):
        load_encoder("resnet19")
    sd = {k: torch.zeros(shape) for k, shape in release_cnn_layout("defm_resnet18").items()}
    sd["norm_cls.weight"] = torch.arange(512, dtype=torch.float32)
    torch.save({"model": sd}, tmp_path / "defm_resnet18.pth")
    cnn = load_encoder(tmp_path / "defm_resnet18.pth")
    assert cnn.kind == "cnn" and torch.equal(cnn.model.norm_cls.weight, sd["norm_cls.weight"])
    with pytest.raises(EncoderLoadError, match="needs a model name"):
        load_encoder(_renamed(tmp_path, "weights.pth"))


def _renamed(tmp: Path, name: str) -> Path:
    src = tmp / "defm_resnet18.pth"
    dst = tmp / name
    dst.write_bytes(src.read_bytes())
    return dst


def test_embed_set_parquet_and_npy(run_a, data, tmp_path):
    from defm_data.data.transforms import prepare_input
    from defm_data.eval.embed import embed_set, iter_labelled, read_features

    _, s = run_a
    enc = load_encoder(s["students"]["regnet_y_400mf"]["export"])
    pq = embed_set(data, enc, tmp_path / "f.parquet", batch_size=5)
    npy = embed_set(data, s["students"]["regnet_y_400mf"]["export"], tmp_path / "f.npy", batch_size=5)
    assert pq["rows"] == npy["rows"] == 16 and pq["dim"] == enc.embed_dim and pq["skipped"] == 0
    f1, t1 = read_features(tmp_path / "f.parquet")
    f2, t2 = read_features(tmp_path / "f.npy")
    assert f1.shape == (16, enc.embed_dim) and np.array_equal(f1, f2)
    samples = list(iter_labelled(data))
    assert t1.column("key").to_pylist() == t2.column("key").to_pylist() == [x["key"] for x in samples]
    assert t1.column("label").to_pylist() == [x["label"] for x in samples]
    with torch.no_grad():
        direct = enc(prepare_input([x["depth"] for x in samples[:3]], enc.input_size, "defm")).numpy()
    np.testing.assert_allclose(f1[:3], direct, rtol=1e-4, atol=1e-5)  # batch size changes only the rounding
    prepared = enc.prepare([x["depth"] for x in samples[:3]])
    assert prepared.shape == (3, 3, enc.input_size, enc.input_size)
    assert torch.equal(prepared, prepare_input([x["depth"] for x in samples[:3]], enc.input_size, "defm"))
    meta = json.loads(t1.schema.metadata[b"defm_embed"])
    assert meta["kind"] == "cnn" and meta["preset"] == "defm" and meta["dim"] == enc.embed_dim
    assert not list(tmp_path.glob("*.part"))
    with pytest.raises(ValueError, match="must end in .parquet or .npy"):
        embed_set(data, enc, tmp_path / "f.csv")


# -- slow: the distilled students learn the teacher's knowledge -------------------------------------------------

def _pretrain_loader(train_set: Path):
    from defm_data.data.collate import CropCollator
    from defm_data.data.multicrop import DepthMultiCrop
    from defm_data.stream import MixtureStream
    from defm_data.train.config import per_rank_batch_size
    from defm_data.train.distill import DistillCropTransform
    from defm_data.data.transforms import Log1p3Transform

    def build(cfg, rank, world):
        c = cfg["crops"]
        mc = DepthMultiCrop(global_size=c["global_size"], local_size=c["local_size"], n_global=c["n_global"],
                            n_local=c["n_local"], global_scale=c["global_scale"], local_scale=c["local_scale"],
                            transform=Log1p3Transform("defm"))
        stream = MixtureStream(str(train_set), seed=0, rank=rank, world_size=world, index_cache=False, with_seg=False)
        stream.transform = DistillCropTransform(mc, stream, 0)
        collate = CropCollator(mask_probability=0.5, patch_size=14, global_size=c["global_size"],
                               local_size=c["local_size"], seed=rank)
        loader = stream.loader(per_rank_batch_size(cfg, world), collate_fn=collate, drop_last=True)
        return loader, loader

    return build


@pytest.mark.slow
def test_distilled_students_beat_their_random_init_on_knn(tmp_path, synthetic_set):
    """Pretrain a tiny teacher with the trainer (60 steps; no LayerScale and a fast EMA so that its features and heads
    are informative after so few CPU steps), then distil it into the four students in one run (80 steps) and compare
    each student's EMA kNN top-1 on a synthetic validation set at step 0 (= its random init) and at the end.

    The label is the synthetic scene's metric regime (tabletop / rooms / outdoor), which the pretrained teacher
    separates (asserted); the dominant-shape class is beyond a teacher this small (it stays near chance itself).
    """
    from defm_data.train.config import load_config
    from defm_data.train.trainer import train

    train_set = synthetic_set(tmp_path, "train", 320, 11)
    val_set = synthetic_set(tmp_path, "val", 160, 12)
    pre = load_config("tiny", [
        "student.embed_dim=96", "student.depth=3", "student.num_heads=3", "student.layerscale=0",
        "student.img_size=56", "crops.global_size=56", "crops.local_size=28", "crops.n_local=2",
        "dino.head_n_prototypes=256", "dino.head_hidden_dim=128", "dino.head_bottleneck_dim=64",
        "ibot.head_n_prototypes=256", "ibot.head_hidden_dim=128", "ibot.head_bottleneck_dim=64",
        "teacher.momentum_teacher=0.9", "teacher.warmup_teacher_temp_iters=20", "optim.iterations=60",
        "optim.warmup_iters=10", "optim.freeze_last_layer_iters=5", "train.batch_size_global=32",
        "train.checkpoint_every=0", "train.knn_every=0", "train.progress=false", "compute.threads=1",
        "data.preset=defm"])  # what _pretrain_loader feeds it, so load_encoder / distill use the same preset
    train(pre, _pretrain_loader(train_set), tmp_path / "teacher")
    knn = {"train": str(train_set), "val": str(val_set), "label_key": "regime"}
    cfg = load_distill_config("distill_tiny", [
        "students=[{name: resnet18, width_mult: 0.25}, {name: regnet_y_400mf, width_mult: 0.25}, "
        "{name: efficientnet_b0, width_mult: 0.25}, {name: vit_s14, embed_dim: 64, depth: 2, num_heads: 2}]",
        "student_head.hidden_dim=128", "student_head.bottleneck_dim=64", "crops.local_size=28", "crops.n_local=2",
        "optim.iterations=80", "optim.warmup_iters=5", "optim.base_lr=2e-3", "optim.freeze_last_layer_iters=0",
        "teacher.teacher_temp=0.04", "teacher.warmup_teacher_temp_iters=0", "ema.momentum=0.9",
        "ema.final_momentum=0.99", "train.batch_size_global=32", "train.log_every=10", "train.checkpoint_every=0",
        "train.knn_every=0", "train.progress=false", "compute.threads=1"])
    s = distill(cfg, mixture_loader(str(train_set), index_cache=False), tmp_path / "distill",
                teacher=tmp_path / "teacher", knn_data=knn).to_dict()
    assert s["teacher"]["heads"] == "checkpoint" and s["teacher_forwards"] == 80

    from defm_data.train.distill import KnnSets

    teacher_enc = load_encoder(tmp_path / "teacher")
    teacher_knn = KnnSets(knn, "defm", cfg["train"]).monitor(56)(teacher_enc, device=torch.device("cpu"))
    assert teacher_knn["knn_top1"] >= 90.0, teacher_knn  # the premise: the teacher knows the regime
    rows = {sid: (v["knn"][0]["knn_top1"], v["knn"][-1]["knn_top1"]) for sid, v in s["students"].items()}
    print("\nkNN top-1 (regime), random init -> distilled:", rows, "teacher:", teacher_knn["knn_top1"])
    for sid, (random_init, distilled) in rows.items():
        assert distilled >= random_init + 5.0, (sid, random_init, distilled)


# -- two processes (gloo DDP) ------------------------------------------------------------------------------------

DDP_CFG = ("dino.koleo_loss_weight=0", "train.batch_size_global=8", "optim.iterations=2", "train.checkpoint_every=0",
           "students=[{name: resnet18, width_mult: 0.25}, {name: vit_s14, embed_dim: 32, depth: 1, num_heads: 2}]")


def _ddp_worker(rank: int, world: int, data: str, out: str, port: int) -> None:
    import os

    torch.set_num_threads(1)
    os.environ.update({"RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": str(world),
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    s = distill(micro_cfg(*DDP_CFG, "compute.strategy=ddp"), mixture_loader(data, index_cache=False), out,
                teacher=micro_teacher()).to_dict()
    Path(out, f"rank{rank}.json").write_text(json.dumps({k: s[k] for k in ("world_size", "strategy", "students")}))


def test_two_process_ddp_equals_one_process_on_the_whole_batch(data, tmp_path):
    """Rank r reads every other sample, so the two ranks' batches together are the single process's batch; with
    KoLeo off (it is per rank by design) every loss is a batch mean and Sinkhorn-Knopp sums are all-reduced, so
    DDP must reproduce the single-process students up to float rounding."""
    import socket

    import torch.multiprocessing as mp

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    mp.spawn(_ddp_worker, args=(2, str(data), str(tmp_path / "ddp"), port), nprocs=2, join=True)
    r0, r1 = (json.loads((tmp_path / "ddp" / f"rank{r}.json").read_text()) for r in range(2))
    assert r0["world_size"] == 2 and r0["strategy"] == "ddp"
    assert r0["students"]["resnet18"]["last"]["loss"] == r1["students"]["resnet18"]["last"]["loss"]  # all-reduced
    single = distill(micro_cfg(*DDP_CFG), mixture_loader(str(data), index_cache=False), tmp_path / "one",
                     teacher=micro_teacher()).to_dict()
    for sid in ("resnet18", "vit_s14"):
        a = load_encoder(tmp_path / "ddp" / "export" / sid).model.state_dict()
        b = load_encoder(single["students"][sid]["export"]).model.state_dict()
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5, msg=f"{sid} {k}")


# -- the scaffold's reconciled behaviours, seen from distillation ------------------------------------------------

ONE_CNN = "students=[{name: resnet18, width_mult: 0.25}]"  # no stochastic depth: the steps draw no training RNG


def test_resume_after_a_world_size_change_keeps_the_data_position(data, tmp_path):
    """A checkpoint saved with another world size: the loader continues from rank 0's saved state (the data
    position is kept, a warning says the RNG streams restart), so a student that draws no training randomness
    ends exactly where the straight run ends."""
    build = mixture_loader(str(data), index_cache=False)
    straight = distill(micro_cfg(ONE_CNN), build, tmp_path / "straight", teacher=micro_teacher())
    distill(micro_cfg(ONE_CNN), build, tmp_path / "moved", teacher=micro_teacher(), max_steps=2)
    ck = find_latest(tmp_path / "moved")
    state = load_file(ck / TRAIN_FILE)
    state["world_size"] = 2  # as if two ranks had written it
    torch.save(state, ck / TRAIN_FILE)
    with pytest.warns(UserWarning, match="saved with world size 2, now 1: the loader continues from rank 0"):
        moved = distill(micro_cfg(ONE_CNN), build, tmp_path / "moved", teacher=micro_teacher())
    assert moved.start_iteration == 2 and moved.finished
    a, b = metrics(tmp_path / "straight"), metrics(tmp_path / "moved")
    assert [a[i]["resnet18/loss"] for i in (2, 3)] == [b[i]["resnet18/loss"] for i in (2, 3)]
    assert straight.students["resnet18"].last["loss"] == moved.students["resnet18"].last["loss"]


class _Unpicklable:
    pass


def test_a_loader_state_must_load_with_weights_only(tmp_path):
    """Checked before the checkpoint is written, for distillation as for pretraining."""

    class Loader(list):
        def state_dict(self):
            return {"position": _Unpicklable()}

        def load_state_dict(self, state):
            pass

    def build(cfg, rank, world):
        return Loader([_batch_for(cfg)])

    with pytest.raises(TypeError, match="weights_only checkpoint"):
        distill(micro_cfg(ONE_CNN, "optim.iterations=1", "optim.warmup_iters=0", "crops.n_local=0"), build,
                tmp_path, teacher=micro_teacher())


def test_typed_summary_and_the_printed_lines(run_a):
    from defm_data.cli.model_cmds import distill_summary_lines
    from defm_data.train.summary import DistillSummary, KnnResult, StudentSummary

    out, s = run_a
    assert set(s["students"]) == {"resnet18", "regnet_y_400mf", "efficientnet_b0", "vit_s14"}
    student = StudentSummary(name="resnet18", kind="cnn", params=1_234_567, global_size=32, local_size=32,
                             export="/x/export/resnet18",
                             knn=[KnnResult(0, 11.0, 50.0), KnnResult(4, 42.25, 91.5)])
    summary = DistillSummary(**{**{k: s[k] for k in ("out_dir", "start_iteration", "iteration", "total_iterations",
                                                      "finished", "steps", "seconds", "loop_seconds", "iters_per_s",
                                                      "checkpoint", "rank", "world_size", "strategy", "device",
                                                      "teacher_forwards", "plan")},
                                "teacher": s["teacher"], "students": {"resnet18": student}})
    lines = distill_summary_lines(summary)
    assert lines[0].split() == ["resnet18", "1.23", "M", "params", "kNN", "top-1", "42.2", "top-5", "91.5",
                                "export", "/x/export/resnet18"]
    assert lines[-1].startswith("4/4 iterations") and lines[-1].endswith("teacher forwards 4")
