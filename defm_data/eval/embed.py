"""Feature extraction: ``embed_set(set_dir, model, out)`` writes one global feature per sample of a converted set.

Input pipeline: the one depth → input path (:func:`defm_data.data.transforms.prepare_input`) in the encoder's input
order: for a released DeFM checkpoint the authors' order (the preset's channels at the frame's native size, a
bilinear antialiased resize of the 3-channel tensor, a CNN's zero padding to a multiple of 32), for a model trained
here the multi-crop's order (the metres squash-resized, ``mode="resize"``, or cut to the largest centred square,
``"center_crop"``, with centre-aligned **nearest** neighbour so holes are never blended into valid depth, then the
preset); then the encoder's global feature (normalised cls token of a ViT, LayerNorm'd pooled C5 of a CNN), fp32.

Outputs (written to ``<out>.part`` and renamed, so a crash never leaves a truncated file under the final name):

* ``.parquet``: one row per sample: ``row`` int64, ``key``, ``source`` (the record's source), ``split``, ``label``
  (``labels["class"]`` or null), ``class_name`` (or null), ``feature`` fixed-size list<float32>[D]; the schema
  metadata ``defm_embed`` holds the model description (name, kind, preset, input size, dim) as JSON.
* ``.npy``: the (N, D) float32 matrix, plus ``<out stem>.index.parquet`` with the same columns minus ``feature``
  (row i of the matrix is row i of the index). Rows are streamed to disk, so memory stays at one batch.

Samples are read in stored order (:func:`defm_data.sets.reader.iter_samples`); unreadable samples are skipped and counted
in the returned summary (``skipped``), as the reader does. The encoder (or the ``thumbnail`` descriptor) and the
overlap of reading with the forward pass are :mod:`defm_data.eval.embedders`'; the embeddings of a whole mixture,
resumable and spread over processes, are :mod:`defm_data.eval.embed_store`'s.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import torch

from ..data.transforms import SQUARE_MODES, prepare_input
from ..sets.reader import ReadErrors, iter_samples
from ..util import batched
from .embedders import embed_batches, make_embedder

MODES = SQUARE_MODES
INDEX_SUFFIX = ".index.parquet"
#: what ``embed --out`` ends with for a features file of one set (anything else is an embedding store folder)
FEATURE_SUFFIXES = (".parquet", ".npy")


def _label_fields(meta: dict[str, Any]) -> tuple[int | None, str | None]:
    labels = meta.get("labels") or {}
    c = labels.get("class")
    name = labels.get("class_name")
    return (int(c) if c is not None else None), (str(name) if name is not None else None)


def iter_labelled(set_dir: str | os.PathLike, errors: Any = None) -> Iterator[dict[str, Any]]:
    """The set's samples in stored order, as ``{"key", "depth", "source", "split", "label", "class_name"}``."""

    for s in iter_samples(set_dir, errors=errors, with_seg=False):
        meta = s["meta"]
        label, cname = _label_fields(meta)
        yield {"key": s["key"], "depth": s["depth"], "source": str(meta.get("source", "")),
               "split": str(meta.get("split", "")), "label": label, "class_name": cname}


def set_labels(set_dir: str | os.PathLike, label_key: str = "class") -> list[Any]:
    """``labels[label_key]`` of every sample, in stored order (None where absent); reads only the records."""

    return [(s["meta"].get("labels") or {}).get(label_key) for s in iter_samples(set_dir, with_seg=False)]


def load_labelled_images(set_dir: str | os.PathLike, size: int, preset: str = "defm", *, mode: str = "resize",
                         label_key: str = "class", classes: Sequence[Any] | None = None,
                         limit: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(images (N, 3, size, size), labels (N,) int64) of a labelled set — e.g. ``knn_data`` for training monitors
    (the metres-first order of the training crops).

    ``label_key``: which ``labels`` entry (``class``; the synthetic sets also have ``regime``). Integer labels are
    used as they are; other values become their index in ``classes`` (default: the sorted distinct values of this
    set, so pass the train set's list when embedding a validation set). A sample without the label is an error.
    """

    xs, raw = [], []
    for i, s in enumerate(iter_samples(set_dir, with_seg=False)):
        if limit is not None and i >= limit:
            break
        v = (s["meta"].get("labels") or {}).get(label_key)
        if v is None:
            raise ValueError(f"{set_dir}: sample {s['key']!r} has no labels[{label_key!r}]")
        xs.append(s["depth"])
        raw.append(v)
    if not xs:
        raise ValueError(f"{set_dir}: no samples")
    if all(isinstance(v, int) and not isinstance(v, bool) for v in raw):
        ys = [int(v) for v in raw]
    else:
        order = list(classes) if classes is not None else sorted({str(v) for v in raw})
        unknown = sorted({str(v) for v in raw} - {str(c) for c in order})
        if unknown:
            raise ValueError(f"{set_dir}: labels[{label_key!r}] values {unknown} are not in classes {order}")
        index = {str(c): i for i, c in enumerate(order)}
        ys = [index[str(v)] for v in raw]
    return prepare_input(xs, int(size), preset, mode=mode), torch.tensor(ys, dtype=torch.int64)


def labelled_images(sets: Sequence[str | os.PathLike], size: int, preset: str, limit: int | None = None,
                    label_key: str = "class") -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`load_labelled_images` of one or more sets, concatenated (e.g. a training run's kNN monitor data)."""
    parts = [load_labelled_images(s, size, preset, limit=limit, label_key=label_key) for s in sets]
    return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])


def _index_table(rows: list[dict[str, Any]]):
    import pyarrow as pa

    return {
        "row": pa.array([r["row"] for r in rows], pa.int64()),
        "key": pa.array([r["key"] for r in rows], pa.string()),
        "source": pa.array([r["source"] for r in rows], pa.string()),
        "split": pa.array([r["split"] for r in rows], pa.string()),
        "label": pa.array([r["label"] for r in rows], pa.int64()),
        "class_name": pa.array([r["class_name"] for r in rows], pa.string()),
    }


def embed_set(set_dir: str | os.PathLike, model: Any, out: str | os.PathLike, *, batch_size: int = 64,
              preset: str | None = None, size: int | None = None, mode: str = "resize",
              device: str | torch.device | None = None, progress: bool = False, overwrite: bool = True,
              order: str | None = None) -> dict[str, Any]:
    """Embed every sample of ``set_dir`` with ``model`` and write ``out`` (``.parquet`` or ``.npy``).

    ``model``: an :class:`~defm_data.models.encoder.Encoder`, anything :func:`~defm_data.load_encoder` accepts,
    or ``"thumbnail"`` (:mod:`defm_data.curate.thumbnail`; ``size`` is then its side). ``preset`` / ``size`` /
    ``order`` override the encoder's own (a released CNN in the release order takes any size: its input is
    zero-padded to a multiple of 32). Returns ``{"out", "index", "rows", "dim", "skipped", "seconds", "model"}``.
    For the embeddings of a whole mixture, resumable and spread over processes, see
    :func:`defm_data.eval.embed_store.embed_mixture`.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = Path(out)
    if out.suffix not in FEATURE_SUFFIXES:
        raise ValueError(f"{out}: the output must end in .parquet or .npy")
    if mode not in MODES:
        raise ValueError(f"unknown resize mode {mode!r}; expected one of {MODES}")
    if int(batch_size) < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists (pass overwrite=True)")
    embedder = make_embedder(model, preset=preset, size=size, mode=mode, order=order, device=device)
    desc = {**embedder.describe(), "set": str(set_dir)}
    desc.pop("dim", None)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".part")
    raw = out.with_name(out.name + ".raw.part")  # npy: rows streamed here first (N unknown until the end)
    errors = ReadErrors()
    writer = None
    rows_meta: list[dict[str, Any]] = []
    n, dim = 0, None
    t0 = time.perf_counter()
    bar = None
    raw_f = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(desc="embed", unit="img", dynamic_ncols=True)
    try:
        raw_f = raw.open("wb") if out.suffix == ".npy" else None
        for batch, f in embed_batches(embedder, batched(iter_labelled(set_dir, errors), int(batch_size))):
            if dim is None:
                dim = int(f.shape[1])
            meta = [{"row": n + i, **{k: b[k] for k in ("key", "source", "split", "label", "class_name")}}
                    for i, b in enumerate(batch)]
            n += len(batch)
            if raw_f is not None:
                raw_f.write(np.ascontiguousarray(f, dtype="<f4").tobytes())
                rows_meta.extend(meta)
            else:
                cols = _index_table(meta)
                cols["feature"] = pa.FixedSizeListArray.from_arrays(pa.array(f.reshape(-1), pa.float32()), dim)
                table = pa.table(cols)
                if writer is None:
                    schema = table.schema.with_metadata({"defm_embed": json.dumps({**desc, "dim": dim})})
                    writer = pq.ParquetWriter(str(tmp), schema)
                writer.write_table(table.replace_schema_metadata(writer.schema.metadata))
            if bar is not None:
                bar.update(len(batch))
        if raw_f is not None:
            raw_f.close()
            raw_f = None
        if n == 0:
            raise ValueError(f"{set_dir}: no readable samples to embed")
        index_path = None
        if out.suffix == ".npy":
            mat = np.lib.format.open_memmap(str(tmp), mode="w+", dtype=np.float32, shape=(n, dim))
            src = np.memmap(str(raw), dtype="<f4", mode="r", shape=(n, dim))
            step = max(1, (64 << 20) // (4 * dim))  # copy in ~64 MB slices
            for a in range(0, n, step):
                mat[a:a + step] = src[a:a + step]
            mat.flush()
            del mat, src
            index_path = out.with_name(out.stem + INDEX_SUFFIX)
            itable = pa.table(_index_table(rows_meta)).replace_schema_metadata(
                {"defm_embed": json.dumps({**desc, "dim": dim, "features": out.name})})
            itmp = index_path.with_name(index_path.name + ".part")
            pq.write_table(itable, str(itmp))
            os.replace(itmp, index_path)
        else:
            writer.close()
            writer = None
        os.replace(tmp, out)
    finally:
        if raw_f is not None:
            raw_f.close()
        if writer is not None:
            writer.close()
        if bar is not None:
            bar.close()
        for p in (raw, tmp):
            if p.exists():
                p.unlink()
    return {"out": str(out), "index": str(index_path) if index_path else None, "rows": n, "dim": dim,
            "skipped": errors.total, "seconds": time.perf_counter() - t0, "model": desc}


def read_features(path: str | os.PathLike) -> tuple[np.ndarray, "Any"]:
    """(features (N, D) float32, index table) of an :func:`embed_set` output (either format)."""
    import pyarrow.parquet as pq

    p = Path(path)
    if p.suffix == ".npy":
        feats = np.load(p)
        index = pq.read_table(p.with_name(p.stem + INDEX_SUFFIX))
        return feats, index
    table = pq.read_table(p)
    col = table.column("feature").combine_chunks()
    dim = col.type.list_size
    feats = col.values.to_numpy(zero_copy_only=False).reshape(-1, dim).astype(np.float32, copy=False)
    return feats, table.drop(["feature"])


__all__ = ["embed_set", "iter_labelled", "labelled_images", "load_labelled_images", "read_features", "set_labels"]
