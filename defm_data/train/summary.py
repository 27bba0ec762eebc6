"""Typed results of a training run: what :func:`~defm_data.train.trainer.train` and
:func:`~defm_data.train.distill.distill` return (``dataclasses.asdict`` gives the plain-dict form)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class KnnResult:
    """One kNN evaluation: after ``iter`` steps (0 = at initialisation), top-1 / top-5 in percent."""

    iter: int
    knn_top1: float
    knn_top5: float


@dataclass(kw_only=True)
class RunSummary:
    """What every run reports: where it started and stopped, how fast, where its checkpoint is, how it ran."""

    out_dir: str
    start_iteration: int
    iteration: int
    total_iterations: int
    finished: bool
    steps: int
    seconds: float
    loop_seconds: float
    iters_per_s: float
    checkpoint: str | None
    rank: int
    world_size: int
    strategy: str
    device: str

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(kw_only=True)
class TrainSummary(RunSummary):
    """A pretraining run: the last logged losses, the teacher's kNN curve, the backbone export."""

    last: dict[str, float] = field(default_factory=dict)
    knn: list[KnnResult] = field(default_factory=list)
    export: str | None = None
    teacher_sha256: str | None = None  # only when asked for (train(digest=True))


@dataclass(kw_only=True)
class TeacherSummary:
    source: str
    sha256: str
    heads: str  # "checkpoint" | "random"
    preset: str
    img_size: int
    grid: int


@dataclass(kw_only=True)
class StudentSummary:
    """One distilled student: its network, crop sizes, export, last logged values and kNN curve (of its EMA)."""

    name: str
    kind: str
    params: int
    global_size: int
    local_size: int
    export: str | None
    last: dict[str, float] = field(default_factory=dict)
    knn: list[KnnResult] = field(default_factory=list)


@dataclass(kw_only=True)
class DistillSummary(RunSummary):
    """A distillation run: the teacher, how often it ran, the crop plan, and every student."""

    teacher: TeacherSummary
    teacher_forwards: int
    plan: dict[str, int]
    students: dict[str, StudentSummary]
