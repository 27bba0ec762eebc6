"""The three-channel log1p depth representation fed to DeFM-style encoders.

Two presets, both on metric depth in metres with 0 = invalid:

``paper`` (DeFM paper, Sec. "Input Normalization"), channel order ``[C1, C2, C3]``:

* ``C1 = (L - L_min) / (L_max - L_min)`` with ``L = log1p(D)``, min/max over the image's **valid** pixels only;
  a flat image (max == min, including a single valid pixel) gives ``C1 = 0``;
* ``C2 = L / log1p(10)``, ``C3 = L / log1p(100)`` (no clipping: the paper has none);
* invalid pixels (0, negative, NaN, ±inf) are set to 0 in every channel *after* the channel math.
  The paper does not say how holes are handled. Using all pixels would let any hole pin ``D_min = 0`` and make C1
  depend on how many holes a crop happens to hold, so the min-max is taken over valid pixels and holes are given a
  fixed 0 (the same value a hole has in C2/C3) so that they stay recognisable.
* No built-in mean/std: normalisation is the identity unless dataset stats are given (:func:`load_stats`).

``defm`` (the released ``leggedrobotics/defm`` preprocessing, which the released weights expect), channel order
``[C_100m, C_10m, C_minmax]`` (the reverse of the paper's order):

* ``nan_to_num`` (NaN, ±inf → 0), ``clip(D, 0, 100)``, ``L = log1p(D)``;
* ch0 ``L / log1p(100)``; ch1 ``clip(L / log1p(9), 0, 1)`` (the release compensates a ``log(10)`` used in
  pretraining with ``log1p(9)``); ch2 per-image min-max of ``L`` over **all** pixels, holes included (so a hole
  pins the minimum to 0), zeros when flat;
* then ``(x - mean) / std`` with the release constants :data:`DEFM_MEAN` / :data:`DEFM_STD`.

The defm preset computes every element with the float32 torch operation the release's vectorised sequence uses
(``nan_to_num`` → ``clamp`` → ``log1p`` → division by the Python-float constants → torchvision-style
``sub(mean).div(std)`` with float32 mean/std), so at native resolution it reproduces ``preprocess_depth_batch`` bit
for bit.

On the CPU both presets run the kernels of :mod:`defm_data.data.log1p3_cpu`, which give the same bits in a
fraction of the time (cache-sized pieces, numpy arithmetic, no full-image masks). ``log1p`` is always torch's own,
whose bits numpy's does not share. numpy input goes through the same kernels, so numpy and torch results are
identical.

**Depth → model input** (:func:`prepare_input`, the one path every consumer uses: ``embed``, the evaluation probes,
the kNN monitors, :meth:`defm_data.models.encoder.Encoder.prepare`), in one of two orders:

* ``metres`` (the default for training crops and for models trained here): resize the metres with a hole-preserving
  resampler (:mod:`defm_data.data.resample`, nearest by default), then the transform at the target size — what the
  multi-crop does, so a probe sees its inputs the way training did;
* ``release`` (the default for released DeFM checkpoints): the transform's channels at the frame's native size,
  a bilinear antialiased resize of the 3-channel tensor (torchvision's ``Resize``), the normalisation, then zero
  padding on the right and bottom to ``pad_multiple`` (32 for the CNNs) — the authors' inference order, so
  features of a released model equal theirs.

The two agree exactly when no resize is needed; with a resize they differ near holes and edges (figures in
``docs/model_input.md``).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from . import log1p3_cpu
from ..errors import DefmError
from ..format.bounded import load_json
from ..util import path_problem


class StatsFileError(DefmError, ValueError):
    """A stats.json that cannot be used as normalisation constants (the message names it)."""

PRESETS = ("paper", "defm")

#: Released DeFM normalisation constants (``defm/utils/utils.py``), channel order [100 m, 10 m, min-max].
DEFM_MEAN: tuple[float, float, float] = (0.248880, 0.495620, 0.492858)
DEFM_STD: tuple[float, float, float] = (0.139357, 0.271314, 0.297177)

_DEFM_MAX_C1 = 100.0  # metres: clip and far-range scale of the release
_DEFM_MAX_C2 = 9.0  # log1p(9) == log(10): the release's mid-range scale


def load_stats(path: str | Path) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Read ``{"mean": [3 floats], "std": [3 floats], ...}`` from a stats.json; returns ``(mean, std)``."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: cannot read stats file (it {path_problem(p)})")
    data = load_json(p, what="stats file", error=StatsFileError)
    if not isinstance(data, dict) or "mean" not in data or "std" not in data:
        raise ValueError(f"{p}: stats file needs 'mean' and 'std' keys")
    try:
        return _check_mean_std(data["mean"], data["std"])
    except ValueError as e:
        raise ValueError(f"{p}: {e}") from e


def _check_mean_std(mean: Sequence[float], std: Sequence[float]) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    try:
        m = tuple(float(v) for v in mean)
        s = tuple(float(v) for v in std)
    except (TypeError, ValueError) as e:
        raise ValueError(f"mean/std must be sequences of 3 numbers ({e})") from e
    if len(m) != 3 or len(s) != 3:
        raise ValueError(f"mean/std must have 3 entries each, got {len(m)} and {len(s)}")
    if not all(math.isfinite(v) for v in m + s) or not all(v > 0 for v in s):
        raise ValueError(f"mean must be finite and std finite and > 0, got mean={m} std={s}")
    return m, s  # type: ignore[return-value]


def _resolve_norm(preset: str, normalize: bool, mean: Sequence[float] | None, std: Sequence[float] | None):
    """The (mean, std) actually applied, or None for the identity."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {PRESETS}")
    if (mean is None) != (std is None):
        raise ValueError("give both mean and std, or neither")
    if not normalize:
        return None
    if mean is not None:
        return _check_mean_std(mean, std)  # type: ignore[arg-type]
    return (DEFM_MEAN, DEFM_STD) if preset == "defm" else None


def _as_batch(depth: torch.Tensor) -> tuple[torch.Tensor, tuple[int, ...]]:
    """(N, H, W) float32 view of the input and the leading shape to restore."""
    if not depth.is_floating_point():
        raise TypeError(f"log1p3: depth must be float metres, got dtype {depth.dtype} (convert integer codes with "
                        "defm_data.format.sample.codes_to_metres first)")
    if depth.ndim == 2:
        lead: tuple[int, ...] = ()
        t = depth.unsqueeze(0)
    elif depth.ndim == 3:
        lead = (depth.shape[0],)
        t = depth
    elif depth.ndim == 4 and depth.shape[1] == 1:
        lead = (depth.shape[0],)
        t = depth[:, 0]
    else:
        raise ValueError(f"log1p3: depth must be (H,W), (B,H,W) or (B,1,H,W), got shape {tuple(depth.shape)}")
    if t.shape[-1] == 0 or t.shape[-2] == 0:
        raise ValueError(f"log1p3: empty image, shape {tuple(depth.shape)}")
    return t.to(torch.float32), lead


MeanStd = tuple[torch.Tensor, torch.Tensor]  # float32 (3,) mean and std on the output's device


def _normalize_(x: torch.Tensor, c: int, mean_std: MeanStd | None) -> torch.Tensor:
    """Channel ``c`` of the output, ``x`` (N,H,W), normalised in place."""
    if mean_std is not None:
        x.sub_(mean_std[0][c]).div_(mean_std[1][c])  # torchvision Normalize's order of operations
    return x


def _numpy_mean_std(mean_std: MeanStd | None) -> log1p3_cpu.NumpyMeanStd:
    if mean_std is None:
        return None
    m, s = (tuple(np.float32(v) for v in x.tolist()) for x in mean_std)
    return m, s  # type: ignore[return-value]


def _defm_channels(t: torch.Tensor, mean_std: MeanStd | None) -> torch.Tensor:
    """(N,H,W) → (N,3,H,W), the release's op sequence (see module docstring).

    On the CPU the kernel of :mod:`~defm_data.data.log1p3_cpu`; elsewhere the release's batched form (masks are cheap
    off the CPU). Both compute every element with the same float32 operations as the release.
    """
    if t.device.type == "cpu":
        return log1p3_cpu.defm_channels(t, _numpy_mean_std(mean_std))
    n, h, w = t.shape
    out = torch.empty((n, 3, h, w), dtype=torch.float32, device=t.device)
    log_d = out[:, 2]
    torch.nan_to_num(t, nan=0.0, posinf=0.0, neginf=0.0, out=log_d)
    log_d.clamp_(min=0.0, max=_DEFM_MAX_C1).log1p_()
    _normalize_(torch.div(log_d, math.log1p(_DEFM_MAX_C1), out=out[:, 0]), 0, mean_std)
    _normalize_(torch.div(log_d, math.log1p(_DEFM_MAX_C2), out=out[:, 1]).clamp_(min=0.0, max=1.0), 1, mean_std)
    flat = log_d.reshape(n, -1)
    lo, hi = flat.min(dim=1)[0].view(n, 1, 1), flat.max(dim=1)[0].view(n, 1, 1)
    span = hi - lo
    ok = span > 0.0
    log_d.copy_(torch.where(ok, (log_d - lo) / torch.where(ok, span, torch.ones_like(span)), torch.zeros_like(log_d)))
    _normalize_(log_d, 2, mean_std)
    return out


def _paper_channels(t: torch.Tensor, mean_std: MeanStd | None) -> torch.Tensor:
    """(N,H,W) → (N,3,H,W): [C1 min-max over valid, C2 /log1p(10), C3 /log1p(100)], holes 0 everywhere.

    On the CPU the kernel of :mod:`~defm_data.data.log1p3_cpu`, which gives every element the bits of
    :func:`_paper_channels_masked` without its full-image masks; the definition itself on other devices and for
    depths so small that log1p could round a valid pixel to 0.
    """
    if t.device.type == "cpu":
        x = log1p3_cpu.paper_channels(t, _numpy_mean_std(mean_std))
        if x is not None:
            return x
    return _paper_channels_masked(t, mean_std)


def _paper_channels_masked(t: torch.Tensor, mean_std: MeanStd | None) -> torch.Tensor:
    """The paper preset with explicit masks: the definition, used off the CPU and for subnormal depths."""
    n = t.shape[0]
    valid = torch.isfinite(t) & (t > 0)
    log_d = torch.log1p(torch.where(valid, t, torch.zeros_like(t))).unsqueeze(1)
    v = valid.unsqueeze(1)
    flat = log_d.reshape(n, -1)
    vflat = v.reshape(n, -1)
    inf = torch.tensor(float("inf"), dtype=t.dtype, device=t.device)
    lo = torch.where(vflat, flat, inf).amin(dim=1).view(n, 1, 1, 1)
    hi = torch.where(vflat, flat, -inf).amax(dim=1).view(n, 1, 1, 1)
    ok = torch.isfinite(lo) & (hi > lo)
    span = torch.where(ok, hi - lo, torch.ones_like(hi))
    base = torch.where(ok, lo, torch.zeros_like(lo))
    c1 = torch.where(ok, (log_d - base) / span, torch.zeros_like(log_d))
    x = torch.cat([c1, log_d / math.log1p(10.0), log_d / math.log1p(100.0)], dim=1)
    x = torch.where(v, x, torch.zeros_like(x))
    for c in range(3):
        _normalize_(x[:, c], c, mean_std)
    return x


def log1p3(
    depth: np.ndarray | torch.Tensor,
    preset: str = "paper",
    *,
    normalize: bool = True,
    mean: Sequence[float] | None = None,
    std: Sequence[float] | None = None,
) -> np.ndarray | torch.Tensor:
    """Three-channel log1p representation of metric depth (metres, 0 = invalid).

    numpy (H,W) → float32 (3,H,W); numpy (B,H,W) → (B,3,H,W). torch (H,W) → (3,H,W); (B,H,W) or (B,1,H,W) →
    (B,3,H,W), float32 on the input's device, fully vectorised over the batch. The min-max channel is per image.

    ``normalize=True`` applies ``(x - mean) / std`` per channel with the given mean/std, else the preset's own
    (``defm``: the release constants; ``paper``: none, i.e. identity). ``normalize=False`` returns raw channels.
    """
    norm = _resolve_norm(preset, normalize, mean, std)
    is_numpy = isinstance(depth, np.ndarray)
    if is_numpy:
        if depth.dtype.kind != "f":
            raise TypeError(f"log1p3: depth must be float metres, got dtype {depth.dtype} (convert integer codes "
                            "with defm_data.format.sample.codes_to_metres first)")
        if depth.ndim not in (2, 3):
            raise ValueError(f"log1p3: numpy depth must be (H,W) or (B,H,W), got shape {depth.shape}")
        arr = np.ascontiguousarray(depth, dtype=np.float32)
        if not arr.flags.writeable:  # a memory map, np.frombuffer: torch refuses to wrap it without a warning
            arr = arr.copy()
        src = torch.from_numpy(arr)
    elif isinstance(depth, torch.Tensor):
        src = depth.detach()
    else:
        raise TypeError(f"log1p3: expected numpy array or torch tensor, got {type(depth).__name__}")
    t, lead = _as_batch(src)
    mean_std = None if norm is None else (torch.as_tensor(norm[0], dtype=torch.float32, device=t.device),
                                          torch.as_tensor(norm[1], dtype=torch.float32, device=t.device))
    x = _defm_channels(t, mean_std) if preset == "defm" else _paper_channels(t, mean_std)
    x = x.reshape(*lead, 3, *x.shape[-2:]) if lead else x[0]
    return x.numpy() if is_numpy else x


class Log1p3Transform:
    """Picklable callable wrapping :func:`log1p3` with fixed settings, for loaders and multi-crop.

    The preset has no default on purpose: ``defm`` matches the released weights, ``paper`` needs dataset stats.
    """

    def __init__(
        self,
        preset: str,
        mean: Sequence[float] | None = None,
        std: Sequence[float] | None = None,
        *,
        normalize: bool = True,
    ) -> None:
        norm = _resolve_norm(preset, normalize, mean, std)  # validates early, in the constructor
        self.preset = preset
        self.normalize = bool(normalize)
        self.mean = None if mean is None else tuple(float(v) for v in mean)
        self.std = None if std is None else tuple(float(v) for v in std)
        self._effective = norm

    @classmethod
    def from_stats(cls, path: str | Path, preset: str = "paper") -> "Log1p3Transform":
        mean, std = load_stats(path)
        return cls(preset, mean, std)

    @classmethod
    def from_dict(cls, cfg: dict[str, Any]) -> "Log1p3Transform":
        """``{"preset": ..., "mean": [...], "std": [...], "normalize": bool, "stats": "path/to/stats.json"}``;
        ``preset`` is required (the presets differ in channel order and normalisation)."""
        cfg = dict(cfg)
        if "preset" not in cfg:
            raise ValueError(f"Log1p3Transform config needs a 'preset' (one of {PRESETS})")
        unknown = set(cfg) - {"preset", "mean", "std", "normalize", "stats"}
        if unknown:
            raise ValueError(f"Log1p3Transform config: unknown keys {sorted(unknown)}")
        if "stats" in cfg and cfg["stats"] is not None:
            if cfg.get("mean") is not None or cfg.get("std") is not None:
                raise ValueError("Log1p3Transform config: give either 'stats' or 'mean'/'std', not both")
            cfg["mean"], cfg["std"] = load_stats(cfg["stats"])
        return cls(cfg["preset"], cfg.get("mean"), cfg.get("std"), normalize=cfg.get("normalize", True))

    def __call__(self, depth: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        return log1p3(depth, self.preset, normalize=self.normalize, mean=self.mean, std=self.std)

    def channels(self, depth: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """The three channels before the mean/std normalisation."""
        return log1p3(depth, self.preset, normalize=False)

    def normalize_channels(self, x: torch.Tensor) -> torch.Tensor:
        """``(x - mean) / std`` per channel of a (B, 3, H, W) tensor (identity when none applies)."""
        return apply_mean_std(x, self._effective)

    def to_json(self) -> dict[str, Any]:
        """Settings with the mean/std that are actually applied (None = identity), for run records."""
        eff = self._effective
        return {
            "preset": self.preset,
            "normalize": self.normalize,
            "mean": None if eff is None else list(eff[0]),
            "std": None if eff is None else list(eff[1]),
        }

    def __repr__(self) -> str:
        return f"Log1p3Transform({self.to_json()})"


# ---------------------------------------------------------------------------------------------------------
# depth -> model input (see the module docstring)

INPUT_ORDERS = ("metres", "release")
SQUARE_MODES = ("resize", "center_crop")
#: a frame at least this many times wider than tall is a 360° LiDAR range image (64 x 1024 to 128 x 2048 are 16-32;
#: the widest camera frames, KITTI's 1242 x 375, 3.3)
PANORAMA_ASPECT = 8


def is_panorama(shape: Sequence[int]) -> bool:
    """Whether a frame of ``shape`` (H, W) is taken for a 360° range image where nothing else says so."""
    return int(shape[-1]) >= PANORAMA_ASPECT * int(shape[-2])


def apply_mean_std(x: torch.Tensor, norm: Any) -> torch.Tensor:
    """``(x - mean) / std`` per channel of a (B, 3, H, W) tensor, ``norm = (mean, std)``; identity for None."""
    if norm is None:
        return x
    m = torch.as_tensor(norm[0], dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    s = torch.as_tensor(norm[1], dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return x.sub(m).div_(s)  # torchvision Normalize's order of operations


def resize_channels(x: torch.Tensor, size: int | Sequence[int], *, antialias: bool | None = None) -> torch.Tensor:
    """(N, C, h, w) → (N, C, H, W), bilinear (``align_corners=False``); antialiased when shrinking (``None``) or as
    given (``True`` is torchvision's ``Resize``). The input itself when the size is already right."""
    hw = (int(size), int(size)) if isinstance(size, int) else (int(size[0]), int(size[1]))
    if tuple(x.shape[-2:]) == hw:
        return x
    aa = (hw[0] < x.shape[-2] or hw[1] < x.shape[-1]) if antialias is None else bool(antialias)
    return torch.nn.functional.interpolate(x, size=hw, mode="bilinear", align_corners=False, antialias=aa)


def pad_to_multiple(x: torch.Tensor, multiple: int, value: float = 0.0) -> torch.Tensor:
    """Pad (..., H, W) on the right and bottom with ``value`` to multiples of ``multiple`` (the release zero-pads
    after the normalisation). The input itself when nothing is needed."""
    h, w = x.shape[-2:]
    ph, pw = (-h) % multiple, (-w) % multiple
    if ph == 0 and pw == 0:
        return x
    return torch.nn.functional.pad(x, (0, pw, 0, ph), mode="constant", value=value)


def _frames(depths: Any, clean: bool = True) -> list[np.ndarray]:
    """Metric depth frames as float32 (H, W) arrays with holes (0, negative, NaN, ±inf) set to 0 (``clean``,
    :func:`_clean`; else as they are)."""
    if isinstance(depths, torch.Tensor):
        depths = depths.detach().cpu().numpy()
    if isinstance(depths, np.ndarray) and depths.ndim == 2:
        depths = depths[None]
    out = []
    for i, d in enumerate(depths):
        d = np.asarray(d, dtype=np.float32)
        if d.ndim != 2 or 0 in d.shape:
            raise ValueError(f"depth frame {i} has shape {d.shape}, expected (H, W) metres")
        out.append(_clean(d) if clean else d)
    if not out:
        raise ValueError("no depth frames given")
    return out


def _clean(d: np.ndarray) -> np.ndarray:
    """Holes (0, negative, NaN, ±inf) as 0, float32."""
    return np.where(np.isfinite(d) & (d > 0), d, np.float32(0.0)).astype(np.float32, copy=False)


def _square(depth: np.ndarray, mode: str, spherical: bool = False, aspect: float = 1.0) -> np.ndarray:
    """The part of a frame that becomes the model input: all of it (``resize``) or its largest centred square
    (``center_crop``); a 360° range image's centred window of its own height (straight ahead) at the target's
    aspect either way, since squashing the whole revolution would shrink azimuth 16-32 times against elevation."""
    if spherical:
        h, w = depth.shape
        cw = min(w, max(1, int(round(h * aspect))))
        left = (w - cw) // 2
        return depth[:, left:left + cw]
    if mode == "resize":
        return depth
    if mode == "center_crop":
        h, w = depth.shape
        s = min(h, w)
        top, left = (h - s) // 2, (w - s) // 2
        return depth[top:top + s, left:left + s]
    raise ValueError(f"unknown resize mode {mode!r}; expected one of {SQUARE_MODES}")


def as_transform(transform: Any) -> Any:
    """A preset name (``paper`` / ``defm``) → its :class:`Log1p3Transform`; a transform object passes through."""
    if isinstance(transform, str):
        return Log1p3Transform(transform)
    if not callable(transform):
        raise TypeError(f"transform must be a preset name or a callable, got {type(transform).__name__}")
    return transform


def prepare_input(depths: Any, size: int | Sequence[int], transform: Any, *, order: str = "metres",
                  resample: str = "nearest", mode: str = "resize", pad_multiple: int = 1,
                  spherical: bool | Sequence[bool] | None = None) -> torch.Tensor:
    """Metric depth frames (a list of (H, W) arrays, a (B, H, W) array or tensor; metres, holes 0 / NaN / inf /
    negative) → the (B, 3, h, w) float32 model input, in ``order`` (see the module docstring).

    ``transform``: a preset name or a transform (``(B, H, W)`` metres → ``(B, 3, H, W)``; the ``release`` order also
    needs its ``channels`` / ``normalize_channels`` split, as :class:`Log1p3Transform` has). ``mode``:
    ``resize`` squashes the whole frame to the size, ``center_crop`` first takes the largest centred square.
    ``resample``: the metres resampler (``metres`` order only). ``pad_multiple``: zero padding on the right and
    bottom to this multiple after the normalisation (``release`` order; 32 for the CNN students). ``spherical``:
    which frames are 360° range images (one flag, or one per frame; None: :func:`is_panorama` by their shape), whose
    centred window of their own height at the target's aspect (straight ahead) is what the model sees, the view the
    training crops' azimuth windows give (:mod:`defm_data.data.multicrop`).
    """
    from .resample import RESAMPLE, resize_depth

    if order not in INPUT_ORDERS:
        raise ValueError(f"unknown input order {order!r}; expected one of {INPUT_ORDERS}")
    if resample not in RESAMPLE:
        raise ValueError(f"resample must be one of {RESAMPLE}, got {resample!r}")
    h, w = (int(size), int(size)) if isinstance(size, int) else (int(size[0]), int(size[1]))
    if h < 1 or w < 1:
        raise ValueError(f"input size must be positive, got {(h, w)}")
    tf = as_transform(transform)
    # nearest neighbour only picks values and the hole rule is pointwise, so with it the small frame is cleaned:
    # the same bits as cleaning the large one first, at a fraction of the cost (1/25 for 640x480 to 112 px)
    late = order == "metres" and resample == "nearest"
    raw = _frames(depths, clean=not late)
    flags = [is_panorama(d.shape) for d in raw] if spherical is None else \
        [bool(spherical)] * len(raw) if isinstance(spherical, bool) else [bool(f) for f in spherical]
    if len(flags) != len(raw):
        raise ValueError(f"spherical: {len(flags)} flags for {len(raw)} frames")
    frames = [_square(d, mode, f, w / h) for d, f in zip(raw, flags)]
    if order == "metres":
        resized = [d if d.shape == (h, w) else resize_depth(d, h, w, resample) for d in frames]
        x = tf(torch.from_numpy(np.stack([_clean(d) for d in resized] if late else resized)))
        if not isinstance(x, torch.Tensor) or x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"transform {tf!r} must map (B,H,W) metres to a (B,3,H,W) tensor")
        return x.float()
    if not (callable(getattr(tf, "channels", None)) and callable(getattr(tf, "normalize_channels", None))):
        raise TypeError(f"the release input order needs a transform with channels() and normalize_channels(), "
                        f"got {tf!r}")
    # frames may differ in size: channels and resize per frame, then one batch
    chans = [resize_channels(torch.as_tensor(tf.channels(torch.from_numpy(d)))[None].float(), (h, w),
                             antialias=True) for d in frames]
    x = tf.normalize_channels(torch.cat(chans))
    return pad_to_multiple(x, int(pad_multiple)) if pad_multiple > 1 else x
