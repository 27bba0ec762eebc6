"""Checkpoints that load with ``torch.load(weights_only=True)``, and RNG capture (write side; the layout and its
reader are :mod:`defm_data.models.checkpoints`).

Layout under ``<run>/checkpoints/``::

    ckpt-00005000/train.pt        the run's state: models, optimisers, scalers, iteration, config (rank 0)
    ckpt-00005000/rank-00000.pt   that rank's RNG states and loader state (one file per rank)
    latest                        the name of the newest complete checkpoint (written last, atomically)

A checkpoint directory is assembled under ``.tmp-…`` and renamed when every rank has written its file, so a crash
mid-save leaves the previous checkpoint as the latest. Everything saved is tensors, numbers, strings, lists and
dicts (numpy's RNG state is converted to a tensor), so no pickle is needed to load it back.
"""
from __future__ import annotations

import os
import random
import shutil
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch

from ..models.checkpoints import CKPT_DIR, LATEST, TRAIN_FILE, ckpt_name, find_latest, load_file, rank_file
from ..models.exports import BACKBONE_CONFIG as EXPORT_CONFIG
from ..models.exports import BACKBONE_WEIGHTS as EXPORT_WEIGHTS
from ..models.exports import export_backbone, read_backbone_export
from ..util import atomic_path, atomic_write_text

__all__ = ["CKPT_DIR", "EXPORT_CONFIG", "EXPORT_WEIGHTS", "LATEST", "TRAIN_FILE", "ckpt_name", "export_backbone",
           "find_latest", "get_rng_state", "load_exported_backbone", "load_file", "rank_file", "save_checkpoint",
           "set_rng_state"]

# -- RNG ---------------------------------------------------------------------------------------------------

def get_rng_state() -> dict[str, Any]:
    np_state = np.random.get_state()
    py_version, py_state, py_gauss = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {"name": str(np_state[0]), "keys": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
                  "pos": int(np_state[2]), "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])},
        "python": {"version": int(py_version), "state": list(py_state), "gauss": py_gauss},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Mapping[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# -- save / find / load --------------------------------------------------------------------------------------

def _atomic_save(obj: Any, path: Path) -> None:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def save_checkpoint(run_dir: str | Path, iteration: int, *, rank: int, world_size: int,
                    train_state: Callable[[], dict[str, Any] | None], rank_state: dict[str, Any],
                    barrier: Callable[[], None], keep: int = 3) -> Path:
    """Collective: every rank calls it. ``train_state()`` is called on every rank (FSDP gathers inside it) and
    its result written by rank 0. Returns the final checkpoint directory."""
    root = Path(run_dir) / CKPT_DIR
    final = root / ckpt_name(iteration)
    tmp = root / f".tmp-{ckpt_name(iteration)}"
    if rank == 0:
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
    barrier()
    state = train_state()
    if rank == 0:
        assert state is not None
        _atomic_save(state, tmp / TRAIN_FILE)
    _atomic_save(rank_state, tmp / rank_file(rank))
    barrier()
    if rank == 0:
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        atomic_write_text(root / LATEST, final.name + "\n")
        _prune(root, keep)
    barrier()
    return final


def _prune(root: Path, keep: int) -> None:
    if keep <= 0:
        return
    done = sorted(p for p in root.glob("ckpt-*") if p.is_dir())
    for p in done[:-keep]:
        shutil.rmtree(p, ignore_errors=True)


def load_exported_backbone(path: str | Path):
    """Rebuild a :class:`~defm_data.models.vit.DinoVisionTransformer` from an export directory (or its
    ``.safetensors`` file with the JSON beside it), loading the weights strictly."""
    p = Path(path)
    d = p if p.is_dir() else p.parent
    w_path = p if p.is_file() else d / EXPORT_WEIGHTS
    if not (d / EXPORT_CONFIG).is_file() or not w_path.is_file():
        raise FileNotFoundError(f"{d}: expected {EXPORT_WEIGHTS} and {EXPORT_CONFIG}")
    return read_backbone_export(d, w_path)[0]
