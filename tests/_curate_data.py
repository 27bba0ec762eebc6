"""Generated embeddings for the curation tests: concepts with a heavy tail and planted near-duplicate groups."""
from __future__ import annotations

import numpy as np
import pyarrow as pa

from defm_data.curate.embeddings import MixtureEmbeddings


def planted(n: int = 4000, d: int = 32, concepts: int = 40, groups: int = 300, group_size: tuple[int, int] = (2, 7),
            noise: float = 0.04, seed: int = 0) -> np.ndarray:
    """``n`` rows around ``concepts`` centres, plus ``groups`` planted groups: copies of a row with a little noise."""
    rng = np.random.default_rng(seed)
    c = rng.standard_normal((concepts, d))
    x = c[rng.integers(0, concepts, n)] + 0.9 * rng.standard_normal((n, d))
    out = [x]
    for r in rng.choice(n, size=groups, replace=False):
        k = int(rng.integers(*group_size))
        out.append(x[r] + noise * np.linalg.norm(x[r]) / np.sqrt(d) * rng.standard_normal((k, d)))
    return np.concatenate(out).astype(np.float32)


def mixture_embeddings(x: np.ndarray, sources: tuple[str, ...] = ("a",), *, source_id: np.ndarray | None = None,
                       keys: list[str] | None = None, status: np.ndarray | None = None,
                       valid_fraction: np.ndarray | None = None, digest: str = "test") -> MixtureEmbeddings:
    n = len(x)
    if source_id is None:
        source_id = np.minimum(np.arange(n) * len(sources) // max(n, 1), len(sources) - 1)
    return MixtureEmbeddings(tuple(sources), np.asarray(source_id, np.int32),
                             pa.array(keys if keys is not None else [f"k{i:07d}" for i in range(n)], pa.string()), x,
                             np.zeros(n, np.uint8) if status is None else np.asarray(status, np.uint8),
                             np.ones(n, np.float32) if valid_fraction is None else np.asarray(valid_fraction, np.float32),
                             digest)


def brute_pairs(x: np.ndarray, eps: float, rows: np.ndarray | None = None) -> set[tuple[int, int]]:
    """Every pair (i < j) with 1 - cos < eps, from float32 unit vectors compared in float64."""
    rows = np.arange(len(x)) if rows is None else rows
    u = (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32).astype(np.float64)[rows]
    s = u @ u.T
    i, j = np.nonzero(np.triu(s > 1 - eps, 1))
    return set(zip(rows[i].tolist(), rows[j].tolist()))


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


# ------------------------------------------------------------------------------------------------- depth sets

SCENE_H, SCENE_W = 24, 32


def scene_codes(scene: int, copy: int = 0, h: int = SCENE_H, w: int = SCENE_W) -> np.ndarray:
    """Depth codes (mm) of a generated layout: a sloped floor and a few boxes at their own depths, all drawn from
    ``scene``. ``copy`` > 0 is a near-copy of it (±2 mm of noise seeded by ``copy``); ``scene`` < 0 a flat frame
    (its thumbnail is the zero vector)."""
    if scene < 0:
        return np.full((h, w), 1500, np.uint16)
    rng = np.random.default_rng([7, scene])
    z = 1.0 + 2.0 * rng.random() + np.linspace(0, 1.5 * rng.random(), h)[:, None] * np.ones((1, w))
    for _ in range(int(rng.integers(2, 5))):
        y0, x0 = int(rng.integers(0, h - 4)), int(rng.integers(0, w - 4))
        z[y0:y0 + int(rng.integers(3, h // 2)), x0:x0 + int(rng.integers(3, w // 2))] = 0.5 + 4.0 * rng.random()
    codes = np.round(z * 1000)
    if copy:
        codes += np.random.default_rng([11, scene, copy]).integers(-2, 3, codes.shape)
    return codes.astype(np.uint16)


def make_scene_set(directory, name: str, scenes: list[tuple[int, int]], shard_sizes: list[int]):
    """A finished set (``tests/_setmaker.make_set``) whose sample ``i`` is ``scene_codes(*scenes[i])``."""
    from _setmaker import make_set

    assert sum(shard_sizes) == len(scenes)
    return make_set(directory, name, shard_sizes, h=SCENE_H, w=SCENE_W,
                    codes_fn=lambda i, h, w: scene_codes(*scenes[i], h=h, w=w))


def scene_mixture(root) -> dict[str, object]:
    """Two training sources and an evaluation set with every kind of decision in them, at ``root``:

    * ``alpha`` (sets ``a1`` of two shards, ``a2``): 40 scenes, 12 near-copies of them, 3 flat frames;
    * ``beta`` (set ``b``): 20 scenes of its own and 4 near-copies of alpha's (cross-source duplicates);
    * ``val`` (set ``v``): 3 near-copies of alpha's scenes (leaks) and 5 of its own.

    Returns ``{"mixture": <the training mixture as a dict>, "val": <the val set's path>, "sizes": {source: n},
    "scenes": {set name: [(scene, copy) per sample]}}`` (a key ``<set>_<i>`` is sample ``i`` of its set)."""
    from pathlib import Path

    root = Path(root)
    alpha = [(s, 0) for s in range(40)] + [(s, 1) for s in range(0, 36, 3)] + [(-1, 0)] * 3
    beta = [(s, 0) for s in range(100, 120)] + [(s, 2) for s in (1, 2, 4, 5)]
    val = [(s, 3) for s in (10, 11, 13)] + [(s, 0) for s in range(200, 205)]
    make_scene_set(root / "a1", "a1", alpha[:30], [16, 14])
    make_scene_set(root / "a2", "a2", alpha[30:], [len(alpha) - 30])
    make_scene_set(root / "b", "b", beta, [len(beta)])
    make_scene_set(root / "v", "v", val, [len(val)])
    mixture = {"seed": 0, "sources": [{"name": "alpha", "path": [str(root / "a1"), str(root / "a2")], "weight": 1.0},
                                      {"name": "beta", "path": str(root / "b"), "weight": 1.0}]}
    return {"mixture": mixture, "val": root / "v", "sizes": {"alpha": len(alpha), "beta": len(beta)},
            "scenes": {"a1": alpha[:30], "a2": alpha[30:], "b": beta, "v": val}}
