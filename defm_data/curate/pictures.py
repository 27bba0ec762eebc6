"""What a selection did, as pictures beside it (PNG): what a person checks before training on it.

* ``clusters.png`` — the largest level-1 clusters, one row each: kept members framed green, dropped ones red (a
  cluster of corridors should look like corridors);
* ``duplicates.png`` — removed semantic duplicates beside the sample each duplicates, with their cosine: the
  least similar pairs first (where ε decides), then a seeded choice of the rest;

which samples: :mod:`.picks`, the choice the report's galleries make too;
* ``cluster_sizes.png`` — per level, the distribution of cluster sizes before (every usable sample) and after
  (the kept ones): balancing flattens its tail.

Depth tiles use the colour mapping of ``defm-data preview`` (:func:`defm_data.sets.preview.colorize`).
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from ..sets.preview import colorize
from .picks import DuplicatePairs, LargestClusters
from .pipeline import BALANCE, KEPT, SEMANTIC_DUPLICATE, CurateResult

TILE = 96
_GREEN, _RED, _GREY = (60, 200, 60), (60, 60, 220), (40, 40, 40)

ReadRows = Callable[[list[int]], dict[int, np.ndarray]]


def _tile(depth: np.ndarray | None, frame: tuple[int, int, int], text: str) -> np.ndarray:
    canvas = np.full((TILE + 16, TILE, 3), 24, np.uint8)
    if depth is not None and depth.size:
        h, w = depth.shape
        s = (TILE - 6) / max(h, w)
        img = cv2.resize(colorize(depth), (max(1, int(w * s)), max(1, int(h * s))), interpolation=cv2.INTER_NEAREST)
        canvas[3:3 + img.shape[0], 3:3 + img.shape[1]] = img
    cv2.rectangle(canvas, (0, 0), (TILE - 1, TILE - 1), frame, 2)
    cv2.putText(canvas, text[:18], (3, TILE + 12), cv2.FONT_HERSHEY_SIMPLEX, 0.32, (220, 220, 220), 1, cv2.LINE_AA)
    return canvas


def _grid(rows: list[list[np.ndarray]], labels: list[str]) -> np.ndarray:
    width = max(len(r) for r in rows) * TILE
    out = []
    for r, label in zip(rows, labels):
        head = np.full((18, width, 3), 0, np.uint8)
        cv2.putText(head, label[:110], (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (235, 235, 235), 1, cv2.LINE_AA)
        body = np.full((TILE + 16, width, 3), 0, np.uint8)
        for i, t in enumerate(r):
            body[:, i * TILE:(i + 1) * TILE] = t
        out += [head, body]
    return np.concatenate(out)


def _write(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img):
        raise OSError(f"{path}: could not write the image")


def clusters_picture(path: Path, r: CurateResult, read: ReadRows) -> bool:
    lab = r.clusters[0] if r.clusters else np.zeros(0, np.int32)
    if not len(lab) or lab.max() < 0:
        return False
    kept = r.reason == KEPT
    chooser = LargestClusters()
    chooser.count(lab, kept)
    chooser.offer(lab, kept, lambda idx: idx.tolist())
    members = chooser.members
    depth = read(sorted({i for m in members.values() for i in m}))
    rows, labels = [], []
    for c, size, n_kept in chooser.largest():
        rows.append([_tile(depth.get(i), _GREEN if kept[i] else _RED, f"row {i}") for i in members[c]])
        labels.append(f"level-1 cluster {c}: {size} samples, {n_kept} kept (green kept, red dropped)")
    _write(path, _grid(rows, labels))
    return True


def duplicates_picture(path: Path, r: CurateResult, read: ReadRows, keys: pa.Array | pa.ChunkedArray, *,
                       seed: int = 0) -> bool:
    gone = np.flatnonzero(r.reason == SEMANTIC_DUPLICATE)
    if not len(gone):
        return False
    chooser = DuplicatePairs(seed=seed)
    chooser.offer(pc.take(keys, pa.array(gone)), r.similarity[gone], lambda idx: gone[idx].tolist())
    chosen = chooser.chosen
    depth = read(sorted(set(chosen) | {int(r.duplicate_of[i]) for i in chosen}))
    rows, labels = [], []
    for a in range(0, len(chosen), 4):  # four pairs per row: removed, then the kept sample it duplicates
        row = []
        for i in chosen[a:a + 4]:
            j = int(r.duplicate_of[i])
            row += [_tile(depth.get(i), _RED, f"removed {i}"), _tile(depth.get(j), _GREEN, f"cos {r.similarity[i]:.4f}")]
        rows.append(row)
        labels.append("removed duplicate (red) beside the kept sample it duplicates (green)")
    _write(path, _grid(rows, labels))
    return True


def sizes_picture(path: Path, r: CurateResult) -> bool:
    if not r.clusters:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    usable = np.isin(r.reason, (KEPT, SEMANTIC_DUPLICATE, BALANCE))
    fig, axes = plt.subplots(1, len(r.clusters), figsize=(4.2 * len(r.clusters), 3.6), squeeze=False)
    for level, (ax, lab) in enumerate(zip(axes[0], r.clusters), 1):
        k = int(lab.max()) + 1 if lab.max() >= 0 else 0
        before = np.bincount(lab[usable & (lab >= 0)], minlength=k)
        after = np.bincount(lab[(r.reason == KEPT) & (lab >= 0)], minlength=k)
        hi = max(2, int(before.max(initial=1)))
        edges = np.unique(np.logspace(0, np.log10(hi + 1), 30).astype(int))
        ax.hist(before[before > 0], bins=edges, alpha=0.6, label="before (usable)")
        ax.hist(after[after > 0], bins=edges, alpha=0.6, label="after (kept)")
        ax.set_xscale("log")
        e = r.entropy.get(f"level_{level}", {})
        ax.set_title(f"level {level}: {k} clusters, entropy {e.get('before_normalised', 0):.3f} → "
                     f"{e.get('after_normalised', 0):.3f}", fontsize=9)
        ax.set_xlabel("samples per cluster")
        ax.set_ylabel("clusters")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def draw(out_dir: Path, r: CurateResult, read: ReadRows | None, keys: pa.Array | pa.ChunkedArray, *,
         seed: int = 0) -> list[str]:
    """Draw the pictures into ``out_dir``; ``read(rows)`` gives depth frames by embedding row (None: only the
    histograms), ``keys`` the rows' keys. Returns the file names written."""
    names = []
    if sizes_picture(out_dir / "cluster_sizes.png", r):
        names.append("cluster_sizes.png")
    if read is not None:
        if clusters_picture(out_dir / "clusters.png", r, read):
            names.append("clusters.png")
        if duplicates_picture(out_dir / "duplicates.png", r, read, keys, seed=seed):
            names.append("duplicates.png")
    return names
