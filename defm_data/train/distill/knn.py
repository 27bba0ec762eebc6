"""kNN monitors for the students, one per input size (students of different kinds see different crop sizes)."""
from __future__ import annotations

import os
from typing import Any, Mapping

from torch import Tensor

from ...data.transforms import resize_channels
from ...eval.embed import load_labelled_images, set_labels
from ..knn_monitor import KnnMonitor


class KnnSets:
    """``knn_data`` = ``{"train": X, "val": Y}`` with X, Y labelled set directories (read through the one depth →
    input path, :func:`~defm_data.eval.embed.load_labelled_images`, at each student's size; optional
    ``"label_key"``, default ``class``) or ready ``(images, labels)`` tensors / batches (resized here with
    :func:`~defm_data.data.transforms.resize_channels`)."""

    def __init__(self, knn_data: Mapping[str, Any], preset: str, tr: Mapping[str, Any]):
        if "train" not in knn_data or "val" not in knn_data:
            raise ValueError("knn_data must be a mapping with 'train' and 'val' entries")
        self.data, self.preset, self.tr = knn_data, preset, tr
        self.label_key = str(knn_data.get("label_key", "class"))
        self._classes: list[Any] | None = None
        self._monitors: dict[int, KnnMonitor] = {}

    def _classes_of_train(self) -> list[Any]:
        if self._classes is None:
            train = self.data["train"]
            vals = set_labels(train, self.label_key) if isinstance(train, (str, os.PathLike)) else []
            self._classes = sorted({str(v) for v in vals if v is not None})
        return self._classes

    def _at(self, data: Any, size: int) -> Any:
        if isinstance(data, (str, os.PathLike)):
            return load_labelled_images(data, size, self.preset, label_key=self.label_key,
                                        classes=self._classes_of_train())
        if isinstance(data, (tuple, list)) and len(data) == 2 and isinstance(data[0], Tensor):
            return resize_channels(data[0].float(), size), data[1]
        return [(resize_channels(x.float(), size), y) for x, y in data]

    def monitor(self, size: int) -> KnnMonitor:
        if size not in self._monitors:
            d = {k: self._at(self.data[k], size) for k in ("train", "val")}
            self._monitors[size] = KnnMonitor(d, k=int(self.tr["knn_k"]), T=float(self.tr["knn_temperature"]),
                                              batch_size=int(self.tr["knn_batch_size"]))
        return self._monitors[size]
