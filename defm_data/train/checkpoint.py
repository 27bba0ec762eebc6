"""Checkpoints that load with ``torch.load(weights_only=True)``, RNG capture, and the teacher-backbone export.

Layout under ``<run>/checkpoints/``::

    ckpt-00005000/train.pt        student, teacher, optimiser, scaler, centres, iteration, config (rank 0)
    ckpt-00005000/rank-00000.pt   that rank's RNG states and loader state (one file per rank)
    latest                        the name of the newest complete checkpoint (written last, atomically)

A checkpoint directory is assembled under ``.tmp-…`` and renamed when every rank has written its file, so a crash
mid-save leaves the previous checkpoint as the latest. Everything saved is tensors, numbers, strings, lists and
dicts (numpy's RNG state is converted to a tensor), so no pickle is needed to load it back.
"""
from __future__ import annotations

import json
import os
import random
import shutil
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch

from ..errors import DefmError

CKPT_DIR = "checkpoints"
LATEST = "latest"
TRAIN_FILE = "train.pt"


def ckpt_name(iteration: int) -> str:
    return f"ckpt-{iteration:08d}"


def rank_file(rank: int) -> str:
    return f"rank-{rank:05d}.pt"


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
    tmp = path.with_name(path.name + ".part")
    torch.save(obj, tmp)
    os.replace(tmp, path)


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
        _write_text_atomic(root / LATEST, final.name + "\n")
        _prune(root, keep)
    barrier()
    return final


def _write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(text)
    os.replace(tmp, path)


def _prune(root: Path, keep: int) -> None:
    if keep <= 0:
        return
    done = sorted(p for p in root.glob("ckpt-*") if p.is_dir())
    for p in done[:-keep]:
        shutil.rmtree(p, ignore_errors=True)


def find_latest(run_dir: str | Path) -> Path | None:
    """The newest complete checkpoint of a run (``latest`` pointer, else the highest complete directory)."""
    root = Path(run_dir) / CKPT_DIR
    ptr = root / LATEST
    if ptr.is_file():
        cand = root / ptr.read_text().strip()
        if (cand / TRAIN_FILE).is_file():
            return cand
    done = sorted(p for p in root.glob("ckpt-*") if (p / TRAIN_FILE).is_file())
    return done[-1] if done else None


class CheckpointError(DefmError, ValueError):
    """A checkpoint file that is missing, damaged or refused by ``weights_only`` loading."""


def load_file(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    try:
        return torch.load(p, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{p}: checkpoint file not found") from None
    except Exception as e:  # weights_only refuses anything but tensors and plain containers
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
        why = next((ln for ln in lines if ln.startswith("WeightsUnpickler error")), lines[0] if lines else "")
        why = why.split(". Please use", 1)[0]  # torch goes on to suggest allow-listing; we never do
        raise CheckpointError(f"{p}: refused: not a plain weights-only checkpoint ({type(e).__name__}: {why})") from e


# -- teacher backbone export -------------------------------------------------------------------------------

EXPORT_WEIGHTS = "teacher_backbone.safetensors"
EXPORT_CONFIG = "teacher_backbone.json"


def export_backbone(out_dir: str | Path, state_dict: Mapping[str, torch.Tensor], vit_cfg: Mapping[str, Any],
                    meta: Mapping[str, Any] | None = None) -> Path:
    """Write ``teacher_backbone.safetensors`` (DINOv2 / release key layout) and ``teacher_backbone.json``."""
    from safetensors.torch import save_file

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().to("cpu").contiguous().clone() for k, v in state_dict.items()}
    tmp = out / (EXPORT_WEIGHTS + ".part")
    save_file(tensors, str(tmp), metadata={"format": "pt", "layout": "dinov2"})
    os.replace(tmp, out / EXPORT_WEIGHTS)
    _write_text_atomic(out / EXPORT_CONFIG, json.dumps({"model": dict(vit_cfg), **(meta or {})}, indent=2) + "\n")
    return out / EXPORT_WEIGHTS


def load_exported_backbone(path: str | Path):
    """Rebuild a :class:`~defm_data.models.vit.DinoVisionTransformer` from an export directory (or its
    ``.safetensors`` file with the JSON beside it), loading the weights strictly."""
    from safetensors.torch import load_file as st_load

    from ..models.vit import build_vit, load_backbone_state_dict

    p = Path(path)
    d = p if p.is_dir() else p.parent
    cfg_path, w_path = d / EXPORT_CONFIG, (p if p.is_file() else d / EXPORT_WEIGHTS)
    if not cfg_path.is_file() or not w_path.is_file():
        raise FileNotFoundError(f"{d}: expected {EXPORT_WEIGHTS} and {EXPORT_CONFIG}")
    model_cfg = dict(json.loads(cfg_path.read_text())["model"])
    model_cfg["drop_path"] = 0.0
    model = build_vit(model_cfg)
    load_backbone_state_dict(model, st_load(str(w_path)), strict=True, source=str(w_path))
    return model.eval()
