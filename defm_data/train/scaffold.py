"""The training-run scaffold that pretraining and distillation both plug into.

A loop provides a :class:`Task` — its model parts, its optimiser step and what it saves, evaluates and exports —
and :func:`run` does the rest, the same way for both:

1. **resume**: the latest checkpoint of ``out_dir`` (its ``kind`` and format checked), the task's state, a warning
   for every changed config key outside ``train.*`` / ``compute.threads``;
2. **data**: ``build_loader(cfg, rank, world)`` positioned after the batches already taken (its saved state, or a
   replay), kept off the training RNG (:mod:`defm_data.train.batches`);
3. **RNG**: restored bit for bit, or seeded ``seed·65537 + 1 + rank`` (after the loader exists, so building a
   loader never shifts it);
4. **the loop**: ``task.step(it, batch)``; every ``train.log_every`` steps the step's values are averaged over the
   ranks, checked for a finite loss and logged with the schedule values and throughput; a checkpoint every
   ``train.checkpoint_every`` and an evaluation every ``train.knn_every`` steps, both again at the end (and the
   evaluation at step 0);
5. **export**: ``task.export`` on every rank.

One behaviour for both loops, chosen where they used to differ:

* every loader state must survive ``torch.load(weights_only=True)``; this is checked before each checkpoint;
* after a **world-size change** the loader continues from rank 0's saved state (a :class:`~defm_data.stream.
  MixtureStream` state is global, so the data position is kept without loss or duplication) and the per-rank RNG
  streams restart from the seed: the continuation is exact in data, not bit-exact in randomness (a warning says
  so);
* the training RNG seed offset is ``+1`` (``seed·65537 + 1 + rank``) for every task.

Checkpoints (:mod:`defm_data.train.checkpoint`) hold ``{"format", "kind", "iteration", <task state>, "config",
"world_size", "strategy"}`` in ``train.pt`` and ``{"rng", "loader", "batches_consumed", "rank", "world_size"}`` per
rank; everything is tensors and plain containers.
"""
from __future__ import annotations

import math
import random
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Protocol

import numpy as np
import torch

from .batches import Batches, BuildLoader, open_batches
from .checkpoint import TRAIN_FILE, find_latest, get_rng_state, load_file, rank_file, save_checkpoint, set_rng_state
from .config import per_rank_batch_size, to_yaml
from .distributed import DistContext, distributed, reduce_mean, resolve_strategy
from .metrics_log import MetricsLog
from .state import check_weights_only

CHECKPOINT_FORMAT = 1
#: config sections whose change on resume is expected (bookkeeping, not the recipe)
_RESUME_FREE = ("train.", "compute.threads")


@dataclass
class StepOutput:
    """One step's results: ``values`` (tensors, averaged over the ranks when logged; keys ``loss`` or ``*/loss``
    must be finite) and ``scalars`` (floats logged as they are: schedules, the grad scale)."""

    values: dict[str, torch.Tensor]
    scalars: dict[str, float] = field(default_factory=dict)


class Task(Protocol):
    """What a training loop plugs into :func:`run`."""

    kind: str  # "pretrain" | "distill": written into every checkpoint and checked on resume

    def state(self) -> dict[str, Any]:
        """The task's part of ``train.pt`` (called on every rank: FSDP gathers inside it)."""

    def load_state(self, state: Mapping[str, Any], ckpt: Path) -> None:
        """Restore from a checkpoint's ``train.pt``; raise ``ValueError`` when it belongs to another run."""

    def step(self, it: int, batch: Any) -> StepOutput:
        """One optimisation step on ``batch``."""

    def logged(self, values: Mapping[str, float], scalars: Mapping[str, float]) -> dict[str, str]:
        """Called with each logged step's reduced values; returns the progress bar's postfix."""

    def evaluate(self, it: int) -> tuple[dict[str, Any], str] | None:
        """An evaluation after ``it`` steps (called on every rank): ``(record, message)`` on the main rank to log,
        or None (no evaluation data, or not the main rank)."""

    def export(self, done: int, finished: bool) -> None:
        """Write the run's exports (called on every rank after the last checkpoint)."""

    def summary(self, progress: "Progress", seconds: float) -> Any:
        """The run's typed result."""


@dataclass
class Progress:
    """Where :func:`run` started and stopped."""

    start_iteration: int
    iteration: int
    total_iterations: int
    steps: int
    loop_seconds: float
    checkpoint: Path | None
    last: dict[str, float]

    @property
    def finished(self) -> bool:
        return self.iteration >= self.total_iterations

    @property
    def iters_per_s(self) -> float:
        return self.steps / self.loop_seconds if self.loop_seconds > 0 else 0.0


@dataclass
class _Resumed:
    start_it: int = 0
    consumed: int = 0
    loader_state: Any = None
    rng_state: Any = None
    ckpt: Path | None = None


def prepare(cfg: Mapping[str, Any], ctx: DistContext, out: Path) -> None:
    """What every run does before building its models: threads, a batch that divides, the output directory."""
    if int(cfg["compute"]["threads"]) > 0:
        torch.set_num_threads(int(cfg["compute"]["threads"]))
    per_rank_batch_size(cfg, ctx.world_size)  # fail early on an indivisible batch
    if ctx.is_main:
        out.mkdir(parents=True, exist_ok=True)
    ctx.barrier()


def config_diff(a: Mapping[str, Any], b: Mapping[str, Any], prefix: str = "") -> list[str]:
    """``key: old -> new`` for every leaf that differs (``a`` new, ``b`` old)."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, Mapping) and isinstance(vb, Mapping):
            out += config_diff(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: {vb!r} -> {va!r}")
    return out


def _resume(cfg: Mapping[str, Any], ctx: DistContext, task: Task, out: Path) -> _Resumed:
    ckpt = find_latest(out)
    if ckpt is None:
        return _Resumed()
    state = load_file(ckpt / TRAIN_FILE)
    kind = state.get("kind", "pretrain")  # pretraining checkpoints written before kinds existed
    if kind != task.kind or state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{ckpt / TRAIN_FILE}: a {kind!r} checkpoint of format {state.get('format')!r}, not a "
                         f"{task.kind!r} checkpoint of format {CHECKPOINT_FORMAT} (use a new output directory)")
    task.load_state(state, ckpt)
    r = _Resumed(start_it=int(state["iteration"]), ckpt=ckpt)
    changed = [d for d in config_diff(cfg, state["config"]) if not d.startswith(_RESUME_FREE)]
    if changed and ctx.is_main:
        warnings.warn(f"{ckpt}: resuming with a changed config: " + "; ".join(changed))
    rf = ckpt / rank_file(ctx.rank)
    if rf.is_file() and int(state.get("world_size", -1)) == ctx.world_size:
        rs = load_file(rf)
        r.consumed, r.loader_state, r.rng_state = int(rs["batches_consumed"]), rs.get("loader"), rs["rng"]
        return r
    r0 = ckpt / rank_file(0)
    r.loader_state = load_file(r0).get("loader") if r0.is_file() else None
    if ctx.is_main:
        warnings.warn(f"{ckpt}: saved with world size {state.get('world_size')}, now {ctx.world_size}: the loader "
                      "continues from rank 0's state, RNG streams restart (not bit-exact)")
    return r


def seed_training_rng(seed: int, rank: int) -> None:
    s = seed * 65537 + 1 + rank
    torch.manual_seed(s)
    np.random.seed(s % 2**32)
    random.seed(s)


class _Loop:
    """The state :func:`run` shares between its loop, its checkpoints and its evaluations."""

    def __init__(self, cfg: Mapping[str, Any], ctx: DistContext, task: Task, out: Path, strategy: str,
                 batches: Batches, state_obj: Any, log: MetricsLog):
        self.cfg, self.ctx, self.task, self.out, self.strategy = cfg, ctx, task, out, strategy
        self.batches, self.state_obj, self.log = batches, state_obj, log

    def checkpoint(self, next_it: int) -> Path:
        ctx = self.ctx

        def train_state() -> dict[str, Any] | None:
            st = self.task.state()
            if not ctx.is_main:
                return None
            return {"format": CHECKPOINT_FORMAT, "kind": self.task.kind, "iteration": next_it, **st,
                    "config": self.cfg, "world_size": ctx.world_size, "strategy": self.strategy}

        loader_sd = self.state_obj.state_dict() if self.state_obj is not None else None
        if loader_sd is not None:
            check_weights_only(loader_sd)
        rank_state = {"rng": get_rng_state(), "loader": loader_sd, "batches_consumed": self.batches.consumed,
                      "rank": ctx.rank, "world_size": ctx.world_size}
        return save_checkpoint(self.out, next_it, rank=ctx.rank, world_size=ctx.world_size, train_state=train_state,
                               rank_state=rank_state, barrier=ctx.barrier,
                               keep=int(self.cfg["train"]["keep_checkpoints"]))

    def evaluate(self, it: int) -> None:
        res = self.task.evaluate(it)
        if res is not None and self.ctx.is_main:
            rec, message = res
            self.log.record(rec)
            self.log.message(message)
        self.ctx.barrier()


def _check_finite(it: int, vals: Mapping[str, float]) -> None:
    bad = [k for k, v in vals.items() if (k == "loss" or k.endswith("/loss")) and not math.isfinite(v)]
    if bad:
        raise FloatingPointError(f"iteration {it}: non-finite loss for {bad} ({dict(vals)})")


def run(cfg: Mapping[str, Any], ctx: DistContext, task: Task, build_loader: BuildLoader, out: Path, *,
        strategy: str, resume: bool = True, max_steps: int | None = None, progress: bool | None = None) -> Progress:
    """Resume, read, step, log, checkpoint, evaluate and export ``task`` (see the module docstring)."""
    tr = cfg["train"]
    r = _resume(cfg, ctx, task, out) if resume else _Resumed()
    if ctx.is_main:
        (out / "config.yaml").write_text(to_yaml(cfg))
    batches, state_obj = open_batches(build_loader, cfg, ctx.rank, ctx.world_size, r.loader_state, r.consumed)
    if r.rng_state is not None:
        set_rng_state(r.rng_state)
    else:
        seed_training_rng(int(tr["seed"]), ctx.rank)

    total = int(cfg["optim"]["iterations"])
    start_it = r.start_it
    end_it = total if max_steps is None else min(total, start_it + int(max_steps))
    show = bool(tr["progress"]) if progress is None else progress
    log = MetricsLog(out, ctx.is_main, start_it, progress=show and ctx.is_main, total=total,
                     tensorboard=bool(tr["tensorboard"]))
    loop = _Loop(cfg, ctx, task, out, strategy, batches, state_obj, log)
    if start_it == 0 and end_it > 0:
        loop.evaluate(0)

    log_every, ckpt_every, knn_every = int(tr["log_every"]), int(tr["checkpoint_every"]), int(tr["knn_every"])
    samples_per_step = int(tr["batch_size_global"])
    last: dict[str, float] = {}
    last_ckpt = r.ckpt
    t_log, n_log = time.perf_counter(), 0
    t_loop = time.perf_counter()
    for it in range(start_it, end_it):
        step = task.step(it, batches.next())
        n_log += 1
        log.step()
        if (it + 1) % log_every == 0 or it + 1 == end_it:
            vals = reduce_mean(step.values, ctx)
            _check_finite(it, vals)
            dt = time.perf_counter() - t_log
            sps = samples_per_step * n_log / dt if dt > 0 else 0.0
            log.record({"iter": it, **vals, **step.scalars, "samples_per_s": sps})
            log.postfix(**task.logged(vals, step.scalars), samples_s=f"{sps:.1f}")
            last = vals
            t_log, n_log = time.perf_counter(), 0
        if ckpt_every > 0 and (it + 1) % ckpt_every == 0 and it + 1 != end_it:
            last_ckpt = loop.checkpoint(it + 1)
        if knn_every > 0 and (it + 1) % knn_every == 0 and it + 1 != end_it:
            loop.evaluate(it + 1)
    loop_seconds = time.perf_counter() - t_loop

    done = max(end_it, start_it)
    if end_it > start_it:
        last_ckpt = loop.checkpoint(end_it)
        loop.evaluate(end_it)
    task.export(done, done >= total)
    ctx.barrier()
    log.close()
    return Progress(start_it, done, total, max(end_it - start_it, 0), loop_seconds, last_ckpt, last)


def execute(cfg: Mapping[str, Any], out_dir: Any, make_task: Callable[[DistContext, str, Path], Task],
            build_loader: BuildLoader, *, resume: bool = True, max_steps: int | None = None,
            progress: bool | None = None) -> Any:
    """A whole run: the process group, :func:`prepare`, the strategy, ``make_task(ctx, strategy, out)``, :func:`run`,
    and the task's summary (the group is torn down afterwards when this call created it)."""
    with distributed(cfg) as ctx:
        t_start = time.perf_counter()
        out = Path(out_dir)
        prepare(cfg, ctx, out)
        strategy = resolve_strategy(cfg["compute"]["strategy"], ctx.world_size)
        task = make_task(ctx, strategy, out)
        p = run(cfg, ctx, task, build_loader, out, strategy=strategy, resume=resume, max_steps=max_steps,
                progress=progress)
        return task.summary(p, time.perf_counter() - t_start)
