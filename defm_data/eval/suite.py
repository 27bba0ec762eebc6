"""The probes run together: :func:`evaluate_encoder` gives one table row per model, :func:`compare_presets` one
row per input preset of the same model, :func:`format_eval_table` prints rows side by side (random init vs
pretrained vs distilled)."""
from __future__ import annotations

import math
from typing import Any, Sequence

from .features import FeatureOptions, SetPaths
from .knn import run_knn
from .linear import run_linear
from .results import EvalRow
from .seg import run_seg

PROBES = ("knn", "linear", "seg")


def evaluate_encoder(model: Any, train_set: SetPaths, val_set: SetPaths, *, name: str = "model",
                     probes: Sequence[str] = PROBES, seg_train: SetPaths | None = None,
                     seg_val: SetPaths | None = None, knn_kwargs: dict[str, Any] | None = None,
                     linear_kwargs: dict[str, Any] | None = None, seg_kwargs: dict[str, Any] | None = None,
                     options: FeatureOptions | None = None, **feature_options: Any) -> EvalRow:
    """One row: the chosen probes' headline numbers and their full results in ``details``.

    ``options`` / ``feature_options`` (:class:`~defm_data.eval.features.FeatureOptions`) go to every probe; the
    ``*_kwargs`` to one probe each. The seg probe uses ``seg_train`` / ``seg_val`` when given, else the
    classification sets. Probes not run are None.
    """
    bad = [p for p in probes if p not in PROBES]
    if bad:
        raise ValueError(f"unknown probe(s) {bad}; expected some of {PROBES}")
    opts = FeatureOptions.of(options, **feature_options)
    row = EvalRow(name=name)
    if "knn" in probes:
        knn = run_knn(model, train_set, val_set, options=opts, **(knn_kwargs or {}))
        row.knn_top1, row.knn_top5, row.preset = knn.top1, knn.top5, knn.preset
        row.details["knn"] = knn
    if "linear" in probes:
        lin = run_linear(model, train_set, val_set, options=opts, **(linear_kwargs or {}))
        row.linear_top1, row.preset = lin.top1, lin.preset
        row.details["linear"] = lin
    if "seg" in probes:
        seg = run_seg(model, seg_train or train_set, seg_val or val_set, options=opts, **(seg_kwargs or {}))
        row.seg_miou, row.preset = seg.miou, seg.preset
        row.details["seg"] = seg
    return row


def compare_presets(model: Any, train_set: SetPaths, val_set: SetPaths, *,
                    presets: Sequence[str] = ("defm", "rgb_minmax"), probes: Sequence[str] = ("knn", "linear"),
                    name: str = "model", **kwargs: Any) -> list[EvalRow]:
    """One row per preset: :func:`evaluate_encoder` with that input preset, everything else equal (``kwargs`` go
    to :func:`evaluate_encoder`: size, cache_dir, seg_train/seg_val, the per-probe kwargs, ...)."""
    if not presets:
        raise ValueError("compare_presets: give at least one preset")
    return [evaluate_encoder(model, train_set, val_set, preset=p, probes=probes, name=f"{name} [{p}]", **kwargs)
            for p in presets]


def format_eval_table(rows: Sequence[EvalRow]) -> str:
    """Plain-text table of :func:`evaluate_encoder` rows: Model | Preset | kNN top-1 | kNN top-5 | Linear | mIoU,
    and CKA to the teacher (global | dense) when a row has it."""
    head = ["Model", "Preset", "kNN top-1", "kNN top-5", "Linear top-1", "Seg mIoU"]
    with_cka = any(r.teacher_cka is not None for r in rows)
    if with_cka:
        head += ["CKA to teacher", "dense CKA"]

    def num(v: Any) -> str:
        return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f}"

    def values(r: EvalRow) -> tuple[Any, ...]:
        base = (r.knn_top1, r.knn_top5, r.linear_top1, r.seg_miou)
        return base + ((r.teacher_cka, r.teacher_cka_dense) if with_cka else ())

    body = [[r.name, str(r.preset or "-"), *(num(v) for v in values(r))] for r in rows]
    widths = [max(len(head[i]), *(len(b[i]) for b in body)) if body else len(head[i]) for i in range(len(head))]

    def line(cells: list[str]) -> str:
        return "  ".join(c.ljust(widths[i]) if i < 2 else c.rjust(widths[i]) for i, c in enumerate(cells))

    return "\n".join([line(head), "  ".join("-" * w for w in widths), *(line(b) for b in body)])
