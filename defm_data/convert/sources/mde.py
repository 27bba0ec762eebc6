"""Monocular depth estimation for RGB collections: loading, batched inference and the relative → metres mapping.

The model is any ``transformers`` depth estimator (built for Depth Anything V2) loaded with
``AutoModelForDepthEstimation.from_pretrained(name)`` and its ``AutoImageProcessor``, where ``name`` is a local
checkpoint directory (then ``local_files_only=True``) or a hub id. Only safetensors weights are accepted, so
nothing is ever unpickled.

Two kinds of checkpoint (``config.depth_estimation_type``):

* ``relative``: the prediction is affine-invariant *inverse* depth (disparity-like: larger = nearer).
  DeFM's ``preprocess_depth_dav2`` turns it into pseudo-metric depth per image with min-max normalisation
  ``n = (p - min p) / (max p - min p)`` and ``D = 10 · exp(-5 · n)`` metres. Because ``p`` grows towards the
  camera, the nearest pixel (n = 1) gets 10·e⁻⁵ ≈ 0.067 m and the farthest (n = 0) 10 m: depth falls as
  disparity rises, as it must. (Applying the formula to a depth-like prediction would invert the scene.)
* ``metric``: the prediction is metres already (Depth Anything V2 metric heads: sigmoid · ``max_depth``).

Resolution: the prediction (at the processor's input size, a multiple of the patch size) is resized bilinearly
back to the input image's aspect; its long side is the smallest of the prediction's, the image's and an
optional cap. The relative → metres mapping is applied after that resize.
"""
from __future__ import annotations

import contextlib
import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from ...errors import DefmError
from ...format.bounded import load_json

#: DeFM's pseudo-metric mapping for relative MDE output: D = EXP_SCALE · exp(-EXP_RATE · n)
EXP_SCALE_M = 10.0
EXP_RATE = 5.0
MAPPINGS = ("auto", "exp", "none")
PRECISIONS = ("auto", "fp32", "fp16", "bf16")
KINDS = ("auto", "relative", "metric")
_DTYPES = {"fp32": torch.float32, "fp16": torch.float16, "bf16": torch.bfloat16}


class ModelLoadError(DefmError, ValueError):
    """The checkpoint cannot be found, read or understood; the message names it and says why."""


class FlatPrediction(ValueError):
    """A relative prediction with no spread: min-max normalisation is undefined."""


# ---------------------------------------------------------------------------------------------------------
# the mapping (pure functions: the converter, tests and anyone re-deriving a set use the same definitions)

def minmax_normalise(pred: torch.Tensor, *, rel_eps: float = 1e-6) -> torch.Tensor:
    """Per-map min-max normalisation of one H×W prediction to [0, 1] (float32).

    Raises :class:`FlatPrediction` when the spread is not above ``rel_eps`` of the largest magnitude, where the
    normalised map would be noise (or 0/0).
    """
    p = pred.float()
    lo, hi = p.min(), p.max()
    spread = float(hi - lo)
    if not spread > rel_eps * max(abs(float(hi)), abs(float(lo))):
        raise FlatPrediction(f"prediction spread {spread:.3g} over [{float(lo):.6g}, {float(hi):.6g}]")
    return (p - lo) / (hi - lo)


def exp_pseudo_metric(n: torch.Tensor, *, scale: float = EXP_SCALE_M, rate: float = EXP_RATE) -> torch.Tensor:
    """DeFM's mapping of normalised relative inverse depth to metres: ``scale · exp(-rate · n)``."""
    return scale * torch.exp(-rate * n)


def output_size(image_hw: tuple[int, int], pred_hw: tuple[int, int], max_side: int = 0) -> tuple[int, int]:
    """Output H×W: the image's aspect, long side = min(prediction's, image's, max_side if > 0), never upscaled."""
    ih, iw = image_hw
    long_in = max(ih, iw)
    long_out = min(long_in, max(pred_hw), max_side if max_side > 0 else long_in)
    if long_out == long_in:
        return ih, iw
    s = long_out / long_in
    return max(1, int(ih * s + 0.5)), max(1, int(iw * s + 0.5))


def resize_prediction(pred: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear (antialiased when shrinking) resize of an H×W float prediction, half-pixel centres."""
    if tuple(pred.shape[-2:]) == tuple(size):
        return pred.float()
    return F.interpolate(pred.float()[None, None], size=size, mode="bilinear", align_corners=False,
                         antialias=True)[0, 0]


def to_metres(pred: torch.Tensor, *, kind: str, mapping: str, scale: float = EXP_SCALE_M,
              rate: float = EXP_RATE) -> torch.Tensor:
    """The depth a converter stores, from a (resized) H×W prediction; ``mapping`` is already resolved."""
    if mapping == "exp":
        if kind != "relative":
            raise ValueError("the exp mapping applies to relative (inverse-depth) predictions only")
        return exp_pseudo_metric(minmax_normalise(pred), scale=scale, rate=rate)
    if mapping == "none":
        return pred.float()
    raise ValueError(f"unknown mapping {mapping!r}; expected one of {MAPPINGS[1:]}")


def resolve_mapping(mapping: str, kind: str) -> str:
    """``auto`` → ``exp`` for relative checkpoints, ``none`` (metres as predicted) for metric ones."""
    if mapping not in MAPPINGS:
        raise ValueError(f"unknown mapping {mapping!r}; expected one of {MAPPINGS}")
    if mapping == "auto":
        return "exp" if kind == "relative" else "none"
    if mapping == "exp" and kind == "metric":
        raise ValueError("mapping 'exp' is for relative checkpoints; this checkpoint predicts metric depth "
                         "(use --mapping auto or none)")
    return mapping


def mapping_formula(kind: str, mapping: str, scale: float, rate: float) -> str:
    if mapping == "exp":
        return (f"{scale:g}*exp(-{rate:g}*n) m, n = per-image min-max of the predicted relative inverse depth "
                "(n=1 nearest)")
    if kind == "metric":
        return "metres as predicted"
    return "raw relative prediction (inverse-depth-like, NOT metres)"


# ---------------------------------------------------------------------------------------------------------
# checkpoints

@dataclass(frozen=True)
class ModelSource:
    """Where a checkpoint comes from: a local directory or a hub id (never guessed between the two)."""

    name: str  # as the user gave it
    location: str  # what from_pretrained gets
    local: bool
    revision: str | None = None

    @staticmethod
    def parse(name: str, revision: str | None = None) -> "ModelSource":
        if not name:
            raise ModelLoadError("no model given: pass --model with a checkpoint directory or a hub id")
        p = Path(name).expanduser()
        if p.exists():
            if not p.is_dir():
                raise ModelLoadError(f"{name}: a checkpoint must be a directory (config.json + *.safetensors)")
            if not (p / "config.json").is_file():
                raise ModelLoadError(f"{name}: no config.json in the checkpoint directory")
            return ModelSource(name, str(p.resolve()), True, None)
        looks_like_path = name.startswith((".", "/", "~")) or name.count("/") > 1 or "\\" in name
        if looks_like_path:
            raise ModelLoadError(f"{name}: no such checkpoint directory")
        return ModelSource(name, name, False, revision)

    def kwargs(self) -> dict[str, Any]:
        kw: dict[str, Any] = {"local_files_only": True} if self.local else {}
        if self.revision and not self.local:
            kw["revision"] = self.revision
        return kw


def read_config(source: ModelSource) -> Any:
    """The checkpoint's config (cheap: no weights). Raises ModelLoadError naming the checkpoint."""
    from transformers import AutoConfig

    try:
        return AutoConfig.from_pretrained(source.location, **source.kwargs())
    except (OSError, ValueError, KeyError) as e:
        where = "checkpoint directory" if source.local else "hub id (offline machines need a local directory)"
        raise ModelLoadError(f"{source.name}: cannot read the model config from this {where}: {e}") from None


def checkpoint_kind(config: Any, override: str = "auto") -> str:
    """relative | metric, from ``config.depth_estimation_type`` unless overridden."""
    if override not in KINDS:
        raise ModelLoadError(f"unknown model kind {override!r}; expected one of {KINDS}")
    declared = getattr(config, "depth_estimation_type", None)
    if override != "auto":
        if declared is not None and declared != override:
            raise ModelLoadError(f"--model-kind {override} contradicts the checkpoint's depth_estimation_type "
                                 f"{declared!r}")
        return override
    if declared in ("relative", "metric"):
        return declared
    raise ModelLoadError(f"the checkpoint ({getattr(config, 'model_type', '?')}) does not say whether it predicts "
                         "relative or metric depth; pass --model-kind relative|metric")


def _sha256_file(path: Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


def weights_checksum(files: Sequence[Path]) -> str | None:
    """sha256 of the single weights file (compare with ``sha256sum``), or of the sorted ``name  sha256`` lines
    of a sharded checkpoint."""
    files = sorted(files, key=lambda p: p.name)
    if not files:
        return None
    if len(files) == 1:
        return _sha256_file(files[0])
    lines = "".join(f"{p.name}  {_sha256_file(p)}\n" for p in files)
    return hashlib.sha256(lines.encode()).hexdigest()


def _weight_files(source: ModelSource, commit: str | None) -> list[Path]:
    if source.local:
        return sorted(Path(source.location).glob("*.safetensors"))
    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError:
        return []
    rev = commit or source.revision
    single = try_to_load_from_cache(source.location, "model.safetensors", revision=rev)
    if isinstance(single, str):
        return [Path(single)]
    index = try_to_load_from_cache(source.location, "model.safetensors.index.json", revision=rev)
    if isinstance(index, str):
        doc = load_json(index, what="safetensors index", error=ModelLoadError)
        weight_map = doc.get("weight_map") if isinstance(doc, dict) else None
        names = sorted({str(v) for v in weight_map.values()}) if isinstance(weight_map, dict) else []
        found = [try_to_load_from_cache(source.location, n, revision=rev) for n in names]
        return [Path(f) for f in found if isinstance(f, str)]
    return []


# ---------------------------------------------------------------------------------------------------------
# the estimator

def resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cpu":
        return torch.device("cpu")
    if device == "cuda" or device.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise ModelLoadError(f"--device {device}: CUDA is not available on this machine")
        return torch.device(device)
    raise ModelLoadError(f"unknown device {device!r}; expected auto, cpu, cuda or cuda:N")


def resolve_precision(precision: str, device: torch.device) -> torch.dtype:
    """auto = fp16 autocast on CUDA (11 mantissa bits, enough for DINOv2 features), fp32 on CPU."""
    if precision not in PRECISIONS:
        raise ModelLoadError(f"unknown precision {precision!r}; expected one of {PRECISIONS}")
    if precision == "auto":
        return torch.float16 if device.type == "cuda" else torch.float32
    return _DTYPES[precision]


@dataclass
class InferenceStats:
    images: int = 0
    forwards: int = 0  # model calls (one per input shape within a batch)
    model_s: float = 0.0  # forward + resize + mapping, including the device transfer


class DepthEstimator:
    """One loaded checkpoint: ``preprocess`` (thread-safe, CPU) then ``infer`` (batched, on ``device``)."""

    def __init__(self, model: str, *, revision: str | None = None, kind: str = "auto", device: str = "auto",
                 precision: str = "auto", threads: int = 0):
        from transformers import AutoImageProcessor, AutoModelForDepthEstimation
        from transformers.utils import logging as hf_logging

        if threads > 0:
            torch.set_num_threads(threads)
        hf_logging.disable_progress_bar()  # the engine draws its own bar
        self.source = ModelSource.parse(model, revision)
        self.device = resolve_device(device)
        self.dtype = resolve_precision(precision, self.device)
        kw = self.source.kwargs()
        try:
            self.processor = AutoImageProcessor.from_pretrained(self.source.location, **kw)
            self.model = AutoModelForDepthEstimation.from_pretrained(self.source.location, use_safetensors=True, **kw)
        except (OSError, ValueError, KeyError) as e:
            raise ModelLoadError(f"{model}: cannot load the checkpoint: {e}") from None
        self.model.eval().requires_grad_(False).to(self.device)
        self.config = self.model.config
        self.kind = checkpoint_kind(self.config, kind)
        self.max_depth = float(self.config.max_depth) if self.kind == "metric" and getattr(
            self.config, "max_depth", None) else None
        commit = getattr(self.config, "_commit_hash", None)
        self.revision: str | None = commit or (self.source.revision if not self.source.local else None)
        self.weights_sha256 = weights_checksum(_weight_files(self.source, commit))
        self.stats = InferenceStats()

    @property
    def precision_name(self) -> str:
        return {v: k for k, v in _DTYPES.items()}[self.dtype]

    def describe(self) -> dict[str, Any]:
        """What a sample records about the model."""
        return {"model": self.source.name, "model_type": getattr(self.config, "model_type", None),
                "revision": self.revision, "weights_sha256": self.weights_sha256, "prediction": self.kind,
                "precision": self.precision_name,
                **({"max_depth": self.max_depth} if self.max_depth is not None else {})}

    def preprocess(self, rgb: np.ndarray) -> torch.Tensor:
        """One H×W×3 uint8 RGB image → the processor's (1, 3, h, w) float32 pixel values (CPU)."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"expected an H×W×3 uint8 RGB image, got {rgb.dtype} {rgb.shape}")
        pv = self.processor(images=rgb, return_tensors="pt")["pixel_values"]
        return pv.float()

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.dtype == torch.float32:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=self.dtype)

    def predict(self, pixel_values: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        """Raw predictions (h×w float32 on the device), one per input, batching inputs of equal shape.

        Groups are formed in first-occurrence order, so the same list always runs as the same forward calls.
        """
        groups: dict[tuple[int, ...], list[int]] = {}
        for i, pv in enumerate(pixel_values):
            groups.setdefault(tuple(pv.shape[1:]), []).append(i)
        out: list[torch.Tensor | None] = [None] * len(pixel_values)
        with torch.inference_mode():
            for idxs in groups.values():
                x = torch.cat([pixel_values[i] for i in idxs]).to(self.device, non_blocking=True)
                with self._autocast():
                    pred = self.model(pixel_values=x).predicted_depth
                pred = pred.float()
                if pred.ndim == 4:  # (B, 1, h, w) from some heads
                    pred = pred[:, 0]
                for j, i in enumerate(idxs):
                    out[i] = pred[j]
                self.stats.forwards += 1
        return out  # type: ignore[return-value]

    def infer(self, pixel_values: Sequence[torch.Tensor], image_sizes: Sequence[tuple[int, int]], *,
              mapping: str, max_side: int = 0, scale: float = EXP_SCALE_M,
              rate: float = EXP_RATE) -> list[np.ndarray | FlatPrediction]:
        """Depth maps (float32, H×W at :func:`output_size`) for a batch; a flat relative map is returned as the
        :class:`FlatPrediction` it raised, so one bad image does not sink its batch."""
        import time

        t0 = time.perf_counter()
        mapping = resolve_mapping(mapping, self.kind)
        results: list[np.ndarray | FlatPrediction] = []
        with torch.inference_mode():
            for raw, hw in zip(self.predict(pixel_values), image_sizes):
                size = output_size(hw, tuple(raw.shape[-2:]), max_side)
                try:
                    d = to_metres(resize_prediction(raw, size), kind=self.kind, mapping=mapping, scale=scale,
                                  rate=rate)
                except FlatPrediction as e:
                    results.append(e)
                    continue
                results.append(d.cpu().numpy().astype(np.float32, copy=False))
        self.stats.images += len(pixel_values)
        self.stats.model_s += time.perf_counter() - t0
        return results


# ---------------------------------------------------------------------------------------------------------
# a tiny random checkpoint (tests and benchmarks only: its depth means nothing)

def save_tiny_random_checkpoint(path: str | Path, *, kind: str = "relative", max_depth: int = 20,
                                input_size: int = 70, seed: int = 0) -> Path:
    """Write a randomly initialised, few-thousand-parameter Depth Anything V2 (DINOv2 backbone, patch 14) plus
    its DPT image processor to ``path``, loadable exactly like a real checkpoint directory."""
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config, DPTImageProcessor
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()
    path = Path(path)
    backbone = Dinov2Config(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64,
                            image_size=56, patch_size=14, out_indices=[1, 2], reshape_hidden_states=False,
                            initializer_range=0.2)
    config = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=32, neck_hidden_sizes=[8, 16],
                                 reassemble_factors=[2, 1], fusion_hidden_size=16, head_hidden_size=8,
                                 patch_size=14, initializer_range=0.2, depth_estimation_type=kind,
                                 max_depth=int(max_depth) if kind == "metric" else 1)
    torch.manual_seed(seed)
    model = DepthAnythingForDepthEstimation(config).eval()
    with torch.no_grad():
        # lift the last conv so the ReLU (relative) / sigmoid (metric) output is neither clipped nor saturated
        model.head.conv3.weight.mul_(0.3 if kind == "relative" else 0.1)
        model.head.conv3.bias.fill_(8.0 if kind == "relative" else 0.0)
    model.save_pretrained(path)
    DPTImageProcessor(size={"height": input_size, "width": input_size}, keep_aspect_ratio=True,
                      ensure_multiple_of=14, do_pad=False, image_mean=[0.485, 0.456, 0.406],
                      image_std=[0.229, 0.224, 0.225]).save_pretrained(path)
    return path


def describe_mapping(kind: str, mapping: str, scale: float, rate: float) -> dict[str, Any]:
    m = resolve_mapping(mapping, kind)
    d: dict[str, Any] = {"mapping": m, "formula": mapping_formula(kind, m, scale, rate)}
    if m == "exp":
        d.update({"exp_scale": scale, "exp_rate": rate, "range_m": [scale * math.exp(-rate), scale]})
    return d
