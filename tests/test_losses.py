"""Each loss and Sinkhorn-Knopp against a direct (float64, loop) implementation of its definition."""
from __future__ import annotations

import math
import tempfile

import pytest
import torch
import torch.multiprocessing as mp

from defm_data.loss import DINOLoss, TeacherCentering, iBOTPatchLoss, koleo_loss, sinkhorn_knopp
from defm_data.train.config import load_config
from defm_data.train.meta_arch import SSLMetaArch, synthetic_batch

torch.set_num_threads(1)


# -- direct definitions (written from the papers' formulas, deliberately loop-based) ---------------------------

def direct_sinkhorn(logits: torch.Tensor, temp: float, iters: int) -> torch.Tensor:
    t = logits.double().tolist()
    b, k = len(t), len(t[0])
    q = [[math.exp(t[i][j] / temp) for i in range(b)] for j in range(k)]  # K x B
    s = sum(map(sum, q))
    q = [[v / s for v in row] for row in q]
    for _ in range(iters):
        for j in range(k):  # every prototype gets total mass 1/K
            r = sum(q[j])
            q[j] = [v / r / k for v in q[j]]
        for i in range(b):  # every sample gets total mass 1/B
            c = sum(q[j][i] for j in range(k))
            for j in range(k):
                q[j][i] = q[j][i] / c / b
    return torch.tensor([[q[j][i] * b for j in range(k)] for i in range(b)], dtype=torch.float64)


def direct_ce(s_row: list[float], t_row: list[float], tau: float) -> float:
    z = [v / tau for v in s_row]
    m = max(z)
    lse = m + math.log(sum(math.exp(v - m) for v in z))
    return -sum(tk * (zk - lse) for tk, zk in zip(t_row, z))


def direct_mean_ce(s: torch.Tensor, t: torch.Tensor, tau: float) -> float:
    s, t = s.double().tolist(), t.double().tolist()
    return sum(direct_ce(a, b, tau) for a, b in zip(s, t)) / len(s)


def direct_koleo(x: torch.Tensor, eps: float = 1e-8) -> float:
    v = [[c / math.sqrt(sum(d * d for d in row)) for c in row] for row in x.double().tolist()]
    total = 0.0
    for i, a in enumerate(v):
        dmin = min(math.sqrt(sum((p - q) ** 2 for p, q in zip(a, b))) for j, b in enumerate(v) if j != i)
        total += math.log(dmin + eps)
    return -total / len(v)


# -- Sinkhorn-Knopp ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("b,k,temp", [(6, 5, 0.1), (4, 9, 0.04), (12, 3, 0.07)])
def test_sinkhorn_matches_definition(b, k, temp):
    g = torch.Generator().manual_seed(b * k)
    logits = torch.rand(b, k, generator=g) * 2 - 1  # cosines, like the head's output
    got = sinkhorn_knopp(logits, temp, n_iterations=3)
    want = direct_sinkhorn(logits, temp, 3)
    assert got.dtype == torch.float32 and got.shape == (b, k)
    assert torch.allclose(got.double(), want, rtol=1e-4, atol=1e-7)
    assert torch.allclose(got.sum(dim=1), torch.ones(b), atol=1e-5)  # each row is a distribution


def test_sinkhorn_balances_prototypes_and_is_shift_invariant():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(64, 8, generator=g)
    q = sinkhorn_knopp(logits, 0.5, n_iterations=50)
    assert torch.allclose(q.sum(dim=0), torch.full((8,), 64 / 8), rtol=1e-3)
    assert torch.allclose(sinkhorn_knopp(logits + 3.0, 0.1), sinkhorn_knopp(logits, 0.1), atol=1e-6)
    big = torch.tensor([[4.0, -4.0], [3.0, 0.0]])  # exp(4 / 0.04) overflows fp32 without the shift
    assert torch.isfinite(sinkhorn_knopp(big, 0.04)).all()


def test_sinkhorn_n_samples_is_the_b_of_the_definition():
    logits = torch.rand(5, 4, generator=torch.Generator().manual_seed(3))
    got = sinkhorn_knopp(logits, 0.1, n_samples=5)
    assert torch.allclose(got, sinkhorn_knopp(logits, 0.1), atol=0)


def _sk_worker(rank: int, world: int, init: str, logits: torch.Tensor, counts: list[int], out: str) -> None:
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    start = sum(counts[:rank])
    mine = logits[start:start + counts[rank]]
    n = torch.tensor([float(mine.shape[0])])
    dist.all_reduce(n)
    q = sinkhorn_knopp(mine, 0.07, n_samples=n)  # unequal row counts per rank, like iBOT's masked patches
    c = TeacherCentering(logits.shape[1], mode="centering", center_momentum=0.9)
    c.update_center(mine.float(), n_samples=n)
    torch.save({"q": q, "center": c.center}, f"{out}/r{rank}.pt")
    dist.destroy_process_group()


def test_sinkhorn_and_center_all_reduce_across_two_ranks():
    logits = torch.rand(11, 6, generator=torch.Generator().manual_seed(5)) * 2 - 1
    counts = [7, 4]
    with tempfile.TemporaryDirectory() as d:
        mp.spawn(_sk_worker, args=(2, f"file://{d}/init", logits, counts, d), nprocs=2, join=True)
        parts = [torch.load(f"{d}/r{r}.pt", weights_only=True) for r in range(2)]
    joint = torch.cat([p["q"] for p in parts])
    assert torch.allclose(joint, sinkhorn_knopp(logits, 0.07), atol=1e-6)
    want_center = 0.1 * logits.double().mean(dim=0)
    for p in parts:
        assert torch.allclose(p["center"].double()[0], want_center, atol=1e-6)


# -- DINO / iBOT / KoLeo -------------------------------------------------------------------------------------

def test_dino_loss_matches_definition():
    g = torch.Generator().manual_seed(1)
    students = [torch.randn(5, 7, generator=g) for _ in range(3)]
    teachers = [torch.softmax(torch.randn(5, 7, generator=g), -1) for _ in range(3)]
    loss = DINOLoss(student_temp=0.1)
    want_all = sum(direct_mean_ce(s, t, 0.1) for s in students for t in teachers)
    assert math.isclose(float(loss(students, teachers)), want_all, rel_tol=1e-5)
    want_skip = sum(direct_mean_ce(s, t, 0.1) for i, s in enumerate(students) for j, t in enumerate(teachers) if i != j)
    assert math.isclose(float(loss(students, teachers, skip_same_crop=True)), want_skip, rel_tol=1e-5)


def test_global_loss_equals_dinov2_swap_times_two():
    """Σ_{i≠j} CE(s_i, t_j) for 2 crops == DINOv2's mean over 2B rows of CE(s, swap(t)) × 2."""
    g = torch.Generator().manual_seed(2)
    s = torch.randn(8, 6, generator=g)  # 2 crops x B=4, crop-major
    t = torch.softmax(torch.randn(8, 6, generator=g) / 0.07, -1)
    swapped = torch.cat([t[4:], t[:4]])
    dinov2 = direct_mean_ce(s, swapped, 0.1) * 2
    ours = float(DINOLoss(0.1)(list(s.chunk(2)), list(t.chunk(2)), skip_same_crop=True))
    assert math.isclose(ours, dinov2, rel_tol=1e-5)


def test_ibot_loss_matches_definition():
    g = torch.Generator().manual_seed(3)
    masks = torch.zeros(4, 6, dtype=torch.bool)  # 4 images (one unmasked), 6 patches
    masks[0, [0, 2]] = True
    masks[2, [1, 3, 4]] = True
    masks[3, 5] = True
    m = int(masks.sum())
    s = torch.randn(m, 5, generator=g)
    t = torch.softmax(torch.randn(m, 5, generator=g), -1)
    weight = (1 / masks.sum(-1).clamp(min=1)).unsqueeze(-1).expand_as(masks)[masks]
    got = float(iBOTPatchLoss(0.1)(s, t, weight, n_images=4))
    # definition: per masked image, mean CE over its masked patches; summed; divided by all images
    rows = masks.flatten().nonzero().flatten().tolist()
    per_image: dict[int, list[float]] = {}
    for r, (si, ti) in enumerate(zip(s.double().tolist(), t.double().tolist())):
        per_image.setdefault(rows[r] // 6, []).append(direct_ce(si, ti, 0.1))
    want = sum(sum(v) / len(v) for v in per_image.values()) / 4
    assert math.isclose(got, want, rel_tol=1e-5)


@pytest.mark.parametrize("n,d", [(7, 4), (16, 3)])
def test_koleo_matches_definition(n, d):
    x = torch.randn(n, d, generator=torch.Generator().manual_seed(n)) * 3
    assert math.isclose(float(koleo_loss(x)), direct_koleo(x), rel_tol=1e-4)


def test_koleo_is_fp32_under_autocast_and_finite_for_duplicates():
    x = torch.randn(6, 8, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = koleo_loss(x)
    assert y.dtype == torch.float32
    dup = torch.cat([x[:3], x[:3]]).detach().requires_grad_(True)
    koleo_loss(dup).backward()
    assert torch.isfinite(dup.grad).all()


def test_softmax_centering_definition():
    c = TeacherCentering(4, mode="centering", center_momentum=0.9)
    t1 = torch.randn(5, 4)
    p1 = c(t1, 0.04)
    assert torch.allclose(p1, torch.softmax(t1 / 0.04, -1))  # centre starts at zero
    assert torch.allclose(c.center[0], 0.1 * t1.mean(0), atol=1e-7)
    t2 = torch.randn(3, 4)
    p2 = c(t2, 0.07)
    assert torch.allclose(p2, torch.softmax((t2 - 0.1 * t1.mean(0)) / 0.07, -1), atol=1e-6)
    assert torch.allclose(c.center[0], 0.9 * 0.1 * t1.mean(0) + 0.1 * t2.mean(0), atol=1e-7)


# -- the meta-architecture's assembly: pairs, the 1/18 normalisation, KoLeo on the backbone cls ----------------

def micro_cfg(*extra: str):
    return load_config("tiny", ["student.embed_dim=32", "student.depth=1", "student.num_heads=2",
                                "crops.global_size=28", "crops.local_size=14", "crops.n_local=8",
                                "dino.head_n_prototypes=16", "dino.head_hidden_dim=16", "dino.head_bottleneck_dim=8",
                                "ibot.head_n_prototypes=12", "ibot.head_hidden_dim=16", "ibot.head_bottleneck_dim=8",
                                "student.drop_path=0.0", *extra])


@pytest.mark.parametrize("centering", ["sinkhorn_knopp", "centering"])
def test_meta_arch_loss_assembly(centering):
    cfg = micro_cfg(f"centering={centering}")
    torch.manual_seed(0)
    meta = SSLMetaArch(cfg)
    with torch.no_grad():  # a teacher that differs from the student, and cls embeddings that are not collapsed
        for p in meta.teacher.parameters():
            p.add_(0.05 * torch.randn_like(p))
        meta.student.backbone.cls_token.normal_()
        for blk in meta.student.backbone.blocks:
            blk.ls1.gamma.fill_(1.0)
            blk.ls2.gamma.fill_(1.0)
    batch = synthetic_batch(cfg, 3, generator=torch.Generator().manual_seed(1))
    b = meta._to_device(batch)
    got = {k: v.detach() for k, v in meta.losses(b, teacher_temp=0.05).items()}

    # the same quantities computed by hand from the parts
    with torch.no_grad():
        t = meta.teacher(batch["global_crops"], mask_indices=batch["mask_indices"])
        s = meta.student(batch["global_crops"], batch["local_crops"], batch["masks"], batch["mask_indices"])
    if centering == "sinkhorn_knopp":
        t_cls = direct_sinkhorn(t["global_cls_logits"], 0.05, 3)
        t_patch = direct_sinkhorn(t["masked_patch_logits"], 0.05, 3)
    else:  # the centre was zero before this step
        t_cls = torch.softmax(t["global_cls_logits"].double() / 0.05, -1)
        t_patch = torch.softmax(t["masked_patch_logits"].double() / 0.05, -1)
    B = 3
    tg = [t_cls[:B], t_cls[B:]]
    sg = [s["global_cls_logits"][:B], s["global_cls_logits"][B:]]
    sl = [s["local_cls_logits"][i * B:(i + 1) * B] for i in range(8)]
    n_terms = 8 * 2 + 2 * 1
    assert n_terms == 18
    local = sum(direct_mean_ce(a, c, 0.1) for a in sl for c in tg) / n_terms
    glob = (direct_mean_ce(sg[0], tg[1], 0.1) + direct_mean_ce(sg[1], tg[0], 0.1)) / n_terms
    w_koleo = float(cfg["dino"]["koleo_loss_weight"])
    assert w_koleo > 0
    koleo = w_koleo * (direct_koleo(s["global_cls"][:B]) + direct_koleo(s["global_cls"][B:]))
    w = batch["masks_weight"].double().tolist()
    ibot = sum(wi * direct_ce(a, c, 0.1) for wi, a, c in zip(w, s["masked_patch_logits"].double().tolist(),
                                                              t_patch.tolist())) / (2 * B)
    assert math.isclose(float(got["dino_local_crops_loss"]), local, rel_tol=1e-4)
    assert math.isclose(float(got["dino_global_crops_loss"]), glob, rel_tol=1e-4)
    assert math.isclose(float(got["koleo_loss"]), koleo, rel_tol=1e-4)
    assert math.isclose(float(got["ibot_loss"]), ibot, rel_tol=1e-4)
    assert math.isclose(float(got["loss"]), local + glob + koleo + ibot, rel_tol=1e-4)


def test_batch_contract_errors():
    cfg = micro_cfg()
    meta = SSLMetaArch(cfg)
    batch = synthetic_batch(cfg, 2, generator=torch.Generator().manual_seed(0))
    bad = dict(batch, n_masked_patches=batch["n_masked_patches"] + 1)
    with pytest.raises(ValueError, match="n_masked_patches"):
        meta.forward_backward(bad, 0.04)
    with pytest.raises(KeyError, match="masks_weight"):
        meta.forward_backward({k: v for k, v in batch.items() if k != "masks_weight"}, 0.04)
