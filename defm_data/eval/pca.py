"""PCA images of dense features: the first three principal components as RGB, background removed via PC1.

For a batch of frames (one fit across the whole batch, so colours are comparable between images):

1. the dense maps (N, h, w, C) of every frame are stacked into (N·h·w, C) patches; PCA (centred SVD in float64) is
   fitted on *all* patches and each patch's first-component score ``z`` is taken in units of its standard deviation;
2. foreground = ``z > threshold`` (``foreground="positive"``) or ``-z > threshold`` (``"negative"``); ``"auto"``
   takes whichever side holds fewer patches (ties: positive), since the object of interest usually covers less of
   a frame than floor and walls. The sign of a principal component is arbitrary, hence the choice;
3. PCA is refitted on the foreground patches only (fewer than 4 foreground patches: on all patches, reported as
   ``fell_back``); their three scores are mapped to RGB by a per-channel min-max over the batch's foreground
   patches; background patches are black. ``remove_background=False`` skips steps 1–2 (every patch foreground).

Component signs are fixed (the largest-magnitude loading of each component is positive) so a run is reproducible.
:func:`write_pca_grid` draws each frame's colour-mapped depth next to its PCA image (patch cells upsampled with
nearest to the frame's aspect) and writes a PNG.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from ..convert.sources.depthio import DEPTH_SUFFIXES, read_depth_file
from ..format.manifest import MANIFEST_NAME
from ..sets.preview import colorize
from ..sets.reader import iter_samples
from ..models.encoder import as_encoder
from .features import FeatureOptions, InputPipeline, encode_batches

FOREGROUND = ("auto", "positive", "negative")
MIN_FOREGROUND = 4


@dataclass
class PcaImages:
    rgb: np.ndarray  # (N, h, w, 3) float32 in [0, 1], background 0
    foreground: np.ndarray  # (N, h, w) bool
    pc1: np.ndarray  # (N, h, w) float32: first-fit PC1 score / its std (oriented so foreground is > threshold)
    components: np.ndarray  # (3, C) components of the fit that made the colours
    explained_ratio: np.ndarray  # (3,) their share of that fit's variance
    fell_back: bool = False


def pca_fit(x: np.ndarray, n_components: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean (C,), components (n, C) with fixed signs, explained-variance ratio (n,)) of the rows of ``x``."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] < 2:
        raise ValueError(f"PCA needs at least 2 rows of (M, C) features, got shape {x.shape}")
    mean = x.mean(axis=0)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    k = min(n_components, vt.shape[0])
    comps = vt[:k].copy()
    flip = np.sign(comps[np.arange(k), np.abs(comps).argmax(axis=1)])
    comps *= np.where(flip == 0, 1.0, flip)[:, None]
    var = s ** 2
    ratio = var[:k] / var.sum() if var.sum() > 0 else np.zeros(k)
    if k < n_components:  # fewer channels than components: pad with zero components
        comps = np.vstack([comps, np.zeros((n_components - k, x.shape[1]))])
        ratio = np.concatenate([ratio, np.zeros(n_components - k)])
    return mean, comps, ratio


def pca_rgb(dense: np.ndarray, *, remove_background: bool = True, threshold: float = 0.0,
            foreground: str = "auto") -> PcaImages:
    """RGB images of dense features (N, h, w, C) following steps 1–3 of the module docstring."""
    if foreground not in FOREGROUND:
        raise ValueError(f"foreground must be one of {FOREGROUND}, got {foreground!r}")
    dense = np.asarray(dense)
    if dense.ndim != 4:
        raise ValueError(f"dense features must be (N, h, w, C), got shape {dense.shape}")
    n, h, w, c = dense.shape
    x = dense.reshape(-1, c).astype(np.float64)
    mean, comps, _ = pca_fit(x, 1)
    s1 = (x - mean) @ comps[0]
    sd = s1.std()
    z = s1 / sd if sd > 0 else np.zeros_like(s1)
    if remove_background:
        pos, neg = int((z > threshold).sum()), int((-z > threshold).sum())
        if foreground == "negative" or (foreground == "auto" and neg < pos):
            z = -z
        fg = z > threshold
    else:
        fg = np.ones_like(z, dtype=bool)
    fell_back = int(fg.sum()) < MIN_FOREGROUND
    fit_rows = x if fell_back else x[fg]
    mean2, comps2, ratio2 = pca_fit(fit_rows, 3)
    scores = (x - mean2) @ comps2.T  # (M, 3)
    ref = scores if fell_back else scores[fg]
    lo, hi = ref.min(axis=0), ref.max(axis=0)
    rgb = np.clip((scores - lo) / np.where(hi > lo, hi - lo, 1.0), 0.0, 1.0)
    if not fell_back:
        rgb[~fg] = 0.0
    return PcaImages(rgb=rgb.reshape(n, h, w, 3).astype(np.float32), foreground=fg.reshape(n, h, w),
                     pc1=z.reshape(n, h, w).astype(np.float32), components=comps2.astype(np.float32),
                     explained_ratio=ratio2.astype(np.float32), fell_back=fell_back)


def dense_of(model: Any, depths: Sequence[np.ndarray], options: FeatureOptions | None = None,
             **feature_options: Any) -> np.ndarray:
    """(N, h, w, C) float32 dense features of metric depth frames (through the encoder's input path)."""
    if not depths:
        raise ValueError("PCA: no depth frames given")
    opts = FeatureOptions.of(options, **feature_options)
    encoder = as_encoder(model, preset=opts.preset, kind=opts.kind)
    pipeline = InputPipeline(encoder, opts)
    n = int(opts.batch_size)
    batches = (pipeline(depths[i:i + n]) for i in range(0, len(depths), n))
    return np.concatenate([d for _, _, d in encode_batches(encoder, batches, device=opts.device, dense=True)])


def load_depth_inputs(paths: Sequence[str | Path], *, count: int = 8, divisor: float = 1000.0
                      ) -> tuple[list[np.ndarray], list[str]]:
    """Metric depth frames and their names from converted sets (the first ``count`` samples of each) and/or depth
    files (``.png/.npy/.pfm/.tif/.pgm``; integer codes are divided by ``divisor`` — 1000 for millimetres, 100 for
    the release's centimetre PNGs — float files are taken as metres). A folder that is not a set contributes its
    depth files in sorted order (at most ``count``)."""
    if not divisor > 0:
        raise ValueError(f"divisor must be > 0, got {divisor}")
    depths: list[np.ndarray] = []
    names: list[str] = []

    def add_file(f: Path) -> None:
        raw = read_depth_file(f)
        d = raw.astype(np.float32) / np.float32(divisor) if raw.dtype.kind in "ui" else raw.astype(np.float32)
        if d.ndim != 2:
            raise ValueError(f"{f}: expected a single-channel depth image, got shape {d.shape}")
        d[~np.isfinite(d) | (d < 0)] = 0.0
        depths.append(d)
        names.append(f.name)

    for p in map(Path, paths):
        if (p / MANIFEST_NAME).exists() or (p.is_file() and p.name == MANIFEST_NAME):
            for i, s in enumerate(iter_samples(p)):
                if i >= count:
                    break
                depths.append(np.asarray(s["depth"], dtype=np.float32))
                names.append(s["key"])
        elif p.is_dir():
            files = sorted(f for f in p.iterdir() if f.suffix.lower() in DEPTH_SUFFIXES)[:count]
            if not files:
                raise FileNotFoundError(f"{p}: neither a converted set (no {MANIFEST_NAME}) "
                                        "nor a folder of depth files")
            for f in files:
                add_file(f)
        elif p.is_file():
            add_file(p)
        else:
            raise FileNotFoundError(f"{p}: no such set, folder or depth file")
    if not depths:
        raise ValueError("PCA: the inputs hold no depth frames")
    return depths, names


def write_pca_grid(depths: Sequence[np.ndarray], result: PcaImages, out: str | Path, *, tile: int = 192,
                   cols: int = 2, gap: int = 4) -> Path:
    """PNG grid of (colour-mapped depth | PCA image) pairs, ``cols`` pairs per row; returns the path."""
    if len(depths) != result.rgb.shape[0]:
        raise ValueError(f"PCA grid: {len(depths)} frames but {result.rgb.shape[0]} PCA images")
    pairs = []
    for d, rgb in zip(depths, result.rgb):
        h, w = d.shape
        scale = tile / max(h, w)
        th, tw = max(1, round(h * scale)), max(1, round(w * scale))
        left = cv2.resize(colorize(d), (tw, th), interpolation=cv2.INTER_NEAREST)
        pca_bgr = np.ascontiguousarray((rgb[..., ::-1] * 255.0 + 0.5).astype(np.uint8))
        right = cv2.resize(pca_bgr, (tw, th), interpolation=cv2.INTER_NEAREST)
        cell = np.full((tile, 2 * tile + gap, 3), 24, np.uint8)
        cell[:th, :tw] = left
        cell[:th, tile + gap:tile + gap + tw] = right
        pairs.append(cell)
    cols = max(1, min(cols, len(pairs)))
    rows = -(-len(pairs) // cols)
    ch, cw = pairs[0].shape[:2]
    canvas = np.full((rows * (ch + gap) - gap, cols * (cw + 2 * gap) - 2 * gap, 3), 24, np.uint8)
    for i, cell in enumerate(pairs):
        r, c = divmod(i, cols)
        y, x = r * (ch + gap), c * (cw + 2 * gap)
        canvas[y:y + ch, x:x + cw] = cell
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), canvas):
        raise OSError(f"{out}: could not write the PNG")
    return out


def run_pca(model: Any, images: Sequence[str | Path], out: str | Path, *, count: int = 8, divisor: float = 1000.0,
            threshold: float = 0.0, foreground: str = "auto", remove_background: bool = True, tile: int = 192,
            cols: int = 2, options: FeatureOptions | None = None, **feature_options: Any) -> dict[str, Any]:
    """Load frames (:func:`load_depth_inputs`), one PCA across the batch, write the PNG grid to ``out``.
    ``options`` / ``feature_options``: :class:`~defm_data.eval.features.FeatureOptions`."""
    depths, names = load_depth_inputs(images, count=count, divisor=divisor)
    dense = dense_of(model, depths, options, **feature_options)
    res = pca_rgb(dense, remove_background=remove_background, threshold=threshold, foreground=foreground)
    path = write_pca_grid(depths, res, out, tile=tile, cols=cols)
    return {"out": str(path), "images": names, "grid": list(dense.shape[1:3]),
            "foreground_fraction": float(res.foreground.mean()), "explained_ratio": res.explained_ratio.tolist(),
            "fell_back": res.fell_back}
