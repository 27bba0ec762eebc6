"""Depth near-duplicates: recall and precision against ε for a descriptor (and a trained encoder when given).

Base frames come from the synthetic renderer (``defm_data/convert/sources/synth.py``, 160 × 128, the three
regimes, the dominant object's class fixed per frame). Each base gets five depth-specific near-duplicates:

* ``camera``: the camera moved by 2 cm and turned by 1° about a random axis (the frame back-projected with its
  intrinsics, moved, projected again with a z-buffer; what nothing lands on is a hole, as in a real re-render);
* ``noise``: 2 mm of Gaussian noise on every valid pixel;
* ``holes``: 5 % of the pixels invalid, in small blobs;
* ``crop``: a 90 % crop at a random place, rescaled back to the full size (nearest);
* ``scale``: depth × 1.03 or × 0.97 (a calibration error),

and one hard negative: the same layout (camera, floor, walls, distractors) with another dominant object. A
pair counts as a duplicate when ``1 − cos < ε``. Recall: the share of near-duplicates found, per change and in
all; false positives: the share of hard negatives taken for duplicates; precision over all pairs.

Run: ``python benchmarks/bench_curate_depth.py [--frames 300] [--encoder RUN_OR_EXPORT | --pretrain ITERS]``.
``--pretrain ITERS`` first pretrains the demo's tiny ViT (DINO + iBOT + KoLeo, ``make demo``'s step 5) on the demo
sets in ``--data`` (generated there when missing) for ``ITERS`` steps into ``--work``, and measures its cls token
beside the thumbnail.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from defm_data.convert.sources.synth import REGIMES, SHAPES, render

CHANGES = ("camera", "noise", "holes", "crop", "scale")
EPS = (0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2)
#: an encoder's global features may sit much closer together than thumbnails do (a ViT at random init puts
#: everything within 1e-3): its table spans the finer scale too
EPS_WIDE = (1e-5, 1e-4, 1e-3) + EPS
#: recall targets of the table that compares descriptors whatever their scale (ε chosen to reach each)
RECALLS = (0.5, 0.8, 0.9, 0.95, 0.99)


def _rotation(axis: np.ndarray, deg: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(deg)
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def moved(depth: np.ndarray, fx: float, fy: float, cx: float, cy: float, rng: np.random.Generator) -> np.ndarray:
    h, w = depth.shape
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    pts = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], 1)
    r = _rotation(rng.standard_normal(3), 1.0)
    t = rng.standard_normal(3)
    t *= 0.02 / np.linalg.norm(t)
    q = pts @ r.T + t
    ok = q[:, 2] > 1e-3
    q = q[ok]
    pu = np.round(q[:, 0] / q[:, 2] * fx + cx).astype(np.int64)
    pv = np.round(q[:, 1] / q[:, 2] * fy + cy).astype(np.int64)
    inside = (pu >= 0) & (pu < w) & (pv >= 0) & (pv < h)
    out = np.full(h * w, np.inf)
    np.minimum.at(out, pv[inside] * w + pu[inside], q[inside, 2])
    out[~np.isfinite(out)] = 0.0
    return out.reshape(h, w).astype(np.float32)


def holes(depth: np.ndarray, rng: np.random.Generator, share: float = 0.05) -> np.ndarray:
    d = depth.copy()
    h, w = d.shape
    mask = np.zeros((h, w), np.uint8)
    while mask.mean() < share:
        cv2.circle(mask, (int(rng.integers(w)), int(rng.integers(h))), int(rng.integers(1, 4)), 1, -1)
    d[mask > 0] = 0.0
    return d


def crop(depth: np.ndarray, rng: np.random.Generator, keep: float = 0.9) -> np.ndarray:
    h, w = depth.shape
    ch, cw = int(h * keep), int(w * keep)
    y, x = int(rng.integers(h - ch + 1)), int(rng.integers(w - cw + 1))
    return cv2.resize(depth[y:y + ch, x:x + cw], (w, h), interpolation=cv2.INTER_NEAREST)


def variants(i: int, seed: int = 0) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray]:
    regime = REGIMES[i % len(REGIMES)]
    label = i % len(SHAPES)
    base = render(seed, regime, i, label=label)
    other = render(seed, regime, i, label=(label + 1 + i // len(SHAPES) % (len(SHAPES) - 1)) % len(SHAPES))
    rng = np.random.default_rng([seed, i])
    d = base.depth
    noisy = np.where(d > 0, d + rng.normal(0, 0.002, d.shape), 0).astype(np.float32)
    out = {"camera": moved(d, base.fx, base.fy, base.cx, base.cy, rng), "noise": noisy, "holes": holes(d, rng),
           "crop": crop(d, rng), "scale": (d * (1.03 if rng.random() < 0.5 else 0.97)).astype(np.float32)}
    return d, out, other.depth


def _thumbnail():
    from defm_data.curate.thumbnail import thumbnails

    return lambda frames: thumbnails(frames)


def _encoder(path_or_encoder):
    import torch

    from defm_data import load_encoder
    from defm_data.data.transforms import prepare_input

    enc = load_encoder(path_or_encoder) if isinstance(path_or_encoder, str) else path_or_encoder
    enc.eval()

    def embed(frames: list[np.ndarray]) -> np.ndarray:
        x = prepare_input(frames, enc.input_size, enc.preset)
        with torch.no_grad():
            return enc.features(x)[0].numpy().astype(np.float32)
    return embed


def report(name: str, embed, frames: int, eps_grid: tuple[float, ...] = EPS) -> None:
    pos: dict[str, list[float]] = {c: [] for c in CHANGES}
    neg: list[float] = []
    for i in range(frames):
        base, var, other = variants(i)
        e = embed([base] + [var[c] for c in CHANGES] + [other])
        e = e / np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-12)
        for c, v in zip(CHANGES, e[1:-1]):
            pos[c].append(1 - float(e[0] @ v))
        neg.append(1 - float(e[0] @ e[-1]))
    dist = {c: np.asarray(v) for c, v in pos.items()}
    neg_d = np.asarray(neg)
    allpos = np.concatenate(list(dist.values()))
    print(f"\n{name}, {frames} base frames, {len(allpos)} near-duplicates, {len(neg_d)} hard negatives")
    print("| ε | " + " | ".join(f"recall {c}" for c in CHANGES) + " | recall (all) | false positives | precision |")
    print("| ---: " * (len(CHANGES) + 4) + "|")
    def row(eps: float) -> str:
        rec = [float((dist[c] < eps).mean()) for c in CHANGES]
        tp, fp = int((allpos < eps).sum()), int((neg_d < eps).sum())
        prec = tp / (tp + fp) if tp + fp else float("nan")
        return (" | ".join(f"{r:.3f}" for r in rec) +
                f" | {tp / len(allpos):.3f} | {fp / len(neg_d):.3f} | {prec:.3f} |")

    for eps in eps_grid:
        print(f"| {eps:g} | " + row(eps))
    # at equal recall (ε the smallest that finds that share of all near-duplicates): comparable across scales
    print("\n| recall target | ε | " + " | ".join(f"recall {c}" for c in CHANGES) +
          " | recall (all) | false positives | precision |")
    print("| ---: " * (len(CHANGES) + 5) + "|")
    ranked = np.sort(allpos)
    for r in RECALLS:
        eps = float(np.nextafter(ranked[min(len(ranked) - 1, int(np.ceil(r * len(ranked))) - 1)], np.inf))
        print(f"| {r} | {eps:.2e} | " + row(eps))
    print("median 1 − cos: " + ", ".join(f"{c} {np.median(dist[c]):.4f}" for c in CHANGES) +
          f", hard negative {np.median(neg_d):.4f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--encoder", default=None, help="a trained encoder for load_encoder (our run or export)")
    ap.add_argument("--pretrain", type=int, default=0, metavar="ITERS",
                    help="pretrain the demo's tiny ViT this many steps on the demo sets and measure it")
    ap.add_argument("--data", type=Path, default=Path("demo_out"), help="a `make demo` output (for --pretrain)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench-curate"), help="where --pretrain trains")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    a = ap.parse_args()
    import torch

    torch.set_num_threads(a.threads)
    if a.pretrain:

        from _demo_data import tiny_encoder

        torch.manual_seed(0)
        t0 = time.perf_counter()
        a.encoder = str(tiny_encoder(a.data, a.work / f"tiny_vit_{a.pretrain}", a.pretrain))
        print(f"pretraining: {time.perf_counter() - t0:.0f} s")
    report("thumbnail (16 × 16 log-depth)", _thumbnail(), a.frames)
    if a.encoder:
        report(f"encoder {a.encoder}", _encoder(a.encoder), a.frames, EPS_WIDE)
    if a.pretrain:  # the same architecture untrained: what the pretraining added
        from defm_data import load_encoder
        from defm_data.models.checkpoints import pretrain_vit_config
        from defm_data.models.encoder import Encoder
        from defm_data.models.vit import build_vit
        from defm_data.train.config import load_config

        trained = load_encoder(a.encoder)
        torch.manual_seed(0)
        vit = build_vit(pretrain_vit_config(load_config("tiny"), drop_path=0.0)).eval()
        report("the same tiny ViT at random init", _encoder(Encoder(vit, name="vit random", preset=trained.preset,
                                                                    input_size=trained.input_size)), a.frames, EPS_WIDE)


if __name__ == "__main__":
    main()
