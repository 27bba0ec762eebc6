"""The checkpoint layout of a training run, read side: where the latest checkpoint is, how it is loaded, and which
ViT a pretraining config describes. The trainer writes this layout (:mod:`defm_data.train.checkpoint`); encoders
and distillation teachers are loaded from it.

Layout under ``<run>/checkpoints/``::

    ckpt-00005000/train.pt        the run's state (rank 0)
    ckpt-00005000/rank-00000.pt   one rank's RNG and loader state (one file per rank)
    latest                        the name of the newest complete checkpoint
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import torch

from ..errors import DefmError
from .vit import ViTConfig, vit_config

CKPT_DIR = "checkpoints"
LATEST = "latest"
TRAIN_FILE = "train.pt"


def ckpt_name(iteration: int) -> str:
    return f"ckpt-{iteration:08d}"


def rank_file(rank: int) -> str:
    return f"rank-{rank:05d}.pt"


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
    """One checkpoint file, with ``torch.load(weights_only=True)``: tensors and plain containers only."""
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


def train_img_size(cfg: Mapping[str, Any]) -> int:
    """The positional-embedding grid a pretraining config trains at: ``student.img_size``, else the global crop."""
    return int(cfg["student"]["img_size"]) or int(cfg["crops"]["global_size"])


def pretrain_vit_config(cfg: Mapping[str, Any], *, drop_path: float | None = None) -> ViTConfig:
    """The backbone a pretraining config's ``student`` section describes (``drop_path`` overrides its rate)."""
    s = cfg["student"]
    custom = {k: int(s[k]) for k in ("embed_dim", "depth", "num_heads") if int(s[k]) > 0}
    return vit_config(s["arch"], **custom, ffn=s["ffn"], n_registers=int(s["n_registers"]),
                      layerscale=float(s["layerscale"]) or None,
                      drop_path=float(s["drop_path"] if drop_path is None else drop_path), img_size=train_img_size(cfg),
                      patch_size=int(s["patch_size"]), qkv_bias=bool(s["qkv_bias"]),
                      interpolate_offset=float(s["interpolate_offset"]),
                      interpolate_antialias=bool(s["interpolate_antialias"]))
