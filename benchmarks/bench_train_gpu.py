"""Training-step throughput and MFU of the self-distillation step (vits14, vitl14) on one GPU.

    python benchmarks/bench_train_gpu.py                       # vits14 + vitl14, bf16, synthetic batches
    python benchmarks/bench_train_gpu.py --models vitl14 --batch 16 --steps 20
    python benchmarks/bench_train_gpu.py --smoke               # tiny model, 2 steps, runs on the CPU

A step is the full trainer step: teacher forward, student forward on 2 global + n local crops, DINO + iBOT +
KoLeo losses with Sinkhorn-Knopp, backward, per-part clipping, AdamW, EMA. Inputs are random tensors already on
the device, so the figure is the model's, not the loader's. FLOPs are counted analytically (matmuls and attention,
×3 for the student's forward + backward, ×1 for the teacher); MFU = achieved FLOP/s ÷ the GPU's dense bf16 peak.
If a batch does not fit, it is halved until it does (the printed batch is the one measured).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from defm_data.models.vit import swiglu_hidden_dim  # noqa: E402
from defm_data.train.config import load_config  # noqa: E402
from defm_data.train.meta_arch import SSLMetaArch, backbone_config, synthetic_batch  # noqa: E402
from defm_data.train.param_groups import apply_schedules, param_groups  # noqa: E402

#: dense bf16 peak (no sparsity), FLOP/s
PEAKS = {"H200": 989e12, "H100 PCIe": 756e12, "H100": 989e12, "A100": 312e12, "L40S": 362e12, "A10G": 125e12}


def peak_flops(name: str) -> float | None:
    for key, v in PEAKS.items():  # longest keys first where they overlap ("H100 PCIe" before "H100")
        if key in name:
            return v
    return None


def _head_flops(cfg_head: dict[str, Any], d: int) -> int:
    keys = ("head_hidden_dim", "head_bottleneck_dim", "head_n_prototypes", "head_nlayers")
    h, bn, k, n = (int(cfg_head[x]) for x in keys)
    mats = d * h + (n - 2) * h * h + h * bn if n > 1 else d * bn
    return 2 * (mats + bn * k)


def step_flops(cfg: dict[str, Any], batch: int, n_masked: int) -> float:
    """Analytic FLOPs of one training step (per GPU) for ``batch`` images."""
    v = backbone_config(cfg)
    d, depth, p = v.embed_dim, v.depth, v.patch_size
    ffn = 3 * d * swiglu_hidden_dim(d, v.mlp_ratio) if v.ffn == "swiglu" else 2 * d * int(d * v.mlp_ratio)
    per_token = 2 * depth * (4 * d * d + ffn)  # qkv + proj + FFN weights, 2 FLOPs per MAC

    def tower(n_img: int, size: int) -> float:
        n = (size // p) ** 2 + 1 + v.n_registers
        attn = 2 * depth * 2 * n * n * d  # QKᵀ and AV
        embed = 2 * (size // p) ** 2 * 3 * p * p * d
        return n_img * (n * per_token + attn + embed)

    c = cfg["crops"]
    ng, nl = int(c["n_global"]), int(c["n_local"])
    student = tower(ng * batch, int(c["global_size"])) + tower(nl * batch, int(c["local_size"]))
    teacher = tower(ng * batch, int(c["global_size"]))
    dino = _head_flops(cfg["dino"], d)
    ibot = _head_flops(cfg["ibot"] if cfg["ibot"]["separate_head"] else cfg["dino"], d)
    s_heads = (ng + nl) * batch * dino + n_masked * ibot
    t_heads = ng * batch * dino + n_masked * ibot
    return 3 * (student + s_heads) + teacher + t_heads


def bench_one(name: str, overrides: list[str], batch: int, steps: int, warmup: int, device: torch.device,
              precision: str) -> dict[str, Any]:
    cfg = load_config(name, [f"compute.precision={precision}", "compute.strategy=none", *overrides])
    torch.manual_seed(0)
    meta = SSLMetaArch(cfg, device)
    groups = param_groups(meta.named_trainable(), num_layers=len(meta.student.backbone.blocks),
                          layerwise_decay=float(cfg["optim"]["layerwise_decay"]),
                          patch_embed_lr_mult=float(cfg["optim"]["patch_embed_lr_mult"]))
    opt = torch.optim.AdamW(groups, lr=0.0, betas=(0.9, 0.999))
    apply_schedules(opt, 1e-4, 0.04, 1e-4)
    scaler = torch.amp.GradScaler(device.type) if precision == "fp16" else None
    b = synthetic_batch(cfg, batch, generator=torch.Generator().manual_seed(0))
    b = {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in b.items()}

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        meta.forward_backward(b, 0.07, scaler)
        if scaler is not None:
            scaler.unscale_(opt)
        meta.clip_gradients(3.0)
        if scaler is not None:
            scaler.step(opt)
            scaler.update()
        else:
            opt.step()
        meta.update_teacher(0.994)

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize()

    for _ in range(warmup):
        step()
    sync()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    sync()
    dt = (time.perf_counter() - t0) / steps
    flops = step_flops(cfg, batch, int(b["n_masked_patches"]))
    mem = torch.cuda.max_memory_allocated() / 2**30 if device.type == "cuda" else float("nan")
    return {"model": name, "batch": batch, "s_per_step": dt, "samples_per_s": batch / dt, "tflops": flops / dt / 1e12,
            "step_tflop": flops / 1e12, "peak_mem_gib": mem}


def run(name: str, overrides: list[str], batch: int, args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    while True:
        try:
            return bench_one(name, overrides, batch, args.steps, args.warmup, device, args.precision)
        except torch.OutOfMemoryError:
            torch.cuda.empty_cache()
            if batch == 1:
                raise
            print(f"{name}: batch {batch} does not fit, trying {batch // 2}", flush=True)
            batch //= 2


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", nargs="+", default=["vits14", "vitl14"])
    ap.add_argument("--batch", type=int, default=0, help="images per GPU (default: 64 for vits14, 32 for vitl14)")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--precision", default="bf16", choices=["bf16", "fp16", "fp32"])
    ap.add_argument("--peak-tflops", type=float, default=0.0, help="override the GPU's dense peak (TFLOP/s)")
    ap.add_argument("--smoke", action="store_true", help="tiny model, 2 steps, on the CPU (checks the script runs)")
    args = ap.parse_args(argv)

    if args.smoke:
        torch.set_num_threads(1)
        args.steps, args.warmup, args.precision = 2, 1, "fp32"
        over = ["student.embed_dim=32", "student.depth=1", "student.num_heads=2", "crops.global_size=28",
                "crops.local_size=14", "dino.head_n_prototypes=64", "ibot.head_n_prototypes=64",
                "dino.head_hidden_dim=32", "ibot.head_hidden_dim=32"]
        r = run("tiny", over, args.batch or 4, args, torch.device("cpu"))
        print(f"smoke (cpu, tiny): {r['samples_per_s']:.1f} samples/s, {r['step_tflop'] * 1e3:.2f} GFLOP/step")
        return 0
    if not torch.cuda.is_available():
        print("bench_train_gpu: no CUDA device here; run it on a GPU machine (or use --smoke to check the script).")
        return 0
    device = torch.device("cuda")
    gpu = torch.cuda.get_device_name(device)
    peak = args.peak_tflops * 1e12 if args.peak_tflops else peak_flops(gpu)
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    print(f"GPU: {gpu}; precision {args.precision}; {args.steps} timed steps after {args.warmup} warm-up")
    rows = []
    for name in args.models:
        batch = args.batch or (64 if name == "vits14" else 32)
        rows.append(run(name, [], batch, args, device))
        r = rows[-1]
        print(f"  {name}: batch {r['batch']}, {r['s_per_step'] * 1e3:.1f} ms/step", flush=True)
    print(f"\n{'model':<8} {'batch/GPU':>9} {'ms/step':>9} {'samples/s':>10} {'TFLOP/s':>8} {'MFU':>7} {'peak GiB':>9}")
    for r in rows:
        mfu = f"{100 * r['tflops'] * 1e12 / peak:.1f}%" if peak else "n/a"
        print(f"{r['model']:<8} {r['batch']:>9} {r['s_per_step'] * 1e3:>9.1f} {r['samples_per_s']:>10.1f} "
              f"{r['tflops']:>8.1f} {mfu:>7} {r['peak_mem_gib']:>9.1f}")
    if not peak:
        print(f"(MFU needs the peak of {gpu!r}: pass --peak-tflops)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
