"""The distillation task on the training scaffold: one batch → teacher targets (once) → for each student its
schedules, forward, losses, backward and optimiser step (:meth:`StudentRun.step`), then its EMA update.

Checkpoints hold every student's model, EMA, optimiser and scaler and the teacher's digest, so resume is exact and
a resumed run refuses a different teacher. DDP across ranks (each student wrapped separately; the teacher
replicated; Sinkhorn-Knopp sums all-reduced); FSDP is not offered (students are small; the teacher is frozen).
"""
from __future__ import annotations

import contextlib
import copy
import os
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import Tensor, nn

from ...models.encoder import Encoder
from ...models.exports import export_encoder
from ...models.measure import count_parameters, state_digest
from ...stream.plan import derive
from ..batches import BuildLoader
from ..config import ConfigError, merge_into
from ..distributed import DistContext, autocast_context, make_scaler, resolve_precision
from ..scaffold import Progress, StepOutput, execute
from ..summary import DistillSummary, KnnResult, StudentSummary, TeacherSummary
from .config import load_distill_config, parse_students
from .crops import CropPlan, check_batch, crop_plan, resize_crops, sample_patches
from .data import mixture_loader
from .knn import KnnSets
from .losses import DistillLosses
from .students import StudentRun, build_student, student_kind, student_param_groups, student_schedules
from .teacher import FrozenTeacher, build_teacher, teacher_targets


class DistillTask:
    """The frozen teacher, the students' runs and the crop plan; see the module docstring."""

    kind = "distill"

    def __init__(self, cfg: dict[str, Any], ctx: DistContext, teacher: Any, strategy: str,
                 knn_data: Mapping[str, Any] | None, out: Path):
        self.cfg, self.ctx, self.strategy, self.out = cfg, ctx, strategy, out
        self.seed = int(cfg["train"]["seed"])
        self.precision = resolve_precision(cfg["compute"]["precision"], ctx.device)
        self.teacher: FrozenTeacher = build_teacher(cfg, teacher).to(ctx.device)
        cfg["teacher"]["preset"] = self.teacher.preset
        self.digest = state_digest(self.teacher)
        specs = parse_students(cfg)
        kinds = [student_kind(s) for s in specs]
        vit_patches = [int(s.options.get("patch_size", 14)) for s, k in zip(specs, kinds) if k == "vit"]
        self.plan: CropPlan = crop_plan(cfg, self.teacher, kinds, vit_patches)
        p = self.plan
        cfg["crops"].update(global_size=p.teacher_global, cnn_global_size=p.cnn_global, cnn_local_size=p.cnn_local,
                            loader_global_size=p.loader_global, loader_local_size=p.loader_local,
                            teacher_grid=p.teacher_grid)
        self.runs = [self._student_run(spec) for spec in specs]
        self.base_schedules = student_schedules(cfg, cfg["optim"])
        self.losses = DistillLosses(cfg)
        self.knn_sets = KnnSets(knn_data, self.teacher.preset, cfg["train"]) if knn_data is not None else None
        self.exports: dict[str, str] = {}

    def autocast(self) -> contextlib.AbstractContextManager:
        return autocast_context(self.ctx.device, self.precision)

    def _student_run(self, spec: Any) -> StudentRun:
        ctx = self.ctx
        m = build_student(spec, self.cfg, self.teacher, self.plan, self.seed).to(ctx.device)
        o = copy.deepcopy(self.cfg["optim"])
        merge_into(o, spec.optim, f"student {spec.id} optim")
        fwd: nn.Module = m
        if self.strategy == "ddp":
            from torch.nn.parallel import DistributedDataParallel as DDP

            ids = [ctx.device.index] if ctx.device.type == "cuda" else None
            # only the F/16 map is supervised: the BiFPN's P3/P5 convs (and a ViT's mask token) get no gradient
            fwd = DDP(m, device_ids=ids, broadcast_buffers=False, find_unused_parameters=True)
        ema = copy.deepcopy(m.backbone).requires_grad_(False).eval()
        opt = torch.optim.AdamW(student_param_groups(m, o), lr=0.0,
                                betas=(float(o["adamw_beta1"]), float(o["adamw_beta2"])))
        return StudentRun(spec, m, fwd, ema, opt, make_scaler(self.precision, ctx.device, "none"),
                          student_schedules(self.cfg, o), o)

    # -- checkpoint ----------------------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        students = {r.spec.id: {"model": r.model.state_dict(), "ema": r.ema.state_dict(),
                                "optimizer": r.opt.state_dict(),
                                "scaler": r.scaler.state_dict() if r.scaler is not None else {}} for r in self.runs}
        return {"students": students, "teacher_digest": self.digest, "teacher_source": self.teacher.source}

    def load_state(self, state: Mapping[str, Any], ckpt: Path) -> None:
        if state["teacher_digest"] != self.digest:
            raise ValueError(f"{ckpt}: this run was distilled from another teacher ({state.get('teacher_source')}, "
                             f"sha256 {state['teacher_digest'][:12]}) than {self.teacher.source} "
                             f"({self.digest[:12]}); use a new output directory or resume=False")
        saved = state["students"]
        ids = [r.spec.id for r in self.runs]
        if sorted(saved) != sorted(ids):
            raise ValueError(f"{ckpt}: checkpoint students {sorted(saved)} differ from the config's {sorted(ids)}")
        for r in self.runs:
            st = saved[r.spec.id]
            r.model.load_state_dict(st["model"])
            r.ema.load_state_dict(st["ema"])
            r.opt.load_state_dict(st["optimizer"])
            if r.scaler is not None and st.get("scaler"):
                r.scaler.load_state_dict(st["scaler"])

    # -- step ----------------------------------------------------------------------------------------------
    def step(self, it: int, batch: Mapping[str, Any]) -> StepOutput:
        c, dev = self.cfg["crops"], self.ctx.device
        ng, nl = int(c["n_global"]), int(c["n_local"])
        g_src = batch["global_crops"].to(dev, non_blocking=True)
        l_src = batch["local_crops"].to(dev, non_blocking=True) if nl else None
        check_batch(g_src, l_src, self.plan, ng, nl)
        temp = self.base_schedules.teacher_temp(it)
        views: dict[tuple[str, int], Tensor] = {}

        def view(kind: str, size: int) -> Tensor:
            if (kind, size) not in views:
                views[(kind, size)] = resize_crops(g_src if kind == "g" else l_src, size)  # type: ignore[arg-type]
            return views[(kind, size)]

        gen = torch.Generator().manual_seed(derive(self.seed, "ibot-patches", it, self.ctx.rank))
        pidx = sample_patches(g_src.shape[0], self.plan.teacher_grid ** 2, float(self.cfg["ibot"]["patch_fraction"]),
                              gen)
        if pidx is not None:
            pidx = pidx.to(dev)
        cls_t, patch_t = teacher_targets(self.teacher, view("g", self.plan.teacher_global), temp,
                                         int(self.cfg["sinkhorn_iterations"]), self.autocast, pidx)
        values: dict[str, Tensor] = {}
        scalars: dict[str, float] = {}
        for r in self.runs:
            vals, sch = r.step(it, view("g", r.model.global_size), view("l", r.model.local_size) if nl else None,
                               pidx, cls_t, patch_t, self.losses, self.autocast)
            values.update({f"{r.spec.id}/{k}": v for k, v in vals.items()})
            scalars.update({f"{r.spec.id}/lr": sch["lr"], f"{r.spec.id}/wd": sch["wd"],
                            f"{r.spec.id}/ema_momentum": sch["momentum"]})
        scalars["teacher_temp"] = temp
        return StepOutput(values, scalars)

    def logged(self, values: Mapping[str, float], scalars: Mapping[str, float]) -> dict[str, str]:
        both = {**values, **scalars}
        for r in self.runs:
            pre = f"{r.spec.id}/"
            r.last = {k[len(pre):]: v for k, v in both.items() if k.startswith(pre)}
        return {r.spec.id: f"{values[f'{r.spec.id}/loss']:.3f}" for r in self.runs}

    # -- evaluation and export -----------------------------------------------------------------------------
    def evaluate(self, it: int) -> tuple[dict[str, Any], str] | None:
        if self.knn_sets is None or not self.ctx.is_main:
            return None
        rec: dict[str, Any] = {"iter": it}
        for r in self.runs:
            enc = Encoder(r.ema, kind=r.model.kind, name=r.spec.id, input_size=r.model.global_size).eval()
            k = self.knn_sets.monitor(r.model.global_size)(enc, device=self.ctx.device, autocast=self.autocast)
            r.knn.append(KnnResult(it, k["knn_top1"], k["knn_top5"]))
            rec.update({f"{r.spec.id}/{n}": v for n, v in k.items()})
        return rec, f"kNN @ {it}: " + "  ".join(f"{r.spec.id} {r.knn[-1].knn_top1:.1f}" for r in self.runs)

    def export(self, done: int, finished: bool) -> None:
        if not self.ctx.is_main:
            return
        t = self.teacher
        for r in self.runs:
            path = export_encoder(self.out / "export" / r.spec.id, r.ema, name=r.spec.name, preset=t.preset,
                                  input_size=r.model.global_size,
                                  meta={"student": r.spec.id, "iteration": done, "finished": finished,
                                        "teacher": t.source, "teacher_sha256": self.digest,
                                        "teacher_heads": t.heads_origin,
                                        "crops": {"global": r.model.global_size, "local": r.model.local_size}})
            self.exports[r.spec.id] = str(path.parent)

    def summary(self, p: Progress, seconds: float) -> DistillSummary:
        t, ctx = self.teacher, self.ctx
        students = {r.spec.id: StudentSummary(name=r.spec.name, kind=r.model.kind, params=count_parameters(r.ema),
                                              global_size=r.model.global_size, local_size=r.model.local_size,
                                              export=self.exports.get(r.spec.id), last=r.last, knn=r.knn)
                    for r in self.runs}
        teacher = TeacherSummary(source=t.source, sha256=self.digest, heads=t.heads_origin, preset=t.preset,
                                 img_size=self.plan.teacher_global, grid=self.plan.teacher_grid)
        return DistillSummary(out_dir=str(self.out), start_iteration=p.start_iteration, iteration=p.iteration,
                              total_iterations=p.total_iterations, finished=p.finished, steps=p.steps,
                              seconds=seconds, loop_seconds=p.loop_seconds, iters_per_s=p.iters_per_s,
                              checkpoint=str(p.checkpoint) if p.checkpoint else None, rank=ctx.rank,
                              world_size=ctx.world_size, strategy=self.strategy, device=str(ctx.device),
                              teacher=teacher, teacher_forwards=t.forward_count, plan=dict(self.plan.__dict__),
                              students=students)


def distill(cfg: Mapping[str, Any] | str, build_loader: BuildLoader | None, out_dir: str | os.PathLike, *,
            teacher: Any = None, resume: bool = True, knn_data: Mapping[str, Any] | None = None,
            max_steps: int | None = None, progress: bool | None = None) -> DistillSummary:
    """Distil the frozen ``teacher`` into every student of ``cfg``; returns a :class:`DistillSummary`.

    ``cfg``: a config name / path / mapping (:func:`load_distill_config`). ``build_loader(cfg, rank, world)`` as in
    :func:`~defm_data.train.trainer.train` (None: :func:`mixture_loader` over ``cfg["data"]["mixture"]``); its
    crops must be ``crops.loader_global_size`` / ``loader_local_size``. ``teacher``: a path, a
    :class:`FrozenTeacher`, a bare ViT (random heads), or None for ``teacher.path``. ``max_steps`` stops this
    invocation early (with a checkpoint and an export); the schedules still follow ``optim.iterations``.
    """
    cfg = load_distill_config(cfg)  # a mapping is re-validated over the defaults (and copied)
    if build_loader is None:
        mixture = (cfg.get("data") or {}).get("mixture")
        if not mixture:
            raise ConfigError("no build_loader and no data.mixture: pass a loader or set data.mixture=PATH")
        build_loader = mixture_loader(mixture)
    return execute(cfg, out_dir, lambda ctx, strategy, out: DistillTask(cfg, ctx, teacher, strategy, knn_data, out),
                   build_loader, resume=resume, max_steps=max_steps, progress=progress)
