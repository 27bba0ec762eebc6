"""Pretraining: ``train(cfg, build_loader, out_dir)``, the self-distillation task on the training scaffold.

``build_loader(cfg, rank, world_size)``: see :mod:`defm_data.train.batches` (batches follow the contract in
:mod:`defm_data.train.meta_arch`, ``per_rank_batch_size(cfg, world_size)`` images each). Resume, RNG, logging,
cadence and checkpoints are the scaffold's (:mod:`defm_data.train.scaffold`).

One step (DINOv2 order): schedules → teacher targets → student forward → loss → backward → (drop the last
layer's gradients while frozen) → unscale → clip each student part → AdamW step → EMA teacher update.

DDP by default when world > 1, FSDP2 with ``compute.strategy=fsdp``. Outputs under ``out_dir``: ``config.yaml``,
``metrics.jsonl`` (:mod:`defm_data.train.metrics_log`), ``checkpoints/`` (:mod:`defm_data.train.checkpoint`),
``export/teacher_backbone.safetensors`` + ``.json``, and ``tb/`` when TensorBoard is enabled and installed.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping

import torch

from ..models.measure import state_digest
from .batches import BuildLoader
from .checkpoint import export_backbone
from .config import load_config
from .distributed import DistContext, make_scaler, resolve_precision
from .knn_monitor import KnnMonitor
from .meta_arch import SSLMetaArch, backbone_config
from .param_groups import apply_schedules, param_groups
from .scaffold import Progress, StepOutput, execute
from .schedules import build_schedules
from .state import load_model_state, load_optimizer_state, model_state, optimizer_state
from .step import finish_step
from .summary import KnnResult, TrainSummary


def teacher_digest(meta: SSLMetaArch) -> str:
    """sha256 of the teacher's full weights (:func:`~defm_data.models.measure.state_digest`); collective under
    FSDP: equal digests = identical teachers."""
    return state_digest(model_state(meta.teacher, cpu_offload=False))


class PretrainTask:
    """Student, EMA teacher, AdamW and the schedules of one pretraining run."""

    kind = "pretrain"

    def __init__(self, cfg: dict[str, Any], ctx: DistContext, strategy: str, knn_data: Mapping[str, Any] | None,
                 out: Path, digest: bool):
        self.cfg, self.ctx, self.strategy, self.out, self.digest = cfg, ctx, strategy, out, digest
        o, tr = cfg["optim"], cfg["train"]
        torch.manual_seed(int(tr["seed"]))  # identical initialisation on every rank
        self.meta = SSLMetaArch(cfg, ctx.device, precision=resolve_precision(cfg["compute"]["precision"],
                                                                             ctx.device))
        self.meta.wrap(strategy)
        groups = param_groups(self.meta.named_trainable(), num_layers=len(self.meta.student.backbone.blocks),
                              layerwise_decay=float(o["layerwise_decay"]),
                              patch_embed_lr_mult=float(o["patch_embed_lr_mult"]))
        self.opt = torch.optim.AdamW(groups, lr=0.0, betas=(float(o["adamw_beta1"]), float(o["adamw_beta2"])))
        self.scaler = make_scaler(self.meta.precision, ctx.device, strategy)
        self.schedules = build_schedules(cfg)
        self.freeze = int(o["freeze_last_layer_iters"])
        self.clip = float(o["clip_grad"])
        self.knn = (KnnMonitor(knn_data, k=int(tr["knn_k"]), T=float(tr["knn_temperature"]),
                               batch_size=int(tr["knn_batch_size"])) if knn_data is not None else None)
        self.knn_results: list[KnnResult] = []
        self.export_path: Path | None = None
        self.teacher_sha256: str | None = None

    def state(self) -> dict[str, Any]:
        m = self.meta
        return {"student": model_state(m.student), "teacher": model_state(m.teacher),
                "optimizer": optimizer_state(m.student, self.opt),
                "scaler": self.scaler.state_dict() if self.scaler is not None else {},
                "centering": m.centering_state()}

    def load_state(self, state: Mapping[str, Any], ckpt: Path) -> None:
        m = self.meta
        load_model_state(m.student, state["student"])
        load_model_state(m.teacher, state["teacher"])
        load_optimizer_state(m.student, self.opt, state["optimizer"])
        if self.scaler is not None and state.get("scaler"):
            self.scaler.load_state_dict(state["scaler"])
        m.load_centering_state(state["centering"])

    def step(self, it: int, batch: Any) -> StepOutput:
        sch = self.schedules.at(it)
        apply_schedules(self.opt, sch["lr"], sch["wd"], sch["last_layer_lr"])
        self.opt.zero_grad(set_to_none=True)
        losses = self.meta.forward_backward(batch, sch["teacher_temp"], self.scaler)
        norms = finish_step(self.opt, self.scaler, frozen=self.meta.student if it < self.freeze else None,
                            parts=self.meta.student_parts(), clip=self.clip)
        self.meta.update_teacher(sch["momentum"])
        scalars = {k: float(v) for k, v in sch.items()}
        if self.scaler is not None:
            scalars["grad_scale"] = float(self.scaler.get_scale())
        return StepOutput({**losses, **norms}, scalars)

    def logged(self, values: Mapping[str, float], scalars: Mapping[str, float]) -> dict[str, str]:
        return {"loss": f"{values['loss']:.4f}"}

    def evaluate(self, it: int) -> tuple[dict[str, Any], str] | None:
        ctx = self.ctx
        if self.knn is None or not (self.strategy == "fsdp" or ctx.is_main):  # a sharded teacher: every rank
            return None
        r = self.knn(self.meta.teacher.embedder(), device=ctx.device, autocast=self.meta.autocast)
        if not ctx.is_main:
            return None
        self.knn_results.append(KnnResult(it, r["knn_top1"], r["knn_top5"]))
        return {"iter": it, **r}, f"kNN @ {it}: top-1 {r['knn_top1']:.2f}  top-5 {r['knn_top5']:.2f}"

    def export(self, done: int, finished: bool) -> None:
        teacher_sd = model_state(self.meta.teacher)  # collective under FSDP
        if self.ctx.is_main:
            backbone_sd = {k[len("backbone."):]: v for k, v in teacher_sd.items() if k.startswith("backbone.")}
            vit_cfg = backbone_config(self.cfg, drop_path=0.0).to_json()
            self.export_path = export_backbone(self.out / "export", backbone_sd, vit_cfg,
                                               meta={"iteration": done, "finished": finished,
                                                     "train_config": self.cfg})
        if self.digest:
            self.teacher_sha256 = teacher_digest(self.meta)

    def summary(self, p: Progress, seconds: float) -> TrainSummary:
        ctx = self.ctx
        return TrainSummary(out_dir=str(self.out), start_iteration=p.start_iteration, iteration=p.iteration,
                            total_iterations=p.total_iterations, finished=p.finished, steps=p.steps, seconds=seconds,
                            loop_seconds=p.loop_seconds, iters_per_s=p.iters_per_s,
                            checkpoint=str(p.checkpoint) if p.checkpoint else None, rank=ctx.rank,
                            world_size=ctx.world_size, strategy=self.strategy, device=str(ctx.device), last=p.last,
                            knn=self.knn_results, export=str(self.export_path) if self.export_path else None,
                            teacher_sha256=self.teacher_sha256)


def train(cfg: Mapping[str, Any] | str, build_loader: BuildLoader, out_dir: str | os.PathLike, resume: bool = True,
          knn_data: Mapping[str, Any] | None = None, *, max_steps: int | None = None, progress: bool | None = None,
          digest: bool = False) -> TrainSummary:
    """Pretrain (or continue pretraining) a student/teacher pair; returns a :class:`TrainSummary`.

    ``max_steps`` stops this invocation after that many steps (with a checkpoint), e.g. for a time-limited job
    slot; the schedules still follow ``optim.iterations``. ``digest`` fills ``teacher_sha256``. ``knn_data``: see
    :class:`~defm_data.train.knn_monitor.KnnMonitor`.
    """
    cfg = load_config(cfg)
    return execute(cfg, out_dir, lambda ctx, strategy, out: PretrainTask(cfg, ctx, strategy, knn_data, out, digest),
                   build_loader, resume=resume, max_steps=max_steps, progress=progress)
