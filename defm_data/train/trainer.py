"""The pretraining loop: ``train(cfg, build_loader, out_dir)``.

``build_loader(cfg, rank, world_size)`` returns ``(loader, state_obj)`` (or just ``loader``): ``loader`` yields
collated batches (contract in :mod:`defm_data.train.meta_arch`) for this rank, with ``per_rank_batch_size(cfg,
world_size)`` images each; ``state_obj`` (the stream, or the loader itself when it has ``state_dict``) has
``state_dict()`` / ``load_state_dict()`` describing the position *after the batches the trainer has taken*. On
resume the trainer calls ``load_state_dict`` before the first ``iter(loader)``. Without a state object the trainer
fast-forwards by drawing and discarding the batches it had consumed (exact for deterministic loaders, but slow).

One step (DINOv2 order): schedules → teacher targets → student forward → loss → backward → (drop the last
layer's gradients while frozen) → unscale → clip each student part → AdamW step → EMA teacher update.

Runs single-process or under torchrun (``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK``; gloo on CPU, nccl on CUDA),
or inside an already-initialised process group. DDP by default when world > 1, FSDP2 with ``compute.strategy=fsdp``.

Outputs under ``out_dir``: ``config.yaml``, ``metrics.jsonl`` (one JSON object per logged step, ``iter`` = the
0-based step index, and per kNN evaluation, ``iter`` = steps done, 0 = the initial teacher), ``checkpoints/``
(see :mod:`defm_data.train.checkpoint`), ``export/teacher_backbone.safetensors`` + ``.json``, and ``tb/`` when
TensorBoard is enabled and installed.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import random
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

import numpy as np
import torch
import torch.distributed as dist

from .checkpoint import (export_backbone, find_latest, get_rng_state, load_file, rank_file, save_checkpoint,
                         set_rng_state, TRAIN_FILE)
from .config import load_config, per_rank_batch_size, to_yaml
from .knn_monitor import KnnMonitor
from .meta_arch import SSLMetaArch, backbone_config
from .param_groups import apply_schedules, param_groups
from .schedules import build_schedules

BuildLoader = Callable[[Mapping[str, Any], int, int], Any]
CHECKPOINT_FORMAT = 1


# ---------------------------------------------------------------------------------------------------------
# distributed context

@dataclass
class DistContext:
    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    owns_group: bool

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world_size > 1:
            if self.device.type == "cuda":
                dist.barrier(device_ids=[self.device.index])
            else:
                dist.barrier()


def setup_distributed(cfg: Mapping[str, Any]) -> DistContext:
    want = cfg["compute"]["device"]
    use_cuda = torch.cuda.is_available() if want == "auto" else want == "cuda"
    if want == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("compute.device=cuda but CUDA is not available")
    local = int(os.environ.get("LOCAL_RANK", "0"))
    owns = False
    if dist.is_available() and dist.is_initialized():
        rank, world = dist.get_rank(), dist.get_world_size()
    else:
        rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
        if world > 1:
            if use_cuda:
                torch.cuda.set_device(local)
            dist.init_process_group(backend="nccl" if use_cuda else "gloo", init_method="env://")
            owns = True
    if use_cuda:
        n = torch.cuda.device_count()
        dev = torch.device("cuda", local % n)
        torch.cuda.set_device(dev)
    else:
        dev = torch.device("cpu")
    return DistContext(rank, world, local, dev, owns)


def resolve_strategy(strategy: str, world: int) -> str:
    if strategy == "auto":
        return "ddp" if world > 1 else "none"
    if strategy in ("ddp", "fsdp") and world == 1:
        return "none"  # nothing to distribute
    return strategy


# ---------------------------------------------------------------------------------------------------------
# model / optimiser state (works for none, ddp and fsdp alike; keys are parameter names)

def _sd_options(cpu_offload: bool = True, strict: bool = True):
    from torch.distributed.checkpoint.state_dict import StateDictOptions

    return StateDictOptions(full_state_dict=True, cpu_offload=cpu_offload, strict=strict)


def model_state(model: torch.nn.Module, *, cpu_offload: bool = True) -> dict[str, torch.Tensor]:
    from torch.distributed.checkpoint.state_dict import get_model_state_dict

    return get_model_state_dict(model, options=_sd_options(cpu_offload))


def load_model_state(model: torch.nn.Module, sd: Mapping[str, torch.Tensor]) -> None:
    from torch.distributed.checkpoint.state_dict import set_model_state_dict

    set_model_state_dict(model, dict(sd), options=_sd_options(False))


def optimizer_state(model: torch.nn.Module, opt: torch.optim.Optimizer) -> dict[str, Any]:
    from torch.distributed.checkpoint.state_dict import get_optimizer_state_dict

    return get_optimizer_state_dict(model, opt, options=_sd_options(True))


def load_optimizer_state(model: torch.nn.Module, opt: torch.optim.Optimizer, sd: Mapping[str, Any]) -> None:
    from torch.distributed.checkpoint.state_dict import set_optimizer_state_dict

    # not strict: parameters that never had a gradient yet (the last layer while frozen) have no AdamW state,
    # in the checkpoint or in an uninterrupted run; the model load above is strict about names and shapes
    set_optimizer_state_dict(model, opt, dict(sd), options=_sd_options(False, strict=False))


def teacher_digest(meta: SSLMetaArch) -> str:
    """sha256 over the teacher's full fp32 weights (names sorted): equal digests = identical teachers."""
    sd = model_state(meta.teacher, cpu_offload=False)
    h = hashlib.sha256()
    for k in sorted(sd):
        h.update(k.encode())
        h.update(sd[k].detach().float().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _make_scaler(precision: str, device: torch.device, strategy: str):
    if precision != "fp16":
        return None
    if strategy == "fsdp":
        from torch.distributed.fsdp.sharded_grad_scaler import ShardedGradScaler

        return ShardedGradScaler(device=device.type)  # all-reduces found-inf so every rank skips together
    return torch.amp.GradScaler(device.type)


# ---------------------------------------------------------------------------------------------------------
# data

class _Batches:
    """Endless batches from the loader (a finite loader is re-iterated), counting what was taken."""

    def __init__(self, loader: Any, consumed: int = 0):
        self.loader = loader
        self.consumed = consumed
        self._it: Iterator[Any] = iter(loader)

    def next(self) -> Any:
        # A DataLoader draws its base seed from torch's global RNG when iteration starts, which is step 0 in a fresh
        # run but the first step after a resume: keep the loader off the training RNG (drop path, masks) entirely.
        with torch.random.fork_rng(devices=[]):
            try:
                b = next(self._it)
            except StopIteration:
                self._it = iter(self.loader)
                try:
                    b = next(self._it)
                except StopIteration:
                    raise RuntimeError("the training loader yields no batches") from None
        self.consumed += 1
        return b


def _split_loader(built: Any) -> tuple[Any, Any]:
    if isinstance(built, tuple) and len(built) == 2:
        loader, state = built
    else:
        loader, state = built, None
    if state is None and hasattr(loader, "state_dict") and hasattr(loader, "load_state_dict"):
        state = loader
    if state is not None and not (hasattr(state, "state_dict") and hasattr(state, "load_state_dict")):
        raise TypeError("build_loader's state object needs state_dict() and load_state_dict()")
    return loader, state


# ---------------------------------------------------------------------------------------------------------
# logging

def _keep(rec: Mapping[str, Any], start_it: int) -> bool:
    """Records that precede the resume point: steps < start (``iter`` = step index) and kNN evaluations made
    after ``start`` steps or fewer (``iter`` = steps done)."""
    it = int(rec.get("iter", -1))
    return it < start_it or ("knn_top1" in rec and it == start_it)


class _Log:
    def __init__(self, out: Path, enabled: bool, start_it: int, *, progress: bool, total: int,
                 tensorboard: bool):
        self.enabled = enabled
        self.path = out / "metrics.jsonl"
        self.bar = None
        self.tb = None
        if not enabled:
            return
        if self.path.exists():  # drop what a stopped run logged after its last checkpoint
            kept = [ln for ln in self.path.read_text().splitlines() if ln.strip() and _keep(json.loads(ln), start_it)]
            self.path.write_text("".join(ln + "\n" for ln in kept))
        self.f = self.path.open("a")
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=start_it, desc="train", dynamic_ncols=True, file=sys.stderr)
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(out / "tb"))
            except ImportError:
                warnings.warn("train.tensorboard is on but tensorboard is not installed; logging to JSONL only")

    def record(self, rec: dict[str, Any]) -> None:
        if not self.enabled:
            return
        self.f.write(json.dumps(rec) + "\n")
        self.f.flush()
        if self.tb is not None:
            for k, v in rec.items():
                if k != "iter" and isinstance(v, (int, float)):
                    self.tb.add_scalar(k, v, rec["iter"])

    def step(self, n: int = 1) -> None:
        if self.bar is not None:
            self.bar.update(n)

    def postfix(self, **kw: Any) -> None:
        if self.bar is not None:
            self.bar.set_postfix(**kw)

    def close(self) -> None:
        if not self.enabled:
            return
        self.f.close()
        if self.bar is not None:
            self.bar.close()
        if self.tb is not None:
            self.tb.close()


def _reduce_mean(values: dict[str, torch.Tensor], ctx: DistContext) -> dict[str, float]:
    keys = sorted(values)
    t = torch.stack([values[k].detach().float().reshape(()) for k in keys]).to(ctx.device)
    if ctx.world_size > 1:
        dist.all_reduce(t)
        t /= ctx.world_size
    return {k: float(v) for k, v in zip(keys, t.cpu().tolist())}


def _check_weights_only(obj: Any) -> None:
    """Fail before writing a checkpoint that ``torch.load(weights_only=True)`` could not read back."""
    import io

    buf = io.BytesIO()
    torch.save(obj, buf)
    buf.seek(0)
    try:
        torch.load(buf, weights_only=True)
    except Exception as e:
        raise TypeError("the loader's state_dict() must hold only tensors, numbers, strings, lists and dicts "
                        f"(it goes into a weights_only checkpoint): {type(e).__name__}: {e}") from e


def _config_diff(a: Mapping[str, Any], b: Mapping[str, Any], prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, Mapping) and isinstance(vb, Mapping):
            out += _config_diff(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: {vb!r} -> {va!r}")
    return out


# ---------------------------------------------------------------------------------------------------------
# train

def train(cfg: Mapping[str, Any] | str, build_loader: BuildLoader, out_dir: str | os.PathLike, resume: bool = True,
          knn_data: Mapping[str, Any] | None = None, *, max_steps: int | None = None, progress: bool | None = None,
          digest: bool = False) -> dict[str, Any]:
    """Pretrain (or continue pretraining) a student/teacher pair; returns a summary dict.

    ``max_steps`` stops this invocation after that many steps (with a checkpoint), e.g. for a time-limited job
    slot; the schedules still follow ``optim.iterations``. ``digest`` adds ``teacher_sha256`` to the summary.
    """
    cfg = load_config(cfg)
    ctx = setup_distributed(cfg)
    try:
        return _train(cfg, ctx, build_loader, Path(out_dir), resume, knn_data, max_steps, progress, digest)
    finally:
        if ctx.owns_group:
            dist.destroy_process_group()


def _train(cfg: dict[str, Any], ctx: DistContext, build_loader: BuildLoader, out: Path, resume: bool,
           knn_data: Mapping[str, Any] | None, max_steps: int | None, progress: bool | None,
           digest: bool) -> dict[str, Any]:
    t_start = time.perf_counter()
    o, tr = cfg["optim"], cfg["train"]
    if int(cfg["compute"]["threads"]) > 0:
        torch.set_num_threads(int(cfg["compute"]["threads"]))
    per_rank_batch_size(cfg, ctx.world_size)  # fail early on an indivisible batch
    if ctx.is_main:
        out.mkdir(parents=True, exist_ok=True)
    ctx.barrier()
    seed = int(tr["seed"])
    strategy = resolve_strategy(cfg["compute"]["strategy"], ctx.world_size)

    torch.manual_seed(seed)  # identical initialisation on every rank
    meta = SSLMetaArch(cfg, ctx.device)
    meta.wrap(strategy)
    num_layers = len(meta.student.backbone.blocks)
    groups = param_groups(meta.named_trainable(), num_layers=num_layers,
                          layerwise_decay=float(o["layerwise_decay"]),
                          patch_embed_lr_mult=float(o["patch_embed_lr_mult"]))
    opt = torch.optim.AdamW(groups, lr=0.0, betas=(float(o["adamw_beta1"]), float(o["adamw_beta2"])))
    scaler = _make_scaler(meta.precision, ctx.device, strategy)
    schedules = build_schedules(cfg)
    total = int(o["iterations"])
    freeze = int(o["freeze_last_layer_iters"])
    clip = float(o["clip_grad"])

    # -- resume ------------------------------------------------------------------------------------------
    start_it, consumed, loader_state, rng_state = 0, 0, None, None
    ckpt = find_latest(out) if resume else None
    if ckpt is not None:
        state = load_file(ckpt / TRAIN_FILE)
        if state.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{ckpt / TRAIN_FILE}: checkpoint format {state.get('format')!r}, "
                             f"expected {CHECKPOINT_FORMAT}")
        load_model_state(meta.student, state["student"])
        load_model_state(meta.teacher, state["teacher"])
        load_optimizer_state(meta.student, opt, state["optimizer"])
        if scaler is not None and state.get("scaler"):
            scaler.load_state_dict(state["scaler"])
        meta.load_centering_state(state["centering"])
        start_it = int(state["iteration"])
        changed = [d for d in _config_diff(cfg, state["config"]) if not d.startswith(("train.", "compute.threads"))]
        if changed and ctx.is_main:
            warnings.warn(f"{ckpt}: resuming with a changed config: " + "; ".join(changed))
        rf = ckpt / rank_file(ctx.rank)
        if rf.is_file() and int(state.get("world_size", -1)) == ctx.world_size:
            rs = load_file(rf)
            consumed, loader_state, rng_state = int(rs["batches_consumed"]), rs.get("loader"), rs["rng"]
        else:
            # another world size: a loader whose state is global (MixtureStream) continues from rank 0's
            # state; per-rank RNG streams restart, so the continuation is not bit-exact
            r0 = ckpt / rank_file(0)
            loader_state = load_file(r0).get("loader") if r0.is_file() else None
            if ctx.is_main:
                warnings.warn(f"{ckpt}: saved with world size {state.get('world_size')}, now {ctx.world_size}: "
                              "the loader continues from rank 0's state, RNG streams restart (not bit-exact)")
    if ctx.is_main:
        (out / "config.yaml").write_text(to_yaml(cfg))

    # -- data ----------------------------------------------------------------------------------------------
    loader, state_obj = _split_loader(build_loader(cfg, ctx.rank, ctx.world_size))
    if loader_state is not None and state_obj is not None:
        state_obj.load_state_dict(loader_state)
        batches = _Batches(loader, consumed)
    else:
        batches = _Batches(loader, 0)
        if consumed:
            for _ in range(consumed):  # no loader state: replay (exact for a deterministic loader)
                batches.next()
    # training randomness (drop path) after the loader exists, so creating a loader never shifts it
    if rng_state is not None:
        set_rng_state(rng_state)
    else:
        s = seed * 65537 + 1 + ctx.rank
        torch.manual_seed(s)
        np.random.seed(s % 2**32)
        random.seed(s)

    end_it = total if max_steps is None else min(total, start_it + int(max_steps))
    show = bool(tr["progress"]) if progress is None else progress
    log = _Log(out, ctx.is_main, start_it, progress=show and ctx.is_main, total=total,
               tensorboard=bool(tr["tensorboard"]))
    knn = (KnnMonitor(knn_data, k=int(tr["knn_k"]), T=float(tr["knn_temperature"]),
                      batch_size=int(tr["knn_batch_size"])) if knn_data is not None else None)
    knn_results: list[dict[str, Any]] = []

    def run_knn(it: int) -> None:
        if knn is None:
            return
        if strategy == "fsdp" or ctx.is_main:  # a sharded teacher needs every rank in its forward
            r = knn(meta.teacher.embedder(), device=ctx.device, autocast=meta.autocast)
            if ctx.is_main:
                rec = {"iter": it, **r}
                knn_results.append(rec)
                log.record(rec)
                if log.bar is not None:
                    log.bar.write(f"kNN @ {it}: top-1 {r['knn_top1']:.2f}  top-5 {r['knn_top5']:.2f}")
        ctx.barrier()

    def checkpoint(next_it: int) -> Path:
        def train_state() -> dict[str, Any] | None:
            st = {"format": CHECKPOINT_FORMAT, "iteration": next_it, "student": model_state(meta.student),
                  "teacher": model_state(meta.teacher), "optimizer": optimizer_state(meta.student, opt),
                  "scaler": scaler.state_dict() if scaler is not None else {},
                  "centering": meta.centering_state(), "config": cfg, "world_size": ctx.world_size,
                  "strategy": strategy}
            return st if ctx.is_main else None

        loader_sd = state_obj.state_dict() if state_obj is not None else None
        if loader_sd is not None:
            _check_weights_only(loader_sd)
        rank_state = {"rng": get_rng_state(), "loader": loader_sd, "batches_consumed": batches.consumed,
                      "rank": ctx.rank, "world_size": ctx.world_size}
        return save_checkpoint(out, next_it, rank=ctx.rank, world_size=ctx.world_size, train_state=train_state,
                               rank_state=rank_state, barrier=ctx.barrier, keep=int(tr["keep_checkpoints"]))

    if start_it == 0 and end_it > 0:
        run_knn(0)

    # -- loop ------------------------------------------------------------------------------------------------
    log_every, ckpt_every, knn_every = int(tr["log_every"]), int(tr["checkpoint_every"]), int(tr["knn_every"])
    last: dict[str, float] = {}
    last_ckpt: Path | None = ckpt
    t_log, n_log = time.perf_counter(), 0
    samples_per_step = int(tr["batch_size_global"])
    t_loop = time.perf_counter()
    for it in range(start_it, end_it):
        sch = schedules.at(it)
        apply_schedules(opt, sch["lr"], sch["wd"], sch["last_layer_lr"])
        batch = batches.next()
        opt.zero_grad(set_to_none=True)
        losses = meta.forward_backward(batch, sch["teacher_temp"], scaler)
        if it < freeze:
            meta.cancel_last_layer_gradients()
        if scaler is not None:
            scaler.unscale_(opt)
        norms = meta.clip_gradients(clip) if clip > 0 else {}
        if scaler is not None:
            scaler.step(opt)
            scaler.update()
        else:
            opt.step()
        meta.update_teacher(sch["momentum"])
        n_log += 1
        log.step()

        if (it + 1) % log_every == 0 or it + 1 == end_it:
            vals = _reduce_mean({**losses, **norms}, ctx)
            if not math.isfinite(vals["loss"]):
                raise FloatingPointError(f"iteration {it}: loss is {vals['loss']} ({vals})")
            dt = time.perf_counter() - t_log
            sps = samples_per_step * n_log / dt if dt > 0 else 0.0
            rec = {"iter": it, **vals, **{k: float(v) for k, v in sch.items()}, "samples_per_s": sps}
            if scaler is not None:
                rec["grad_scale"] = float(scaler.get_scale())
            log.record(rec)
            log.postfix(loss=f"{vals['loss']:.4f}", samples_s=f"{sps:.1f}")
            last = vals
            t_log, n_log = time.perf_counter(), 0
        if ckpt_every > 0 and (it + 1) % ckpt_every == 0 and it + 1 != end_it:
            last_ckpt = checkpoint(it + 1)
        if knn_every > 0 and (it + 1) % knn_every == 0 and it + 1 != end_it:
            run_knn(it + 1)

    loop_seconds = time.perf_counter() - t_loop
    done = max(end_it, start_it)
    if end_it > start_it:
        last_ckpt = checkpoint(end_it)
        run_knn(end_it)

    # -- export ----------------------------------------------------------------------------------------------
    teacher_sd = model_state(meta.teacher)  # collective under FSDP
    export_path = None
    if ctx.is_main:
        backbone_sd = {k[len("backbone."):]: v for k, v in teacher_sd.items() if k.startswith("backbone.")}
        vit_cfg = backbone_config(cfg, drop_path=0.0).to_json()
        export_path = export_backbone(out / "export", backbone_sd, vit_cfg,
                                      meta={"iteration": done, "finished": done >= total, "train_config": cfg})
    sha = teacher_digest(meta) if digest else None
    ctx.barrier()
    log.close()
    seconds = time.perf_counter() - t_start
    steps = max(end_it - start_it, 0)
    summary = {"out_dir": str(out), "start_iteration": start_it, "iteration": done, "total_iterations": total,
               "finished": done >= total, "steps": steps, "seconds": seconds,
               "loop_seconds": loop_seconds, "iters_per_s": steps / loop_seconds if loop_seconds > 0 else 0.0,
               "last": last, "knn": knn_results,
               "checkpoint": str(last_ckpt) if last_ckpt else None,
               "export": str(export_path) if export_path else None, "rank": ctx.rank, "world_size": ctx.world_size,
               "strategy": strategy, "device": str(ctx.device)}
    if sha is not None:
        summary["teacher_sha256"] = sha
    return summary
