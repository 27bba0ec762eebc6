"""Per-iteration schedules (DINOv2's CosineScheduler semantics, computed in closed form).

``CosineScheduler(base, final, total_iters, warmup_iters, start_warmup_value, freeze_iters)``:

* ``it < freeze_iters``: 0 (used to hold the last layer still);
* next ``warmup_iters`` steps: linear from ``start_warmup_value`` to ``base`` *inclusive* (numpy linspace
  semantics: the last warm-up step already equals ``base``);
* then cosine from ``base`` to ``final`` over the remaining ``n = total − warmup − freeze`` steps,
  ``final + ½(base − final)(1 + cos(π·k/n))`` for k = 0 … n−1;
* ``it ≥ total_iters``: ``final``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping


@dataclass(frozen=True)
class CosineScheduler:
    base_value: float
    final_value: float
    total_iters: int
    warmup_iters: int = 0
    start_warmup_value: float = 0.0
    freeze_iters: int = 0

    def __post_init__(self) -> None:
        if min(self.total_iters, self.warmup_iters, self.freeze_iters) < 0:
            raise ValueError(f"schedule lengths must be >= 0: {self}")
        if self.warmup_iters + self.freeze_iters > self.total_iters:
            raise ValueError(f"warm-up ({self.warmup_iters}) + freeze ({self.freeze_iters}) exceed the schedule "
                             f"length ({self.total_iters})")

    def __call__(self, it: int) -> float:
        if it >= self.total_iters:
            return float(self.final_value)
        if it < self.freeze_iters:
            return 0.0
        k = it - self.freeze_iters
        if k < self.warmup_iters:
            if self.warmup_iters == 1:
                return float(self.start_warmup_value)
            frac = k / (self.warmup_iters - 1)
            return float(self.start_warmup_value + (self.base_value - self.start_warmup_value) * frac)
        k -= self.warmup_iters
        n = self.total_iters - self.warmup_iters - self.freeze_iters
        return float(self.final_value + 0.5 * (self.base_value - self.final_value) * (1 + math.cos(math.pi * k / n)))

    __getitem__ = __call__


def scaled_lr(optim: Mapping[str, Any], batch_size_global: int) -> float:
    """The peak learning rate: ``base_lr`` as given, or × √(B/1024) under DINOv2's ``sqrt_wrt_1024`` rule."""
    rule = optim.get("scaling_rule", "none")
    if rule == "none":
        return float(optim["base_lr"])
    if rule == "sqrt_wrt_1024":
        return float(optim["base_lr"]) * math.sqrt(batch_size_global / 1024.0)
    raise ValueError(f"unknown optim.scaling_rule {rule!r}; expected 'none' or 'sqrt_wrt_1024'")


@dataclass(frozen=True)
class Schedules:
    lr: CosineScheduler
    last_layer_lr: CosineScheduler
    weight_decay: CosineScheduler
    momentum: CosineScheduler
    teacher_temp: CosineScheduler

    def at(self, it: int) -> dict[str, float]:
        return {"lr": self.lr(it), "last_layer_lr": self.last_layer_lr(it), "wd": self.weight_decay(it),
                "momentum": self.momentum(it), "teacher_temp": self.teacher_temp(it)}


def build_schedules(cfg: Mapping[str, Any]) -> Schedules:
    """All five schedules from a training config (see :mod:`defm_data.train.config`)."""
    o, t = cfg["optim"], cfg["teacher"]
    total = int(o["iterations"])
    peak = scaled_lr(o, int(cfg["train"]["batch_size_global"]))
    lr = CosineScheduler(peak, float(o["min_lr"]), total, int(o["warmup_iters"]), 0.0)
    freeze = min(int(o["freeze_last_layer_iters"]), total)
    # DINOv2 zeroes the first `freeze` entries of the lr schedule for the last layer (warm-up included)
    last = _FrozenStart(lr, freeze)
    wd = CosineScheduler(float(o["weight_decay"]), float(o["weight_decay_end"]), total)
    mom = CosineScheduler(float(t["momentum_teacher"]), float(t["final_momentum_teacher"]), total)
    warm = int(t["warmup_teacher_temp_iters"])
    temp = CosineScheduler(float(t["teacher_temp"]), float(t["teacher_temp"]), warm, warm,
                           float(t["warmup_teacher_temp"]))
    return Schedules(lr, last, wd, mom, temp)  # type: ignore[arg-type]


@dataclass(frozen=True)
class _FrozenStart:
    """``inner(it)`` but 0 for the first ``freeze_iters`` iterations."""

    inner: CosineScheduler
    freeze_iters: int

    def __call__(self, it: int) -> float:
        return 0.0 if it < self.freeze_iters else self.inner(it)

    __getitem__ = __call__
