"""Trainer: EMA and masking mechanics, exact resume, checkpoints (weights_only), export, kNN, 2-process runs."""
from __future__ import annotations

import importlib.util
import json
import math
import tempfile
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

from defm_data.train.checkpoint import (CKPT_DIR, LATEST, TRAIN_FILE, find_latest, load_exported_backbone,
                                        rank_file)
from defm_data.train.config import load_config
from defm_data.train.knn_monitor import weighted_knn
from defm_data.train.meta_arch import SSLMetaArch, finalize_masks, synthetic_batch
from defm_data.train.trainer import train

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]

MICRO = ["student.embed_dim=32", "student.depth=2", "student.num_heads=2", "student.drop_path=0.1",
         "crops.global_size=28", "crops.local_size=14", "crops.n_local=2",
         "dino.head_n_prototypes=32", "dino.head_hidden_dim=32", "dino.head_bottleneck_dim=16",
         "ibot.head_n_prototypes=24", "ibot.head_hidden_dim=32", "ibot.head_bottleneck_dim=16",
         "optim.iterations=6", "optim.warmup_iters=2", "optim.freeze_last_layer_iters=2",
         "teacher.warmup_teacher_temp_iters=3", "train.batch_size_global=4", "train.log_every=1",
         "train.checkpoint_every=3", "train.knn_every=0", "train.progress=false", "compute.threads=1"]


def micro(*extra: str) -> dict:
    return load_config("tiny", [*MICRO, *extra])


class CountingLoader:
    """Batch i of a rank is a pure function of (rank, i); its state is the next i."""

    def __init__(self, cfg: dict, rank: int, world: int):
        self.cfg, self.rank, self.i = cfg, rank, 0
        self.batch = int(cfg["train"]["batch_size_global"]) // world

    def __iter__(self):
        while True:
            g = torch.Generator().manual_seed(1000 * self.rank + self.i)
            self.i += 1
            yield synthetic_batch(self.cfg, self.batch, generator=g)

    def state_dict(self) -> dict:
        return {"next": self.i}

    def load_state_dict(self, state: dict) -> None:
        self.i = int(state["next"])


def stateful_loader(cfg, rank, world):
    loader = CountingLoader(cfg, rank, world)
    return loader, loader


def plain_loader(cfg, rank, world):
    """A finite list without a state object: the trainer replays it on resume."""
    b = int(cfg["train"]["batch_size_global"]) // world
    return [synthetic_batch(cfg, b, generator=torch.Generator().manual_seed(7 + i)) for i in range(4)]


def read_metrics(run: Path) -> dict[int, dict]:
    recs = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines() if ln.strip()]
    return {r["iter"]: r for r in recs if "loss" in r}


LOSS_KEYS = ("loss", "dino_local_crops_loss", "dino_global_crops_loss", "koleo_loss", "ibot_loss",
             "grad_norm_backbone", "lr", "wd", "momentum", "teacher_temp")


# -- mechanics ---------------------------------------------------------------------------------------------------

def test_ema_update_and_teacher_has_no_grad():
    cfg = micro()
    torch.manual_seed(0)
    meta = SSLMetaArch(cfg)
    assert all(not p.requires_grad for p in meta.teacher.parameters())
    t_sd, s_sd = meta.teacher.state_dict(), meta.student.state_dict()
    assert t_sd.keys() == s_sd.keys() and all(torch.equal(t_sd[k], s_sd[k]) for k in t_sd)
    with torch.no_grad():
        for p in meta.student.parameters():
            if p.requires_grad:
                p.add_(torch.randn_like(p))
    before_t = {k: v.clone() for k, v in meta.teacher.state_dict().items()}
    student = {n: p.detach().clone() for n, p in meta.student.named_parameters()}
    meta.update_teacher(0.9)
    for n, p in meta.teacher.named_parameters():
        if n.endswith("parametrizations.weight.original0"):
            assert torch.equal(p, torch.ones_like(p))  # the fixed g stays exactly 1
        else:
            assert torch.allclose(p, 0.9 * before_t[n] + 0.1 * student[n], atol=1e-6), n
    batch = synthetic_batch(cfg, 2, generator=torch.Generator().manual_seed(0))
    meta.forward_backward(batch, 0.04)
    assert all(p.grad is None for p in meta.teacher.parameters())
    assert meta.student.backbone.mask_token.grad is not None  # the masked student view uses the mask token


def test_masks_reach_student_only():
    cfg = micro("student.drop_path=0.0")
    torch.manual_seed(0)
    meta = SSLMetaArch(cfg)
    with torch.no_grad():
        meta.student.backbone.mask_token.normal_()
        meta.teacher.backbone.mask_token.copy_(meta.student.backbone.mask_token)
    batch = synthetic_batch(cfg, 2, generator=torch.Generator().manual_seed(0))
    none = dict(batch, **finalize_masks(torch.zeros_like(batch["masks"])))
    b1, b0 = meta._to_device(batch), meta._to_device(none)
    with torch.no_grad():
        s1 = meta.student(b1["global_crops"], None, b1["masks"], b1["mask_indices"])
        s0 = meta.student(b0["global_crops"], None, b0["masks"], b0["mask_indices"])
        t1 = meta.teacher(b1["global_crops"], mask_indices=b1["mask_indices"])
        t_plain = meta.teacher(b1["global_crops"])
    masked_rows = batch["masks"].any(-1)
    assert not torch.allclose(s1["global_cls"][masked_rows], s0["global_cls"][masked_rows])
    assert torch.allclose(s1["global_cls"][~masked_rows], s0["global_cls"][~masked_rows], atol=1e-6)
    assert torch.equal(t1["global_cls_logits"], t_plain["global_cls_logits"])  # the teacher is never masked
    assert t1["masked_patch_logits"].shape[0] == batch["n_masked_patches"]


def test_last_layer_frozen_at_start():
    cfg = micro("optim.iterations=3", "optim.freeze_last_layer_iters=2", "optim.warmup_iters=0")
    with tempfile.TemporaryDirectory() as d:
        run = Path(d)
        train(cfg, stateful_loader, run, max_steps=2)
        sd = torch.load(find_latest(run) / TRAIN_FILE, weights_only=True)
        torch.manual_seed(cfg["train"]["seed"])
        init = SSLMetaArch(cfg)  # the trainer's seed, the trainer's initialisation
        v = "dino_head.last_layer.parametrizations.weight.original1"
        assert torch.equal(sd["student"][v], dict(init.student.named_parameters())[v].detach())
        assert not torch.equal(sd["student"]["dino_head.mlp.0.weight"], init.student.dino_head.mlp[0].weight.detach())
        train(cfg, stateful_loader, run)
        sd = torch.load(find_latest(run) / TRAIN_FILE, weights_only=True)
        assert not torch.equal(sd["student"][v], dict(init.student.named_parameters())[v].detach())


# -- exact resume, checkpoints, export ---------------------------------------------------------------------------

@pytest.mark.parametrize("centering,build", [("sinkhorn_knopp", stateful_loader), ("centering", plain_loader)])
def test_exact_resume(tmp_path, centering, build):
    cfg = micro(f"centering={centering}")
    full, part = tmp_path / "full", tmp_path / "part"
    a = train(cfg, build, full, digest=True).to_dict()
    s1 = train(cfg, build, part, max_steps=4, digest=True).to_dict()  # stopped mid-way (checkpoint at 3, then 4)
    assert s1["iteration"] == 4 and not s1["finished"]
    (part / CKPT_DIR / "ckpt-00000004").rename(part / "stale")  # resume from the interval checkpoint at 3
    (part / CKPT_DIR / LATEST).write_text("ckpt-00000003\n")
    b = train(cfg, build, part, digest=True).to_dict()
    assert b["start_iteration"] == 3 and b["finished"]
    ma, mb = read_metrics(full), read_metrics(part)
    assert sorted(ma) == sorted(mb) == list(range(6))
    for it in range(6):
        for k in LOSS_KEYS:
            assert ma[it][k] == mb[it][k], (it, k)  # bit-identical, not approximately equal
    assert a["teacher_sha256"] == b["teacher_sha256"]
    assert all(math.isfinite(ma[i]["loss"]) for i in ma)


def test_checkpoint_contents_weights_only_and_export(tmp_path):
    cfg = micro("train.keep_checkpoints=1")
    s = train(cfg, stateful_loader, tmp_path).to_dict()
    ck = find_latest(tmp_path)
    assert ck.name == "ckpt-00000006" and Path(s["checkpoint"]) == ck
    assert [p.name for p in (tmp_path / CKPT_DIR).glob("ckpt-*")] == ["ckpt-00000006"]  # pruned to 1
    state = torch.load(ck / TRAIN_FILE, weights_only=True)
    assert state["iteration"] == 6
    assert {"student", "teacher", "optimizer", "scaler", "centering", "config", "world_size"} <= set(state)
    assert "backbone.blocks.1.attn.qkv.weight" in state["student"]
    rank0 = torch.load(ck / rank_file(0), weights_only=True)
    assert rank0["loader"] == {"next": 6} and rank0["batches_consumed"] == 6
    assert set(rank0["rng"]) >= {"torch", "numpy", "python"}

    model = load_exported_backbone(tmp_path / "export")
    meta = json.loads((tmp_path / "export" / "teacher_backbone.json").read_text())
    assert meta["iteration"] == 6 and meta["finished"] and meta["model"]["embed_dim"] == 32
    teacher_bb = {k[len("backbone."):]: v for k, v in state["teacher"].items() if k.startswith("backbone.")}
    assert set(model.state_dict()) == set(teacher_bb)
    assert all(torch.equal(model.state_dict()[k], v) for k, v in teacher_bb.items())
    x = torch.randn(2, 3, 28, 28)
    assert model(x).shape == (2, 32)
    assert (tmp_path / "config.yaml").is_file()


def test_resume_false_starts_over_and_finished_run_is_a_noop(tmp_path):
    cfg = micro("optim.iterations=2", "optim.warmup_iters=1", "optim.freeze_last_layer_iters=0")
    train(cfg, stateful_loader, tmp_path)
    again = train(cfg, stateful_loader, tmp_path).to_dict()
    assert again["steps"] == 0 and again["iteration"] == 2
    fresh = train(cfg, stateful_loader, tmp_path, resume=False).to_dict()
    assert fresh["start_iteration"] == 0 and fresh["steps"] == 2


class _Opaque:
    pass


def test_loader_state_must_be_weights_only_loadable(tmp_path):
    class BadState(CountingLoader):
        def state_dict(self) -> dict:
            return {"next": self.i, "rng": _Opaque()}  # an object weights_only=True cannot read back

    def build(cfg, rank, world):
        return BadState(cfg, rank, world), None

    cfg = micro("optim.iterations=2", "optim.warmup_iters=1", "optim.freeze_last_layer_iters=0")
    with pytest.raises(TypeError, match="weights_only"):
        train(cfg, build, tmp_path)
    assert find_latest(tmp_path) is None  # nothing unreadable was written


def test_bf16_autocast_step_is_finite(tmp_path):
    cfg = micro("compute.precision=bf16", "optim.iterations=2", "optim.warmup_iters=1",
                "optim.freeze_last_layer_iters=0")
    s = train(cfg, stateful_loader, tmp_path).to_dict()
    assert math.isfinite(s["last"]["loss"])


def test_collated_depth_batch_trains():
    """A batch from the real pipeline pieces (synthetic depth → multi-crop → collate) goes through a step."""
    np = pytest.importorskip("numpy")
    collate = pytest.importorskip("defm_data.data.collate")
    multicrop = pytest.importorskip("defm_data.data.multicrop")
    from defm_data.convert.sources.synth import render
    from defm_data.data.transforms import Log1p3Transform

    cfg = micro("crops.global_size=56", "student.drop_path=0.0")
    mc = multicrop.DepthMultiCrop(global_size=56, local_size=14, n_global=2, n_local=2,
                                  transform=Log1p3Transform("defm"))
    col = collate.CropCollator(patch_size=14, global_size=56, local_size=14, seed=0)
    rng = np.random.default_rng(0)
    samples = [{"crops": mc(render(0, "rooms", i, width=80, height=64).depth, rng), "label": i % 3,
                "source": "synthetic", "key": f"{i:04d}"} for i in range(4)]
    batch = col(samples)
    torch.manual_seed(0)
    meta = SSLMetaArch(cfg)
    out = meta.forward_backward(batch, 0.04)
    assert all(math.isfinite(float(v)) for v in out.values())
    assert float(out["ibot_loss"]) > 0 and batch["n_masked_patches"] > 0
    assert meta.student.backbone.blocks[0].attn.qkv.weight.grad is not None


# -- kNN -----------------------------------------------------------------------------------------------------------

def direct_weighted_knn(train_f, train_y, val_f, val_y, k, T, C):
    tr = torch.nn.functional.normalize(train_f.double(), dim=1)
    va = torch.nn.functional.normalize(val_f.double(), dim=1)
    top1 = top5 = 0
    for q, y in zip(va, val_y.tolist()):
        sims = [(float(q @ t), i) for i, t in enumerate(tr)]
        sims.sort(key=lambda s: -s[0])
        score = [0.0] * C
        for s, i in sims[:k]:
            score[int(train_y[i])] += math.exp(s / T)
        order = sorted(range(C), key=lambda c: -score[c])
        top1 += order[0] == y
        top5 += y in order[:5]
    return 100 * top1 / len(val_y), 100 * top5 / len(val_y)


def test_weighted_knn_matches_definition():
    g = torch.Generator().manual_seed(0)
    C = 7
    centers = torch.randn(C, 8, generator=g)
    tr_y = torch.randint(0, C, (60,), generator=g)
    va_y = torch.randint(0, C, (25,), generator=g)
    tr = centers[tr_y] + 0.8 * torch.randn(60, 8, generator=g)
    va = centers[va_y] + 0.8 * torch.randn(25, 8, generator=g)
    got = weighted_knn(tr, tr_y, va, va_y, k=10, T=0.07, num_classes=C, chunk=7)
    want = direct_weighted_knn(tr, tr_y, va, va_y, 10, 0.07, C)
    assert (got["top1"], got["top5"]) == pytest.approx(want)
    assert 0 < got["top1"] <= got["top5"] <= 100


def test_knn_monitor_logs(tmp_path):
    cfg = micro("optim.iterations=2", "optim.warmup_iters=1", "optim.freeze_last_layer_iters=0", "train.knn_every=1")
    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(20, 3, 28, 28, generator=g), torch.arange(20) % 4
    s = train(cfg, stateful_loader, tmp_path,
              knn_data={"train": (x, y), "val": [(x[:8], y[:8]), (x[8:], y[8:])]}).to_dict()
    assert [r["iter"] for r in s["knn"]] == [0, 1, 2]
    recs = [json.loads(ln) for ln in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    knn = [r for r in recs if "knn_top1" in r]
    assert len(knn) == 3 and all(0 <= r["knn_top1"] <= r["knn_top5"] <= 100 for r in knn)
    # the last evaluation is the exported teacher's weighted kNN (k=20, T=0.07) on these sets
    model = load_exported_backbone(tmp_path / "export")
    with torch.no_grad():
        f = model(x)
    want = weighted_knn(f, y, f, y, k=20, T=0.07)
    assert (knn[-1]["knn_top1"], knn[-1]["knn_top5"]) == (want["top1"], want["top5"])


# -- two processes (gloo) ----------------------------------------------------------------------------------------

STRATEGIES = ("ddp", "fsdp")


def _dist_worker(rank: int, world: int, init: str, out: str, port: int) -> None:
    """DDP the torchrun way (RANK / WORLD_SIZE / MASTER_* in the environment: the trainer creates and destroys
    the gloo group), then FSDP inside a process group the caller created (file:// rendezvous)."""
    import os

    import torch.distributed as dist

    torch.set_num_threads(1)
    x = torch.randn(12, 3, 28, 28, generator=torch.Generator().manual_seed(0))
    knn = {"train": (x, torch.arange(12) % 3), "val": (x[:6], torch.arange(6) % 3)}

    def run(strategy: str) -> None:
        cfg = micro(f"compute.strategy={strategy}", "optim.iterations=3", "train.checkpoint_every=2")
        s = train(cfg, stateful_loader, Path(out) / strategy, digest=True, knn_data=knn).to_dict()
        Path(out, f"{strategy}{rank}.json").write_text(json.dumps(s))

    os.environ.update({"RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": str(world),
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    run("ddp")
    assert not dist.is_initialized()  # the trainer owned that group and destroyed it
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    try:
        run("fsdp")
        assert dist.is_initialized()  # not the trainer's group: left alone
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_two_process_gloo_runs_ddp_and_fsdp():
    with tempfile.TemporaryDirectory() as d:
        mp.spawn(_dist_worker, args=(2, f"file://{d}/init", d, _free_port()), nprocs=2, join=True)
        single = train(micro("optim.iterations=3"), stateful_loader, Path(d) / "single",
                       digest=True).to_dict()
        for strategy in STRATEGIES:
            s0, s1 = (json.loads(Path(d, f"{strategy}{r}.json").read_text()) for r in range(2))
            assert s0["world_size"] == s1["world_size"] == 2 and s0["strategy"] == strategy
            assert s0["finished"] and s1["finished"]
            assert s0["teacher_sha256"] == s1["teacher_sha256"], strategy  # identical teachers on both ranks
            assert s0["last"]["loss"] == s1["last"]["loss"]  # logged losses are the all-reduced mean
            assert [r["iter"] for r in s0["knn"]] == [0, 3] and s1["knn"] == []  # rank 0 reports
            ck = find_latest(Path(d) / strategy)
            r0, r1 = (torch.load(ck / rank_file(r), weights_only=True) for r in range(2))
            assert r0["loader"] == r1["loader"] == {"next": 3}
            assert not torch.equal(r0["rng"]["torch"], r1["rng"]["torch"])  # per-rank drop-path streams
            # one process on rank 0's data alone ends elsewhere: the ranks really averaged their gradients
            assert s0["teacher_sha256"] != single["teacher_sha256"]
        # FSDP and DDP compute the same step (up to reduction order)
        ddp, fsdp = (json.loads(Path(d, f"{s}0.json").read_text())["last"] for s in STRATEGIES)
        assert ddp["loss"] == pytest.approx(fsdp["loss"], rel=1e-4)


# -- the GPU benchmark's CPU smoke path -----------------------------------------------------------------------------

def test_bench_train_gpu_smoke(capsys):
    spec = importlib.util.spec_from_file_location("bench_train_gpu", ROOT / "benchmarks" / "bench_train_gpu.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--smoke"]) == 0
    assert "smoke (cpu, tiny)" in capsys.readouterr().out
    assert mod.peak_flops("NVIDIA H100 PCIe") == 756e12 and mod.peak_flops("NVIDIA H100 80GB HBM3") == 989e12
