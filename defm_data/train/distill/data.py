"""The distillation loader: a MixtureStream cut into the crops the crop plan asks for (no iBOT masks: students are
never masked), exact on resume (crop randomness from (seed, epoch, source, key); see :mod:`defm_data.train.data`)."""
from __future__ import annotations

from typing import Any, Mapping

from ...data.collate import CropCollator
from ...data.multicrop import DepthMultiCrop
from ...data.transforms import Log1p3Transform
from ...stream import MixtureStream
from ..batches import BuildLoader
from ..config import ConfigError, per_rank_batch_size
from ..data import CropTransform


def DistillCropTransform(multicrop: Any, stream: Any, seed: int) -> CropTransform:
    """The pretraining crop transform (defm_data.train.data.CropTransform) under its own seed tag."""
    return CropTransform(multicrop, stream, seed, tag="distill-crops")


def mixture_loader(mixture: Any, *, index_cache: Any = None, shuffle_buffer: int | None = None) -> BuildLoader:
    """A ``build_loader(cfg, rank, world)`` over a mixture (YAML path, dict or set directory) for :func:`distill`.

    Crops: ``DepthMultiCrop`` at ``crops.loader_*_size`` with the teacher's preset and ``data.multicrop`` extras
    (``resample``, ``ratio``, ``hflip_p``, ``global_augment``, ``local_augment``); no iBOT masks (students are never
    masked). The returned StreamLoader's state makes resume exact.
    """

    def build(cfg: Mapping[str, Any], rank: int, world_size: int) -> Any:
        c, tr = cfg["crops"], cfg["train"]
        s, loc, grid = int(c["loader_global_size"]), int(c["loader_local_size"]), int(c["teacher_grid"])
        if not (s and grid):
            raise ConfigError("mixture_loader: crops.loader_global_size / teacher_grid are unset (call it through "
                              "distill(), which fills them in)")
        extra = dict((cfg.get("data") or {}).get("multicrop") or {})
        bad = set(extra) & {"global_size", "local_size", "n_global", "n_local", "global_scale", "local_scale",
                            "transform"}
        if bad:
            raise ConfigError(f"data.multicrop may not set {sorted(bad)} (they come from crops.* and the teacher)")
        mc = DepthMultiCrop(global_size=s, local_size=loc or s, n_global=int(c["n_global"]),
                            n_local=int(c["n_local"]), global_scale=c["global_scale"], local_scale=c["local_scale"],
                            transform=Log1p3Transform(cfg["teacher"]["preset"] or "defm"), **extra)
        seed = int(tr["seed"])
        stream = MixtureStream(mixture, seed=seed, rank=rank, world_size=world_size, index_cache=index_cache,
                               shuffle_buffer=shuffle_buffer, with_seg=False)
        stream.transform = DistillCropTransform(mc, stream, seed)
        collate = CropCollator(mask_probability=0.0, patch_size=s // grid, global_size=s, local_size=loc or s,
                               seed=seed + rank)
        loader = stream.loader(per_rank_batch_size(cfg, world_size), collate_fn=collate,
                               num_workers=int(tr["num_workers"]), drop_last=True)
        return loader, loader

    return build
