"""Frozen-encoder features for evaluation: input presets, the feature options every probe shares, extraction and
a feature cache.

**Encoder.** Every probe talks to a :class:`~defm_data.models.encoder.Encoder` (a module is wrapped with
:func:`~defm_data.models.encoder.as_encoder`): its global features (B, D) and dense features (B, h, w, C) come
from one forward pass.

**Input.** A depth frame (metres, 0 = hole) becomes the model input through the one depth → input path,
:func:`defm_data.data.transforms.prepare_input`, in the encoder's input order (``release`` for released DeFM
checkpoints: channels at native size, then a bilinear resize; ``metres`` otherwise: the metres resized with the
multi-crop's resampling, ``nearest`` by default or ``hole_aware``, then the transform), to ``size`` x ``size`` (the
whole frame, aspect not kept, so every pixel of a label map stays covered). Presets: ``paper`` / ``defm``
(:mod:`defm_data.data.transforms`) or ``rgb_minmax`` (:mod:`defm_data.eval.baselines`). The size must be a
multiple of the encoder's input multiple (ViT: its patch size; CNN student: 32); 224 is both.

**Options.** :class:`FeatureOptions` holds what every probe passes to :func:`extract_features` (preset, size,
order, resampling, batch size, device, cache, limit, kind); each probe takes ``options=`` and / or those names as
keyword arguments.

**Cache.** Features of one (model weights, set contents, transform, size, order, resampling, limit) are stored
under ``cache_dir/<24 hex digits of the sha256 of those>/`` as ``.npy`` arrays (read with ``allow_pickle=False``)
plus ``meta.json`` (every input of the key, so a hit is checked field by field) and ``keys.json``. The model is
identified by a sha256 over its state dict (names, dtypes, shapes, bytes), the set by the sha256 of its manifest's
shard list (each shard's sha256), so renaming or copying a set keeps its cache and retraining a model does not.
Dense maps are cached as float16 (a ViT-L grid at 224 is 512 KiB per image), everything else as float32.
"""
from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence, Union

import numpy as np
import torch

from ..data.resample import RESAMPLE
from ..data.transforms import INPUT_ORDERS
from ..data.transforms import PRESETS as LOG1P3_PRESETS
from ..data.transforms import prepare_input
from ..format.bounded import ParseError, load_json
from ..format.manifest import load_manifest, resolve_set_dir
from ..models.encoder import KINDS, Encoder, as_encoder, make_transform
from ..sets.reader import iter_samples
from ..util import batched
from .baselines import RGB_PRESET, RgbMinMaxTransform

#: every preset name accepted wherever an evaluation takes ``preset``
PRESETS: tuple[str, ...] = (*LOG1P3_PRESETS, RGB_PRESET)
CACHE_VERSION = 1
DEFAULT_SIZE = 224

Transform = Callable[[torch.Tensor], torch.Tensor]
#: one converted set (its directory or manifest.json), or several to be concatenated in order
SetPaths = Union[str, Path, Sequence[Union[str, Path]]]


# ---------------------------------------------------------------------------------------------------------
# presets

def resolve_transform(preset: Any) -> Transform:
    """A preset name, a ``Log1p3Transform`` config dict, or a transform object → the callable applied to a batch."""
    if preset is None:
        raise ValueError(f"no input preset: pass preset= (one of {PRESETS}) or use an encoder that carries one")
    if preset == RGB_PRESET:
        return RgbMinMaxTransform()
    if isinstance(preset, dict) and preset.get("preset") == RGB_PRESET:
        unknown = set(preset) - {"preset", "normalize", "mean", "std"}
        if unknown:
            raise ValueError(f"rgb_minmax preset config: unknown keys {sorted(unknown)}")
        return RgbMinMaxTransform(normalize=preset.get("normalize", True))
    if isinstance(preset, str) and preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {PRESETS}")
    return make_transform(preset)


def transform_descriptor(transform: Transform) -> dict[str, Any] | None:
    """JSON description of a transform (part of the cache key), or None when it cannot describe itself."""
    to_json = getattr(transform, "to_json", None)
    return to_json() if callable(to_json) else None


def _preset_name(transform: Transform) -> str:
    desc = transform_descriptor(transform)
    return str(desc.get("preset")) if desc and "preset" in desc else type(transform).__name__


# ---------------------------------------------------------------------------------------------------------
# options shared by every probe

@dataclass(frozen=True)
class FeatureOptions:
    """How features are extracted (see the module docstring). ``preset`` / ``order`` None: the encoder's own."""

    preset: Any = None
    size: int | tuple[int, int] = DEFAULT_SIZE
    order: str | None = None
    resample: str = "nearest"
    batch_size: int = 32
    device: Any = "cpu"
    cache_dir: str | Path | None = None
    limit: int | None = None
    kind: str = "auto"

    def __post_init__(self) -> None:
        if self.order is not None and self.order not in INPUT_ORDERS:
            raise ValueError(f"unknown input order {self.order!r}; expected one of {INPUT_ORDERS}")
        if self.resample not in RESAMPLE:
            raise ValueError(f"resample must be one of {RESAMPLE}, got {self.resample!r}")
        if int(self.batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.kind not in KINDS:
            raise ValueError(f"unknown encoder kind {self.kind!r}; expected one of {KINDS}")

    @classmethod
    def of(cls, options: "FeatureOptions | None" = None, **overrides: Any) -> "FeatureOptions":
        """``options`` (default: the defaults) with ``overrides`` (field names only; unknown names are an error)."""
        unknown = set(overrides) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise TypeError(f"unexpected feature option(s) {sorted(unknown)}; expected some of "
                            f"{[f.name for f in dataclasses.fields(cls)]}")
        return dataclasses.replace(options or cls(), **overrides)


# ---------------------------------------------------------------------------------------------------------
# input preparation

def _size_hw(size: int | Sequence[int]) -> tuple[int, int]:
    if isinstance(size, int):
        return size, size
    hw = tuple(int(v) for v in size)
    if len(hw) != 2:
        raise ValueError(f"size must be an int or (height, width), got {size!r}")
    return hw  # type: ignore[return-value]


def check_size(encoder: Encoder, size: int | Sequence[int]) -> tuple[int, int]:
    h, w = _size_hw(size)
    m = encoder.input_multiple
    if h <= 0 or w <= 0 or h % m or w % m:
        raise ValueError(f"input size {h}x{w} is not a positive multiple of {m}, which this {encoder.kind} encoder "
                         f"needs ({type(encoder.model).__name__}); 224 suits every DeFM model")
    return h, w


class InputPipeline:
    """Depth frames → input batches for one encoder under one :class:`FeatureOptions`."""

    def __init__(self, encoder: Encoder, opts: FeatureOptions):
        self.transform = resolve_transform(encoder.preset)
        self.hw = check_size(encoder, opts.size)
        self.order = opts.order or encoder.input_order
        self.resample = opts.resample
        self.pad = encoder.pad_multiple(self.order)

    def __call__(self, depths: Sequence[np.ndarray]) -> torch.Tensor:
        return prepare_input(depths, self.hw, self.transform, order=self.order, resample=self.resample,
                             pad_multiple=self.pad)


@torch.no_grad()
def encode_batches(encoder: Encoder, batches: Iterable[torch.Tensor], *, device: str | torch.device = "cpu",
                   dense: bool = True) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
    """(global, pooled dense mean, dense or None) as float32 numpy per input batch; module in eval mode, then
    its training flag is restored. The module is moved to ``device`` (and left there)."""
    module = encoder.model.to(device)
    was_training = module.training
    module.eval()
    try:
        for x in batches:
            g, d = encoder.features(x.to(device))
            yield (g.float().cpu().numpy(), d.float().mean(dim=(1, 2)).cpu().numpy(),
                   d.float().cpu().numpy() if dense else None)
    finally:
        module.train(was_training)


def set_fingerprint(set_dir: str | Path) -> str:
    """sha256 of a set's shard list (path, sample count, shard sha256): the set's contents, not its location."""
    m = load_manifest(set_dir)
    shards = [[s.get("path"), s.get("num_samples"), s.get("sha256")] for s in m.get("shards", [])]
    return hashlib.sha256(json.dumps(shards, sort_keys=True).encode()).hexdigest()


# ---------------------------------------------------------------------------------------------------------
# feature sets

@dataclass
class FeatureSet:
    """Frozen features of one set. ``labels`` is -1 where a sample has no ``labels.class``."""

    keys: list[str]
    global_feats: np.ndarray  # (N, D) float32
    pooled: np.ndarray  # (N, C) float32: mean of the dense map (DINOv2's "avgpool" feature)
    labels: np.ndarray  # (N,) int64
    dense: np.ndarray | None = None  # (N, h, w, C) float16
    seg: list[np.ndarray] | None = None  # per-sample label maps at their stored resolution
    seg_classes: list[str] | None = None
    seg_ignore: int | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    cache: str = "off"  # "hit" | "miss" | "off"

    def __len__(self) -> int:
        return len(self.keys)

    def select(self, feature: str) -> np.ndarray:
        """``global`` | ``pooled`` | ``global+pooled`` (concatenated, as DINOv2's cls + avgpool)."""
        if feature == "global":
            return self.global_feats
        if feature == "pooled":
            return self.pooled
        if feature == "global+pooled":
            return np.concatenate([self.global_feats, self.pooled], axis=1)
        raise ValueError(f"unknown feature {feature!r}; expected global, pooled or global+pooled")

    def class_labels(self) -> np.ndarray:
        """Labels, or a ValueError naming the set and the first sample without ``labels.class``."""
        missing = np.flatnonzero(self.labels < 0)
        if missing.size:
            raise ValueError(f"{self.meta.get('set_path', 'feature set')}: sample {self.keys[missing[0]]!r} "
                             f"(and {missing.size - 1} more) has no integer labels.class")
        return self.labels


FEATURES = ("global", "pooled", "global+pooled")


def _class_of(sample: dict[str, Any]) -> int:
    c = (sample["meta"].get("labels") or {}).get("class")
    return int(c) if isinstance(c, (int, np.integer)) and not isinstance(c, bool) else -1


def _compute(encoder: Encoder, set_dir: Path, pipeline: InputPipeline, opts: FeatureOptions,
             dense: bool) -> FeatureSet:
    keys: list[str] = []
    labels: list[int] = []
    segs: list[np.ndarray] = []
    seg_classes: list[str] | None = None
    seg_ignore: int | None = None
    seg_missing: str | None = None

    def batches() -> Iterator[torch.Tensor]:
        nonlocal seg_classes, seg_ignore, seg_missing
        for chunk in batched(itertools.islice(iter_samples(set_dir), opts.limit), int(opts.batch_size)):
            for s in chunk:
                keys.append(s["key"])
                labels.append(_class_of(s))
                if dense:
                    if "seg" in s:
                        info = s["meta"].get("seg") or {}
                        cls, ign = info.get("classes"), info.get("ignore")
                        if seg_classes is None:
                            seg_classes, seg_ignore = (list(cls) if cls else None), ign
                        elif (list(cls) if cls else None) != seg_classes or ign != seg_ignore:
                            raise ValueError(f"{set_dir}: sample {s['key']!r} has seg classes/ignore {cls}/{ign}, "
                                             f"earlier samples {seg_classes}/{seg_ignore}")
                        segs.append(np.asarray(s["seg"]))
                    elif seg_missing is None:
                        seg_missing = s["key"]
            yield pipeline([s["depth"] for s in chunk])

    g_parts, p_parts, d_parts = [], [], []
    for g, p, d in encode_batches(encoder, batches(), device=opts.device, dense=dense):
        g_parts.append(g)
        p_parts.append(p)
        if d is not None:
            d_parts.append(d.astype(np.float16))
    if not keys:
        raise ValueError(f"{set_dir}: the set has no samples")
    if segs and seg_missing is not None:
        raise ValueError(f"{set_dir}: sample {seg_missing!r} has no per-pixel label map while others do")
    return FeatureSet(
        keys=keys, global_feats=np.concatenate(g_parts), pooled=np.concatenate(p_parts),
        labels=np.asarray(labels, dtype=np.int64), dense=np.concatenate(d_parts) if dense else None,
        seg=segs or None, seg_classes=seg_classes, seg_ignore=None if seg_ignore is None else int(seg_ignore))


def default_cache_dir() -> Path:
    """``$DEFM_DATA_CACHE/features``, else ``$XDG_CACHE_HOME/defm-data/features`` (``~/.cache/...``)."""
    if os.environ.get("DEFM_DATA_CACHE"):
        return Path(os.environ["DEFM_DATA_CACHE"]) / "features"
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "defm-data" / "features"


def _cache_key(inputs: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[:24]


def _save(dirpath: Path, fs: FeatureSet, inputs: dict[str, Any]) -> None:
    tmp = dirpath.with_name(f"{dirpath.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    np.save(tmp / "global.npy", fs.global_feats)
    np.save(tmp / "pooled.npy", fs.pooled)
    np.save(tmp / "labels.npy", fs.labels)
    if fs.dense is not None:
        np.save(tmp / "dense.npy", fs.dense)
    if fs.seg is not None:
        # maps may differ in size: one flat uint16 array plus their shapes (no object arrays, no pickle)
        np.save(tmp / "seg_flat.npy", np.concatenate([s.reshape(-1) for s in fs.seg]).astype(np.uint16))
        np.save(tmp / "seg_shapes.npy", np.asarray([s.shape for s in fs.seg], dtype=np.int64))
    (tmp / "keys.json").write_text(json.dumps(fs.keys))
    meta = {"inputs": inputs, "n": len(fs), "has_dense": fs.dense is not None, "has_seg": fs.seg is not None,
            "seg_classes": fs.seg_classes, "seg_ignore": fs.seg_ignore, "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
            **{k: v for k, v in fs.meta.items() if k not in ("cache_dir",)}}
    (tmp / "meta.json").write_text(json.dumps(meta, indent=1, default=str))
    if dirpath.exists():
        shutil.rmtree(dirpath, ignore_errors=True)
    try:
        os.replace(tmp, dirpath)
    except OSError:  # another process wrote the same entry meanwhile: same inputs, same arrays; keep theirs
        shutil.rmtree(tmp, ignore_errors=True)


#: a feature cache's key list (~100 bytes a key): large enough for a 10 M-sample evaluation set
_MAX_KEYS_BYTES = 1 << 30


def _load(dirpath: Path, inputs: dict[str, Any], dense: bool) -> FeatureSet | None:
    try:
        meta = load_json(dirpath / "meta.json", what="feature cache entry")
    except ParseError:
        return None
    if not isinstance(meta, dict) or meta.get("inputs") != inputs or (dense and not meta.get("has_dense")):
        return None
    try:
        def arr(name: str, mmap: bool = False) -> np.ndarray:
            return np.load(dirpath / name, allow_pickle=False, mmap_mode="r" if mmap else None)

        keys = load_json(dirpath / "keys.json", max_bytes=_MAX_KEYS_BYTES, what="feature cache keys")
        seg = None
        if dense and meta.get("has_seg"):
            flat, shapes = arr("seg_flat.npy"), arr("seg_shapes.npy")
            ends = np.cumsum([int(h) * int(w) for h, w in shapes])
            seg = [flat[e - int(h) * int(w):e].reshape(int(h), int(w)) for e, (h, w) in zip(ends, shapes)]
        fs = FeatureSet(keys=keys, global_feats=arr("global.npy"), pooled=arr("pooled.npy"), labels=arr("labels.npy"),
                        dense=arr("dense.npy", mmap=True) if dense else None, seg=seg,
                        seg_classes=meta.get("seg_classes"), seg_ignore=meta.get("seg_ignore"), cache="hit")
    except (OSError, ValueError):  # ParseError is a ValueError
        return None  # a damaged entry is recomputed, never trusted
    if len(fs.keys) != meta.get("n") or fs.global_feats.shape[0] != len(fs.keys):
        return None
    return fs


def concat_feature_sets(parts: Sequence[FeatureSet]) -> FeatureSet:
    """One feature set from several (in order); their label-map classes and ignore labels must agree."""
    if not parts:
        raise ValueError("no feature sets to concatenate")
    if len(parts) == 1:
        return parts[0]
    first = parts[0]
    for p in parts[1:]:
        if (p.seg is None) != (first.seg is None) or p.seg_classes != first.seg_classes \
                or p.seg_ignore != first.seg_ignore:
            raise ValueError(f"{p.meta.get('set_path')}: label maps (classes {p.seg_classes}, ignore {p.seg_ignore}) "
                             f"do not match {first.meta.get('set_path')} ({first.seg_classes}, {first.seg_ignore})")
        if p.dense is not None and first.dense is not None and p.dense.shape[1:] != first.dense.shape[1:]:
            raise ValueError("cannot concatenate dense maps of different shapes")
    caches = {p.cache for p in parts}
    return FeatureSet(
        keys=[k for p in parts for k in p.keys], global_feats=np.concatenate([p.global_feats for p in parts]),
        pooled=np.concatenate([p.pooled for p in parts]), labels=np.concatenate([p.labels for p in parts]),
        dense=None if any(p.dense is None for p in parts) else np.concatenate([p.dense for p in parts]),
        seg=None if first.seg is None else [s for p in parts for s in (p.seg or [])],
        seg_classes=first.seg_classes, seg_ignore=first.seg_ignore,
        meta={**first.meta, "set_path": " + ".join(str(p.meta.get("set_path")) for p in parts)},
        cache=caches.pop() if len(caches) == 1 else "partial")


def extract_features(model: Any, set_dir: SetPaths, options: FeatureOptions | None = None, *, dense: bool = False,
                     **overrides: Any) -> FeatureSet:
    """Features of every sample of ``set_dir`` (or the first ``limit``), from the cache when it holds them.

    ``set_dir`` may be a list of sets: each is extracted (and cached) on its own, then concatenated in order
    (``limit`` applies per set). ``model``: anything :func:`~defm_data.models.encoder.as_encoder` accepts.
    ``options`` / ``overrides``: :class:`FeatureOptions` (``preset`` overrides the encoder's own). ``dense=True``
    also returns the dense maps and the samples' label maps (for the segmentation probe and PCA).
    ``cache_dir=None`` disables the cache; a transform that cannot describe itself (no ``to_json``) is never
    cached. ``FeatureSet.cache`` is ``hit``, ``miss``, ``off`` (or ``partial`` for a list).
    """
    opts = FeatureOptions.of(options, **overrides)
    if not isinstance(set_dir, (str, os.PathLike)):
        sets = list(set_dir)
        if not sets:
            raise ValueError("extract_features: an empty list of sets")
        return concat_feature_sets([extract_features(model, s, opts, dense=dense) for s in sets])
    encoder = as_encoder(model, preset=opts.preset, kind=opts.kind)
    pipeline = InputPipeline(encoder, opts)
    d = resolve_set_dir(set_dir)
    desc = transform_descriptor(pipeline.transform)
    info = {"set_path": str(d), "preset": _preset_name(pipeline.transform), "kind": encoder.kind,
            "model_class": type(encoder.model).__name__, "order": pipeline.order}
    if opts.cache_dir is None or desc is None:
        fs = _compute(encoder, d, pipeline, opts, dense)
        fs.meta.update(info)
        return fs
    inputs = {"version": CACHE_VERSION, "model": encoder.checksum(), "set": set_fingerprint(d), "transform": desc,
              "size": list(pipeline.hw), "order": pipeline.order, "resample": opts.resample, "limit": opts.limit}
    entry = Path(opts.cache_dir) / _cache_key(inputs)
    fs = _load(entry, inputs, dense)
    if fs is None:
        fs = _compute(encoder, d, pipeline, opts, dense)
        fs.meta.update(info)
        _save(entry, fs, inputs)
        fs.cache = "miss"
    fs.meta.update(info, cache_entry=str(entry))
    return fs


def labelled_features(model: Any, train_set: SetPaths, val_set: SetPaths,
                      opts: FeatureOptions) -> tuple[FeatureSet, FeatureSet, int]:
    """Train and val features for a classification probe, and the number of classes both sets' labels span
    (every sample must have an integer ``labels.class``)."""
    tr = extract_features(model, train_set, opts)
    va = extract_features(model, val_set, opts)
    return tr, va, int(max(tr.class_labels().max(), va.class_labels().max())) + 1
