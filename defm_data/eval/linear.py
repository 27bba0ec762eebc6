"""Linear classification probe on frozen (cached) features, with a small DINOv2-style hyper-parameter grid.

Protocol (a shrunken version of DINOv2's ``eval/linear.py``):

* one ``nn.Linear(D, C)`` per grid point, weights ~ N(0, 0.01), bias 0; SGD with momentum 0.9, no weight decay by
  default, cosine decay of the learning rate to 0 over ``epochs`` passes of shuffled mini-batches, cross-entropy;
* the grid is (feature) x (learning rate): ``global`` (cls token / pooled C5) and, as DINOv2's ``avgpool`` option,
  ``global+pooled`` (the global feature concatenated with the mean of the dense map); all heads of one feature are
  trained together on the same batches (their losses are summed, so each head gets its own gradient);
* the grid point is chosen on a held-out split of the *train* set (``holdout`` fraction, seeded), ties going to
  the earlier grid point; the chosen head is then retrained on the whole train set and scored once on ``val``.

Everything random (split, init, shuffling) comes from one ``torch.Generator`` seeded with ``seed``: same features
and seed, same result.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .features import FEATURES, FeatureOptions, SetPaths, labelled_features
from .results import LinearProbeResult

#: 6 learning rates (DINOv2 sweeps 13 from 1e-5 to 0.1, over a far longer schedule than this probe's default)
DEFAULT_LRS: tuple[float, ...] = (1e-3, 1e-2, 3e-2, 1e-1, 3e-1, 1.0)
DEFAULT_FEATURES: tuple[str, ...] = ("global", "global+pooled")


def _topk_hits(logits: torch.Tensor, y: torch.Tensor) -> tuple[int, int]:
    pred = logits.topk(min(5, logits.shape[1]), dim=1).indices
    hit = pred == y.unsqueeze(1)
    return int(hit[:, 0].sum()), int(hit.any(dim=1).sum())


def fit_linear_heads(x: torch.Tensor, y: torch.Tensor, num_classes: int, lrs: Sequence[float], *, epochs: int,
                     batch_size: int, weight_decay: float, generator: torch.Generator) -> list[nn.Linear]:
    """Train one linear head per learning rate on (x, y), all on the same shuffled batches."""
    n, dim = x.shape
    heads = []
    for _ in lrs:
        head = nn.Linear(dim, num_classes).to(x.device)
        with torch.no_grad():
            head.weight.copy_(torch.randn(num_classes, dim, generator=generator) * 0.01)
            head.bias.zero_()
        heads.append(head)
    opt = torch.optim.SGD([{"params": h.parameters(), "lr": lr} for h, lr in zip(heads, lrs)], lr=max(lrs),
                          momentum=0.9, weight_decay=weight_decay)
    steps_per_epoch = math.ceil(n / batch_size)
    total = max(1, epochs * steps_per_epoch)
    step = 0
    for _ in range(epochs):
        order = torch.randperm(n, generator=generator).to(x.device)
        for s in range(0, n, batch_size):
            idx = order[s:s + batch_size]
            xb, yb = x[idx], y[idx]
            scale = 0.5 * (1.0 + math.cos(math.pi * step / total))  # cosine to 0
            for group, lr in zip(opt.param_groups, lrs):
                group["lr"] = lr * scale
            loss = sum(F.cross_entropy(h(xb), yb) for h in heads)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
    return heads


@torch.no_grad()
def _accuracy(head: nn.Linear, x: torch.Tensor, y: torch.Tensor) -> tuple[float, float]:
    t1, t5 = _topk_hits(head(x), y)
    return 100.0 * t1 / len(y), 100.0 * t5 / len(y)


def linear_probe(train: Mapping[str, np.ndarray], train_labels: np.ndarray, val: Mapping[str, np.ndarray],
                 val_labels: np.ndarray, *, lrs: Sequence[float] = DEFAULT_LRS, epochs: int = 100,
                 batch_size: int = 256, holdout: float = 0.1, weight_decay: float = 0.0, seed: int = 0,
                 num_classes: int | None = None, device: str | torch.device = "cpu") -> dict[str, Any]:
    """Grid search on a held-out part of train, retrain the best on all of train, score on val.

    ``train`` / ``val`` map a feature name to its (N, D) array (same names in both); the grid is every name x
    every learning rate, in the given order.
    """
    if not lrs or any(not lr > 0 for lr in lrs):
        raise ValueError(f"linear probe: learning rates must be > 0, got {list(lrs)}")
    if epochs < 1 or batch_size < 1:
        raise ValueError(f"linear probe: epochs and batch_size must be >= 1, got {epochs}, {batch_size}")
    if not 0.0 < holdout < 1.0:
        raise ValueError(f"linear probe: holdout must be in (0, 1), got {holdout}")
    if set(train) != set(val) or not train:
        raise ValueError(f"linear probe: train and val must hold the same features, got {list(train)} / {list(val)}")
    ytr = torch.as_tensor(np.asarray(train_labels, dtype=np.int64), device=device)
    yva = torch.as_tensor(np.asarray(val_labels, dtype=np.int64), device=device)
    n = ytr.shape[0]
    if (ytr < 0).any() or (yva < 0).any():
        raise ValueError("linear probe: labels must be >= 0")
    c = int(num_classes if num_classes is not None else int(max(ytr.max(), yva.max())) + 1)
    n_hold = max(1, int(round(n * holdout)))
    if n - n_hold < 1:
        raise ValueError(f"linear probe: {n} train samples are too few to hold out {n_hold}")
    g = torch.Generator().manual_seed(seed)
    perm = torch.randperm(n, generator=g).to(device)
    fit_idx, hold_idx = perm[n_hold:], perm[:n_hold]
    kw = dict(epochs=epochs, batch_size=batch_size, weight_decay=weight_decay)

    def tensor(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(a, dtype=np.float32), device=device)

    grid: list[dict[str, Any]] = []
    for name in train:
        x = tensor(train[name])
        if x.ndim != 2 or x.shape[0] != n:
            raise ValueError(f"linear probe: train feature {name!r} has shape {tuple(x.shape)}, expected ({n}, D)")
        heads = fit_linear_heads(x[fit_idx], ytr[fit_idx], c, lrs, generator=g, **kw)
        for lr, head in zip(lrs, heads):
            acc = _accuracy(head, x[hold_idx], ytr[hold_idx])[0]
            grid.append({"feature": name, "lr": float(lr), "holdout_top1": acc})
    best = max(grid, key=lambda r: r["holdout_top1"])  # max() keeps the first of equal maxima: grid order
    x_all, x_val = tensor(train[best["feature"]]), tensor(val[best["feature"]])
    head = fit_linear_heads(x_all, ytr, c, [best["lr"]], generator=torch.Generator().manual_seed(seed + 1), **kw)[0]
    top1, top5 = _accuracy(head, x_val, yva)
    return {"top1": top1, "top5": top5, "lr": best["lr"], "feature": best["feature"],
            "holdout_top1": best["holdout_top1"], "grid": grid, "epochs": epochs, "n_train": int(n),
            "n_holdout": n_hold, "n_val": int(yva.shape[0]), "num_classes": c}


def run_linear(model: Any, train_set: SetPaths, val_set: SetPaths, *, features: Sequence[str] = DEFAULT_FEATURES,
               lrs: Sequence[float] = DEFAULT_LRS, epochs: int = 100, holdout: float = 0.1, seed: int = 0,
               train_batch_size: int = 256, options: FeatureOptions | None = None,
               **feature_options: Any) -> LinearProbeResult:
    """Linear probe of ``model``'s frozen features: train on ``train_set``, top-1/top-5 on ``val_set``.

    ``train_batch_size`` is the probe's SGD batch; ``options`` / ``feature_options``
    (:class:`~defm_data.eval.features.FeatureOptions`) how the features are extracted (``batch_size`` there).
    """
    bad = [f for f in features if f not in FEATURES]
    if bad or not features:
        raise ValueError(f"unknown feature(s) {bad}; expected some of {FEATURES}")
    opts = FeatureOptions.of(options, **feature_options)
    tr, va, num_classes = labelled_features(model, train_set, val_set, opts)
    res = linear_probe({f: tr.select(f) for f in features}, tr.labels, {f: va.select(f) for f in features},
                       va.labels, lrs=lrs, epochs=epochs, batch_size=train_batch_size, holdout=holdout, seed=seed,
                       device=opts.device, num_classes=num_classes)
    return LinearProbeResult(**res, preset=tr.meta.get("preset"), cache=[tr.cache, va.cache])
