"""What turns a batch of depth frames into one vector per frame, for ``defm-data embed``: an encoder, or the
encoder-free ``thumbnail`` descriptor (:mod:`defm_data.curate.thumbnail`).

An embedder has two steps so that a reader thread can run the first while the second computes:
``prepare(depths)`` (the input path) and ``encode(prepared)`` → (B, D) float32. ``describe()`` is what identifies
its output (the store's ``embedder`` entry): for an encoder the sha256 of its weights
(:meth:`~defm_data.models.encoder.Encoder.checksum`: names, dtypes, shapes and bytes of every tensor, so a copy or
a re-export of the same weights is the same encoder) and every input setting; for the descriptor its definition.

Encoders are fed by the one depth → input path, :meth:`~defm_data.models.encoder.Encoder.prepare`
(:func:`defm_data.data.transforms.prepare_input`) in the encoder's input order, and give their global feature (the
normalised cls token of a ViT, the LayerNorm'd pooled C5 of a CNN), exactly as the evaluation probes see them.
"""
from __future__ import annotations

import json
import queue
import threading
from typing import Any, Iterable, Iterator, Sequence

import numpy as np
import torch

from ..curate import thumbnail as thumb
from ..curate.store_manifest import sha256_json
from ..data.resample import RESAMPLE
from ..data.transforms import INPUT_ORDERS, SQUARE_MODES
from ..models.encoder import Encoder, as_encoder
from ..models.loading import load_encoder

THUMBNAIL = "thumbnail"


def _json_preset(preset: Any, where: str) -> Any:
    if preset is None or isinstance(preset, (str, int, float, bool)):
        return preset
    if isinstance(preset, dict):
        return json.loads(json.dumps(preset, sort_keys=True))
    to_json = getattr(preset, "to_json", None)
    if callable(to_json):
        return to_json()
    raise ValueError(f"{where}: its input preset {preset!r} cannot describe itself; pass a preset name")


class EncoderEmbedder:
    """An :class:`Encoder`'s global feature, with its input settings."""

    def __init__(self, encoder: Encoder, *, size: int | None = None, mode: str = "resize", order: str | None = None,
                 resample: str = "nearest"):
        if mode not in SQUARE_MODES:
            raise ValueError(f"unknown resize mode {mode!r}; expected one of {SQUARE_MODES}")
        if order is not None and order not in INPUT_ORDERS:
            raise ValueError(f"unknown input order {order!r}; expected one of {INPUT_ORDERS}")
        if resample not in RESAMPLE:
            raise ValueError(f"resample must be one of {RESAMPLE}, got {resample!r}")
        self.encoder = encoder.eval()
        self.order = order or encoder.input_order
        self.size = int(size or encoder.input_size)
        if self.size < 1 or (self.size % encoder.input_multiple and encoder.pad_multiple(self.order) == 1):
            raise ValueError(f"size {self.size} is not a positive multiple of {encoder.input_multiple} "
                             f"({encoder.name})")
        self.mode, self.resample = mode, resample
        self._digest: str | None = None
        self._dim: int | None = None

    def prepare(self, depths: Sequence[np.ndarray]) -> torch.Tensor:
        return self.encoder.prepare(list(depths), self.size, self.mode, order=self.order, resample=self.resample)

    @torch.no_grad()
    def encode(self, x: torch.Tensor) -> np.ndarray:
        return self.encoder(x.to(self.device)).float().cpu().numpy()

    @property
    def device(self) -> torch.device:
        return next(self.encoder.model.parameters()).device

    def to(self, device: Any) -> "EncoderEmbedder":
        self.encoder = self.encoder.to(device)
        return self

    @property
    def dim(self) -> int:
        """The width of the feature, from one forward pass of a constant frame (no attribute is trusted)."""
        if self._dim is None:
            probe = np.full((self.size, self.size), 2.0, np.float32)
            self._dim = int(self.encode(self.prepare([probe])).shape[1])
        return self._dim

    def describe(self) -> dict[str, Any]:
        enc = self.encoder
        if self._digest is None:
            self._digest = enc.checksum()
        return {"name": enc.name, "kind": enc.kind, "digest": self._digest, "source": enc.source,
                "preset": _json_preset(enc.preset, enc.name), "input_size": self.size, "input_order": self.order,
                "mode": self.mode, "resample": self.resample, "dim": self.dim}


class ThumbnailEmbedder:
    """The ``thumbnail`` descriptor at side ``size`` (``size²`` values)."""

    def __init__(self, size: int | None = None, mode: str = "resize"):
        if mode != "resize":
            raise ValueError(f"the thumbnail descriptor squashes the whole frame (mode resize), not {mode!r}")
        self.size = thumb.check_size(thumb.DEFAULT_SIZE if size is None else size)

    def prepare(self, depths: Sequence[np.ndarray]) -> np.ndarray:
        return thumb.thumbnails(depths, self.size)

    def encode(self, x: np.ndarray) -> np.ndarray:
        return x

    def to(self, device: Any) -> "ThumbnailEmbedder":
        return self

    @property
    def dim(self) -> int:
        return self.size * self.size

    def describe(self) -> dict[str, Any]:
        d = thumb.describe(self.size)
        return {**d, "digest": sha256_json(d), "source": THUMBNAIL}


Embedder = EncoderEmbedder | ThumbnailEmbedder


def make_embedder(model: Any, *, checkpoint: Any = None, preset: str | None = None, size: int | None = None,
                  mode: str = "resize", order: str | None = None, resample: str = "nearest",
                  device: Any = None) -> Embedder:
    """``thumbnail``, an :class:`Encoder` (or a module), or anything :func:`~defm_data.load_encoder` takes."""
    if isinstance(model, (EncoderEmbedder, ThumbnailEmbedder)):
        return model
    if isinstance(model, str) and model == THUMBNAIL:
        if checkpoint is not None or preset is not None or order is not None:
            raise ValueError("--model thumbnail takes no checkpoint, preset or input order (only --size)")
        return ThumbnailEmbedder(size, mode)
    if not isinstance(model, torch.nn.Module):  # an Encoder is a module too
        model = load_encoder(model, checkpoint=checkpoint)
    enc = as_encoder(model, preset=preset)
    if device is not None:
        enc = enc.to(device)
    return EncoderEmbedder(enc, size=size, mode=mode, order=order, resample=resample)


def embed_batches(embedder: Embedder, batches: Iterable[list[dict[str, Any]]], *,
                  prefetch: int = 2) -> Iterator[tuple[list[dict[str, Any]], np.ndarray]]:
    """``(batch, vectors (B, D) float32)`` for each batch of samples (dicts with a ``"depth"``), in order.

    The batches are read and prepared in a thread while the previous batch is encoded here, so reading, decoding
    and the input path overlap the encoder's forward pass (torch, zstd, OpenCV and numpy release the GIL in their
    work). A batch's ``"depth"`` arrays are dropped once prepared. An exception in the thread is raised here.
    """
    q: "queue.Queue[Any]" = queue.Queue(maxsize=max(1, prefetch))
    stop = threading.Event()
    done = object()

    def put(item: Any) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for batch in batches:
                x = embedder.prepare([s["depth"] for s in batch])
                for s in batch:
                    s.pop("depth", None)
                if not put((batch, x)):
                    return
            put(done)
        except BaseException as e:  # handed to the consumer, which raises it
            put(e)

    t = threading.Thread(target=produce, name="embed-reader", daemon=True)
    t.start()
    try:
        while True:
            item = q.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            batch, x = item
            yield batch, embedder.encode(x)
    finally:
        stop.set()
        t.join(timeout=10)  # it stops at its next batch; a remote read stuck past its retries is left behind (daemon)


__all__ = ["embed_batches", "Embedder", "EncoderEmbedder", "THUMBNAIL", "ThumbnailEmbedder", "make_embedder"]
