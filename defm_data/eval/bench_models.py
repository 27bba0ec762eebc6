"""Model benchmark: parameters, FLOPs at 224², latency and memory per batch size on the device at hand.

The DeFM paper's inference-time table, measured for the user's hardware. For each model (random init, full size
unless ``width_mult`` shrinks the CNNs):

* ``params_m``: every parameter the encoder holds, in millions (:func:`defm_data.models.measure.count_parameters`);
* ``gflops``: FLOPs of one forward pass of one image at ``image_size``², counted by
  ``torch.utils.flop_counter.FlopCounterMode`` (a multiply-add is 2 FLOPs; convolutions, matmuls and attention —
  the CPU flash-attention kernel has no built-in formula, so one is registered here: ``4·B·heads·N²·d``);
  ``gmacs = gflops / 2``. How this relates to the paper's "GFLOPs" column (measured): ``docs/models.md``;
* ``latency_ms[bs]``: median wall time of ``repeats`` forward passes of a (bs, 3, S, S) batch after ``warmup``
  passes, under ``torch.inference_mode`` (CUDA: synchronised before and after each pass);
* ``memory_mb[bs]``: CUDA — ``torch.cuda.max_memory_allocated`` during the timed passes (weights, input and
  activations: the paper's "Memory"); CPU — the peak rise of the process's resident set size (``/proc/self/statm``
  sampled every 0.5 ms by a thread; freed heap pages are first returned to the OS with glibc ``malloc_trim`` so
  earlier runs cannot hide this one's allocations) from just before the first (warm-up) pass to the end of the
  timed ones, i.e. activations and workspaces but not the weights or the input, which are already resident;
  ``None`` where ``/proc`` is missing. ``memory_kind`` says which was measured.
"""
from __future__ import annotations

import ctypes
import gc
import os
import statistics
import threading
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Sequence

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from ..models.measure import count_parameters
from ..models.students import CNN_STUDENTS, PAPER_PARAMS_M, create_student

#: family → models in the paper's table order
FAMILIES: dict[str, tuple[str, ...]] = {
    "vit": ("vit_s14", "vit_l14"),
    "resnet": ("resnet18", "resnet34", "resnet50"),
    "regnet": ("regnet_y_400mf", "regnet_y_800mf", "regnet_y_1_6gf", "regnet_x_400mf"),
    "efficientnet": ("efficientnet_b0", "efficientnet_b2", "efficientnet_b4", "efficientnet_b6"),
}
#: models that can be named explicitly but are not in any family's default list
EXTRA_MODELS = ("vit_t14", "vit_b14")
_VIT_ARCH = {"vit_t14": "vit_tiny14", "vit_s14": "vit_small14", "vit_b14": "vit_base14", "vit_l14": "vit_large14"}


def family_of(name: str) -> str:
    for fam, names in FAMILIES.items():
        if name in names:
            return fam
    if name in _VIT_ARCH:
        return "vit"
    raise KeyError(f"unknown model {name!r}; known: {known_models()}")


def known_models() -> list[str]:
    return [m for names in FAMILIES.values() for m in names] + list(EXTRA_MODELS)


def build_model(name: str, width_mult: float = 1.0) -> nn.Module:
    """Random-init encoder ``name``: DeFM ViTs use the SwiGLU FFN of the release; ``width_mult`` narrows CNNs only."""
    if name in _VIT_ARCH:
        from ..models.vit import build_vit

        return build_vit(_VIT_ARCH[name], ffn="swiglu")
    if name in CNN_STUDENTS:
        return create_student(name, width_mult=width_mult) if width_mult != 1.0 else create_student(name)
    raise KeyError(f"unknown model {name!r}; known: {known_models()}")


def _sdpa_cpu_flops(q: Sequence[int], k: Sequence[int], v: Sequence[int], *args: Any, out_shape: Any = None,
                    **kwargs: Any) -> int:
    """FLOPs of softmax(QKᵀ)V from the (B, heads, N, d) shapes: QKᵀ and the V product, 2 per multiply-add."""
    b, h, sq, d = q
    sk, dv = k[-2], v[-1]
    return 2 * b * h * sq * sk * d + 2 * b * h * sq * sk * dv


def _custom_flops() -> dict[Any, Callable[..., int]]:
    op = getattr(torch.ops.aten, "_scaled_dot_product_flash_attention_for_cpu", None)
    return {op: _sdpa_cpu_flops} if op is not None else {}


@torch.inference_mode()
def count_flops(model: nn.Module, image_size: int = 224, *, device: str | torch.device = "cpu") -> int:
    """FLOPs of one forward pass on a single (1, 3, S, S) image (see the module docstring)."""
    model.eval()
    x = torch.zeros(1, 3, image_size, image_size, device=device)
    counter = FlopCounterMode(display=False, custom_mapping=_custom_flops())
    with counter:
        model(x)
    return int(counter.get_total_flops())


def _release_free_heap() -> None:
    """Hand freed heap pages back to the OS (glibc ``malloc_trim``) so an RSS rise reflects new allocations;
    a no-op where glibc is not there."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _rss_bytes() -> int | None:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return None


class _RssPeak:
    """Peak resident set size while the ``with`` block runs (a sampling thread; see the module docstring)."""

    def __init__(self, interval: float = 0.0005) -> None:
        self.interval, self.peak, self._stop = interval, _rss_bytes(), threading.Event()

    def _run(self) -> None:
        while not self._stop.is_set():
            v = _rss_bytes()
            if v is not None and self.peak is not None and v > self.peak:
                self.peak = v
            time.sleep(self.interval)

    def __enter__(self) -> "_RssPeak":
        self.start = self.peak
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join()
        v = _rss_bytes()
        if v is not None and self.peak is not None:
            self.peak = max(self.peak, v)


@dataclass
class BenchRow:
    model: str
    family: str
    params_m: float
    gflops: float
    gmacs: float
    image_size: int
    device: str
    latency_ms: dict[int, float] = field(default_factory=dict)
    memory_mb: dict[int, float | None] = field(default_factory=dict)
    memory_kind: str = ""
    paper_params_m: float | None = None
    width_mult: float = 1.0
    error: str | None = None

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def _resolve_device(device: str | torch.device) -> torch.device:
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def default_batch_sizes(device: str | torch.device) -> tuple[int, ...]:
    """The paper's (128, 1) on CUDA; (1, 8) on CPU so a laptop run finishes."""
    return (128, 1) if _resolve_device(device).type == "cuda" else (1, 8)


@torch.inference_mode()
def time_forward(model: nn.Module, batch_size: int, image_size: int, device: torch.device, *, warmup: int = 2,
                 repeats: int = 5) -> tuple[float, float | None, str]:
    """(median latency ms, memory MB or None, memory kind) of ``repeats`` timed forward passes."""
    x = torch.randn(batch_size, 3, image_size, image_size, generator=torch.Generator().manual_seed(0)).to(device)
    cuda = device.type == "cuda"
    times = []
    # CPU: sample from before the first pass (warm passes reuse the memory the first one took), after giving
    # freed heap memory back, so that earlier runs do not hide this one's allocations
    if not cuda:
        gc.collect()
        _release_free_heap()
    rss = _RssPeak() if not cuda else None
    if rss is not None:
        rss.__enter__()
    try:
        for _ in range(warmup):
            model(x)
        if cuda:
            torch.cuda.synchronize(device)
            torch.cuda.reset_peak_memory_stats(device)
        for _ in range(max(1, repeats)):
            if cuda:
                torch.cuda.synchronize(device)
            t0 = time.perf_counter()
            model(x)
            if cuda:
                torch.cuda.synchronize(device)
            times.append((time.perf_counter() - t0) * 1000.0)
    finally:
        if rss is not None:
            rss.__exit__(None, None, None)
    if cuda:
        return statistics.median(times), torch.cuda.max_memory_allocated(device) / 2**20, "cuda_max_allocated"
    if rss is None or rss.peak is None or rss.start is None:
        return statistics.median(times), None, "unavailable"
    return statistics.median(times), (rss.peak - rss.start) / 2**20, "cpu_rss_delta"


def bench_models(*, families: Sequence[str] | None = None, models: Sequence[str] | None = None,
                 batch_sizes: Sequence[int] | None = None, image_size: int = 224, device: str = "auto",
                 warmup: int = 2, repeats: int = 5, width_mult: float = 1.0,
                 progress: Callable[[str], None] | None = None) -> list[BenchRow]:
    """Benchmark ``models`` (default: every model of ``families``, default all families). A model that fails
    (e.g. out of memory at batch 128) gets a row with ``error`` set instead of stopping the run."""
    dev = _resolve_device(device)
    if models is None:
        fams = list(FAMILIES) if families is None else list(families)
        bad = [f for f in fams if f not in FAMILIES]
        if bad:
            raise ValueError(f"unknown model families {bad}; known: {list(FAMILIES)}")
        names = [m for f in fams for m in FAMILIES[f]]
    else:
        names = list(models)
        for m in names:
            family_of(m)  # unknown names fail before anything is built
    sizes = tuple(batch_sizes) if batch_sizes else default_batch_sizes(dev)
    if any(b < 1 for b in sizes):
        raise ValueError(f"batch sizes must be >= 1, got {list(sizes)}")
    rows = []
    for name in names:
        if progress:
            progress(name)
        model = build_model(name, width_mult).to(dev).eval()
        row = BenchRow(model=name, family=family_of(name), params_m=count_parameters(model) / 1e6, gflops=0.0,
                       gmacs=0.0, image_size=image_size, device=str(dev), paper_params_m=PAPER_PARAMS_M.get(name),
                       width_mult=width_mult if name in CNN_STUDENTS else 1.0)
        try:
            flops = count_flops(model, image_size, device=dev)
            row.gflops, row.gmacs = flops / 1e9, flops / 2e9
            for bs in sizes:
                lat, mem, kind = time_forward(model, bs, image_size, dev, warmup=warmup, repeats=repeats)
                row.latency_ms[bs], row.memory_mb[bs], row.memory_kind = lat, mem, kind
        except (RuntimeError, ValueError) as e:  # OOM and shape errors name the model in the row
            row.error = f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"
        finally:
            del model
            if dev.type == "cuda":
                torch.cuda.empty_cache()
        rows.append(row)
    return rows


def format_bench_table(rows: Sequence[BenchRow]) -> str:
    """Plain-text table: Model | Params (M) | GFLOPs | GMACs x128 | then latency (ms) and memory (MB) per batch."""
    if not rows:
        return "(no models)"
    sizes = sorted({bs for r in rows for bs in r.latency_ms}, key=lambda b: -b)
    mem_kind = next((r.memory_kind for r in rows if r.memory_kind), "")
    mem_label = {"cuda_max_allocated": "peak MB", "cpu_rss_delta": "RSS+ MB"}.get(mem_kind, "mem MB")
    head = ["Model", "Params (M)", "GFLOPs", "GMACs x128"]
    for bs in sizes:
        head += [f"bs{bs} ms", f"bs{bs} {mem_label}"]
    body = []
    for r in rows:
        cells = [r.model + ("" if r.width_mult == 1.0 else f" (x{r.width_mult:g})"), f"{r.params_m:.2f}",
                 f"{r.gflops:.2f}", f"{r.gmacs * 128:.1f}"]
        for bs in sizes:
            lat, mem = r.latency_ms.get(bs), r.memory_mb.get(bs)
            cells += ["-" if lat is None else f"{lat:.2f}", "-" if mem is None else f"{mem:.0f}"]
        if r.error:
            cells.append(r.error)
        body.append(cells)
    widths = [max(len(head[i]), *(len(b[i]) for b in body)) for i in range(len(head))]

    def line(cells: list[str]) -> str:
        return "  ".join(c.ljust(widths[i]) if i == 0 else c.rjust(widths[i]) if i < len(widths) else c
                         for i, c in enumerate(cells))

    dev = rows[0].device
    out = [f"device: {dev}, input {rows[0].image_size}x{rows[0].image_size}; latency = median of timed passes",
           line(head), "  ".join("-" * w for w in widths)]
    out += [line(b) for b in body]
    return "\n".join(out)
