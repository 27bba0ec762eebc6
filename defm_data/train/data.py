"""The trainer's data: a MixtureStream cut into DINO multi-crops with iBOT masks, exact on resume.

Crop randomness comes from (seed, epoch, source, key) and mask randomness from (seed, the batch's keys), so a
batch is a pure function of the stream position whatever the number of DataLoader workers, and the stream's
small state is all a checkpoint needs (see docs/loader.md).
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from ..data.collate import CropCollator
from ..format.projection import is_range_image
from ..util import hash64


def _derive(*parts: Any) -> int:
    return hash64("|".join(map(str, parts)))


class CropTransform:
    """Sample dict → ``{"crops", "label", "source", "key"}`` for :func:`defm_data.data.collate.collate_crops`."""

    def __init__(self, multicrop: Any, stream: Any, seed: int, tag: str = "crops"):
        self.multicrop, self.stream, self.seed, self.tag = multicrop, stream, int(seed), tag

    def __call__(self, sample: Mapping[str, Any]) -> dict[str, Any]:
        meta = sample.get("meta") or {}
        labels = meta.get("labels") or {}
        rng = np.random.default_rng(_derive(self.seed, self.tag, self.stream.epoch, sample.get("source"), sample["key"]))
        # a range image's record says so: its crops are azimuth windows (defm_data.data.multicrop)
        crops = self.multicrop(sample["depth"], rng, spherical=is_range_image(meta))
        return {"crops": crops, "label": int(labels.get("class", -1)),
                "source": str(sample.get("source", "")), "key": str(sample["key"])}


class KeyedMaskCollator(CropCollator):
    """CropCollator whose mask generator is reseeded from the batch's keys: identical masks for a batch in any
    worker, after any resume (a collator's own running generator would restart with each worker)."""

    def __init__(self, *args: Any, seed: int = 0, **kw: Any):
        super().__init__(*args, seed=seed, **kw)
        self.base_seed = int(seed)

    def __call__(self, samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
        self.reseed(_derive(self.base_seed, "masks", *(s["key"] for s in samples)))
        return super().__call__(samples)


def pretrain_loader(mixture: Any, *, index_cache: Any = None, shuffle_buffer: int | None = None):
    """A ``build_loader(cfg, rank, world)`` for :func:`defm_data.train.trainer.train` over a mixture (YAML path,
    dict or set directory). Crops from ``cfg["crops"]``, masks from ``cfg["ibot"]``, the transform preset from
    ``cfg["data"]["preset"]`` (default ``paper``) with the mean/std of ``cfg["data"]["stats"]`` (a stats.json)
    when given, and ``cfg["data"]["multicrop"]`` extras (resample, hflip_p, augment configs)."""

    def build(cfg: Mapping[str, Any], rank: int, world_size: int) -> Any:
        from ..data.multicrop import DepthMultiCrop
        from ..stream import MixtureStream
        from ..data.transforms import Log1p3Transform, load_stats
        from .config import per_rank_batch_size

        c, tr, data = cfg["crops"], cfg["train"], dict(cfg.get("data") or {})
        preset = data.get("preset") or "paper"  # the config default (train/config.py) is paper too
        mean = std = None
        if data.get("stats"):
            mean, std = load_stats(data["stats"])
        transform = Log1p3Transform(preset, mean=mean, std=std) if mean is not None else Log1p3Transform(preset)
        mc = DepthMultiCrop(global_size=int(c["global_size"]), local_size=int(c["local_size"]),
                            n_global=int(c["n_global"]), n_local=int(c["n_local"]), global_scale=c["global_scale"],
                            local_scale=c["local_scale"], transform=transform, **dict(data.get("multicrop") or {}))
        seed = int(tr["seed"])
        stream = MixtureStream(mixture, seed=seed, rank=rank, world_size=world_size, index_cache=index_cache,
                               shuffle_buffer=shuffle_buffer, with_seg=False)
        stream.transform = CropTransform(mc, stream, seed)
        patch = int(cfg["student"].get("patch_size", 14))
        collate = KeyedMaskCollator(mask_probability=float(cfg["ibot"]["mask_sample_probability"]),
                                    mask_ratio=tuple(cfg["ibot"]["mask_ratio_min_max"]), patch_size=patch,
                                    global_size=int(c["global_size"]), local_size=int(c["local_size"]),
                                    seed=seed + rank)
        loader = stream.loader(per_rank_batch_size(cfg, world_size), collate_fn=collate,
                               num_workers=int(tr["num_workers"]), drop_last=True)
        return loader, loader

    return build
