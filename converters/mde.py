"""``mde``: RGB image collections → depth with a monocular depth estimator (Depth Anything V2 via transformers).

DeFM's two largest sources (ImageNet-21k, SA-1B) are RGB photos turned into depth this way. Inputs (INPUT is a
folder or one ``.tar``):

* **Image folders.** ``INPUT/<class>/<image>`` (ImageNet style). The class is the top-level folder. Its index is the
  folder's rank among the sorted names of INPUT's top-level folders, or the line number in ``--classes FILE``
  (one name per line, for an index fixed across splits; an image of an unlisted class is skipped). Images can
  sit at any depth; those directly in INPUT carry no class.
* **Tar archives** (SA-1B: ``sa_*.tar`` of ``sa_N.jpg`` + ``sa_N.json``; webdataset shards). They are read in
  place by offset, never extracted. Each image member is one input ``<archive>.tar::<member>``, in archive order.
  The webdataset extension (everything after the first dot of the member's base name) must be an image suffix,
  so ``x.seg.png`` is not an input. A ``<key>.cls`` member (webdataset's class index) labels ``<key>.<img>``.
  With ``--tar-classes stem`` the archive's stem is the class name (ImageNet-21k's per-synset ``n*.tar``),
  indexed like a top-level folder. Other members (SA-1B's ``.json`` masks) are ignored. Only uncompressed tars
  can be read at random; a ``.tar.gz`` is refused with that reason.

Image suffixes: .jpg .jpeg .png .webp .bmp .tif .tiff (any case). Names starting with ``.`` are ignored.
Decoding uses OpenCV (EXIF orientation applied; 16-bit and alpha images become 8-bit RGB).

Depth (see :mod:`defm_data.convert.sources.mde`): relative checkpoints go through DeFM's ``D = 10·exp(-5·n)`` metres, with
n = the per-image min-max of the predicted inverse depth, so n = 1 (nearest) → 0.067 m and n = 0 → 10 m.
Metric checkpoints give metres directly. The output has the input's aspect, and its long side is the
prediction's (or the image's, or ``--max-side``, whichever is smallest). Every record's ``extra.mde`` holds the
model, its revision and weights sha256, the prediction kind, the mapping with its formula, and the image and
model-input sizes.

Throughput: the engine hands the converter a whole work unit (``read_unit``), which runs in batches of
``--batch-size`` consecutive inputs. Loader threads (``--loader-threads``) read, decode and preprocess batch k+1
while the model runs batch k; inputs of equal preprocessed shape share one forward call. Batches depend only on
the unit's items (the plan freezes them), so a resumed, parallel or ``--part`` run computes exactly the same
batches and writes the same bytes. On a GPU use ``--workers 1`` (one model copy) and raise ``--loader-threads``.

Skips (with reasons): ``unreadable``, ``undecodable``, ``too_small`` (short side < ``--min-image-side``),
``constant_image`` (grey-level std < ``--min-image-std``: blank or placeholder frames), ``grayscale`` (only with
``--skip-grayscale``), ``flat_prediction`` (a relative map with no spread), ``unknown_class``, ``bad_label``,
``error_<Type>`` (any other failure on that one image).
"""
from __future__ import annotations

import os
import tarfile
import threading
import time
import warnings
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np

from defm_data.convert.converter import (ConversionError, Converter, ConverterOptions, SkipInput, as_skip, option,
                                        register)
from defm_data.convert.limits import check_file_size, max_file_bytes
from defm_data.convert.sources.depthio import DepthReadError, decode_image
from defm_data.format.sample import DepthSample

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp", ".bmp", ".tif", ".tiff")
_IMAGE_EXTS = {s[1:] for s in IMAGE_SUFFIXES}
TAR_SEP = "::"
_LRU = 4  # archive indexes kept per process
#: failures on one image that skip it (as the engine treats them for whole inputs)


@dataclass
class MdeOptions(ConverterOptions):
    model: str = option("", "checkpoint directory (config.json, *.safetensors, preprocessor_config.json) or, "
                            "online, a hub id such as depth-anything/Depth-Anything-V2-Small-hf", path=True)
    revision: str | None = option(None, "hub revision (branch, tag or commit) of a hub id; ignored for directories")
    model_kind: str = option("auto", "auto (from config.depth_estimation_type) | relative | metric",
                             choices=("auto", "relative", "metric"))
    mapping: str = option("auto", "relative → metres: exp = DeFM's 10·exp(-5·n) (the auto choice for relative "
                                  "checkpoints); none = store the prediction as is (metric: metres; relative: "
                                  "raw inverse depth, NOT metres)", choices=("auto", "exp", "none"))
    exp_scale: float = option(10.0, "exp mapping: depth in metres at n = 0 (the farthest pixel)")
    exp_rate: float = option(5.0, "exp mapping: decay rate; the nearest pixel gets exp_scale·exp(-rate)")
    max_side: int = option(0, "cap on the output's long side in pixels (0 = the model's native output)")
    batch_size: int = option(16, "images per model batch")
    device: str = option("auto", "auto | cpu | cuda | cuda:N")
    precision: str = option("auto", "auto (fp16 autocast on CUDA, fp32 on CPU) | fp32 | fp16 | bf16",
                            choices=("auto", "fp32", "fp16", "bf16"))
    loader_threads: int = option(4, "threads that read, decode and preprocess images while the model runs")
    torch_threads: int = option(0, "torch CPU threads per worker (0 = torch's default)")
    min_image_side: int = option(32, "skip images whose short side is below this many pixels")
    min_image_std: float = option(2.0, "skip images whose grey-level standard deviation (0-255) is below this")
    skip_grayscale: bool = option(False, "also skip images whose three colour channels are (nearly) equal")
    folder_classes: bool = option(True, "label images in INPUT/<class>/... with their top-level folder")
    tar_classes: str = option("cls", "labels of tar members: cls (webdataset <key>.cls) | stem (archive name) | "
                                     "none", choices=("cls", "stem", "none"))
    classes: str | None = option(None, "file of class names, one per line; index = line number (default: "
                                       "sorted top-level folder names)", path=True)
    split: str = option("train", "split recorded in each sample")


# ---------------------------------------------------------------------------------------------------------
# inputs

def _is_image_name(name: str) -> bool:
    return not name.startswith(".") and name.lower().endswith(IMAGE_SUFFIXES)


def _wds_split(member: str) -> tuple[str, str]:
    """webdataset key and extension: ``a/b.c.jpg`` → (``a/b``, ``c.jpg``)."""
    head, _, base = member.rpartition("/")
    stem, dot, ext = base.partition(".")
    return (f"{head}/{stem}" if head else stem), (ext if dot else "")


class TarIndex:
    """The regular members of one uncompressed tar, read in place with ``os.pread`` (thread-safe)."""

    def __init__(self, path: Path):
        self.path = path
        self.entries: dict[str, tuple[int, int]] = {}
        self.images: list[str] = []
        self.cls: dict[str, str] = {}
        self.truncated = False
        try:
            with tarfile.open(path, "r:") as tf:
                while True:
                    try:
                        m = tf.next()
                    except tarfile.ReadError as e:
                        if not self.entries:
                            raise
                        # a cut download: keep what precedes the cut (a member cut short is skipped on read)
                        self.truncated = True
                        warnings.warn(f"mde: {path}: archive ends early after {len(self.entries)} members ({e})")
                        break
                    if m is None:
                        break
                    if not m.isreg() or m.name in self.entries:  # first of duplicate names wins
                        continue
                    self.entries[m.name] = (m.offset_data, m.size)
                    key, ext = _wds_split(m.name)
                    if ext.lower() in _IMAGE_EXTS and not m.name.rpartition("/")[2].startswith("."):
                        self.images.append(m.name)
                    elif ext == "cls":
                        self.cls[key] = m.name
        except tarfile.ReadError as e:
            hint = " (compressed archives cannot be read in place; decompress to .tar)" if _compressed(path) else ""
            raise ConversionError(f"mde: {path}: not a readable uncompressed tar archive: {e}{hint}") from None
        self._fd: int | None = None
        self._lock = threading.Lock()

    def read(self, name: str) -> bytes:
        offset, size = self.entries[name]
        if size > max_file_bytes():
            raise SkipInput("file_too_large", f"{self.path.name}::{name}: {size / 1e6:.0f} MB is more than an image "
                                              "within the pixel limit can take (--max-pixels)")
        with self._lock:
            if self._fd is None:
                self._fd = os.open(self.path, os.O_RDONLY)
            fd = self._fd
        data = os.pread(fd, size, offset)
        if len(data) != size:
            raise SkipInput("unreadable", f"{self.path.name}::{name}: truncated ({len(data)} of {size} bytes)")
        return data

    def __del__(self) -> None:
        # closed when the last reader lets go (an LRU eviction must not pull the fd from under a loader thread)
        if getattr(self, "_fd", None) is not None:
            os.close(self._fd)
            self._fd = None


def _compressed(path: Path) -> bool:
    with open(path, "rb") as f:
        head = f.read(6)
    return head[:2] == b"\x1f\x8b" or head[:3] == b"BZh" or head[:6] == b"\xfd7zXZ\x00" or head[:4] == b"\x28\xb5\x2f\xfd"


def decode_rgb(data: bytes, where: str = "image") -> np.ndarray:
    """H×W×3 uint8 RGB; a :class:`SkipInput` when the bytes are empty, too large by their header, or not an
    image OpenCV decodes."""
    try:
        bgr = decode_image(data, where, flags=cv2.IMREAD_COLOR)
    except DepthReadError as e:
        if e.reason != "unreadable":  # empty_file: say so
            raise
        raise SkipInput("undecodable", e.detail) from None
    if bgr.ndim != 3 or bgr.shape[2] != 3:
        raise SkipInput("undecodable", f"{where}: decodes to shape {bgr.shape}, not a colour image")
    return np.ascontiguousarray(bgr[..., ::-1])


def image_problem(rgb: np.ndarray, *, min_side: int, min_std: float, skip_grayscale: bool) -> tuple[str, str] | None:
    """(reason, detail) when an image should not become depth, else None."""
    h, w = rgb.shape[:2]
    if min(h, w) < min_side:
        return "too_small", f"{w}x{h} px, short side < {min_side}"
    # judge on a thumbnail: cheap, and a few noisy pixels do not make a blank frame informative
    thumb = cv2.resize(rgb, (64, 64), interpolation=cv2.INTER_AREA) if max(h, w) > 64 else rgb
    grey = cv2.cvtColor(thumb, cv2.COLOR_RGB2GRAY)
    std = float(grey.std())
    if std < min_std:
        return "constant_image", f"grey-level std {std:.2f} < {min_std}"
    if skip_grayscale:
        t = thumb.astype(np.int16)
        if max(int(np.abs(t[..., 0] - t[..., 1]).max()), int(np.abs(t[..., 1] - t[..., 2]).max())) <= 2:
            return "grayscale", "the three colour channels are equal"
    return None


@dataclass
class _Prepared:
    item: str
    pixel_values: Any  # torch.Tensor (1, 3, h, w)
    image_hw: tuple[int, int]
    labels: dict[str, Any]


# ---------------------------------------------------------------------------------------------------------
# the converter

@register
class Mde(Converter):
    name = "mde"
    kind = "mde"
    summary = "RGB image folders / tars (ImageNet, SA-1B, webdataset) → Depth Anything V2 depth, 10·exp(-5n) m"
    layout = """INPUT/<class>/*.{jpg,jpeg,png,webp,bmp,tif,tiff}   ImageNet style: class = top-level folder
    INPUT/**/*.tar   uncompressed tars, read in place, one input per image member:
                     SA-1B sa_*.tar (sa_N.jpg + sa_N.json); webdataset (<key>.jpg [+ <key>.cls])
    INPUT may be one .tar.  Needs --model (checkpoint folder or hub id) and transformers."""
    Options = MdeOptions
    options: MdeOptions
    ordered_items = True  # folder by folder, archives in archive order (see items())

    # -- setup ------------------------------------------------------------------------------------------
    def validate(self) -> None:
        from defm_data.convert.sources import mde

        o = self.options
        if o.batch_size < 1 or o.loader_threads < 1 or o.torch_threads < 0 or o.max_side < 0:
            raise ConversionError("mde: need --batch-size >= 1, --loader-threads >= 1, --torch-threads >= 0, "
                                  "--max-side >= 0")
        if not (o.exp_scale > 0 and o.exp_rate > 0):
            raise ConversionError("mde: --exp-scale and --exp-rate must be positive")
        for name, value, allowed in (("model-kind", o.model_kind, mde.KINDS), ("mapping", o.mapping, mde.MAPPINGS),
                                     ("precision", o.precision, mde.PRECISIONS),
                                     ("tar-classes", o.tar_classes, ("cls", "stem", "none"))):
            if value not in allowed:
                raise ConversionError(f"mde: --{name} must be one of {allowed}, got {value!r}")
        assert self.root is not None
        if self.root.is_file() and not self.root.name.lower().endswith(".tar"):
            raise ConversionError(f"mde: input {self.root} must be a folder or a .tar archive")
        try:
            mde.resolve_device(o.device)
            source = mde.ModelSource.parse(o.model, o.revision)
            self.model_kind = mde.checkpoint_kind(mde.read_config(source), o.model_kind)
            self.mapping = mde.resolve_mapping(o.mapping, self.model_kind)
        except ImportError as e:
            raise ConversionError(f"mde: needs transformers (pip install 'defm-data[mde]'): {e}") from None
        except (mde.ModelLoadError, ValueError) as e:
            raise ConversionError(f"mde: {e}") from None
        self._class_list: list[str] | None = None
        if o.classes:
            p = Path(o.classes)
            if not p.is_file():
                raise ConversionError(f"mde: --classes {o.classes}: no such file")
            names = [ln.strip() for ln in p.read_text().splitlines() if ln.strip()]
            if len(set(names)) != len(names):
                raise ConversionError(f"mde: --classes {o.classes}: duplicate class names")
            self._class_list = names
        self._estimator: Any = None
        self._pool: ThreadPoolExecutor | None = None
        self._tars: OrderedDict[str, TarIndex] = OrderedDict()
        self._class_index: dict[str, int] | None = None
        self._lock = threading.Lock()
        self._cache_lock = threading.Lock()
        self.timing = {"decode_s": 0.0, "wait_s": 0.0, "model_s": 0.0, "images": 0, "batches": 0}

    @property
    def estimator(self) -> Any:
        """The model, loaded on first use (so planning in the main process never loads it)."""
        if self._estimator is None:
            from defm_data.convert.sources.mde import DepthEstimator, ModelLoadError

            o = self.options
            try:
                self._estimator = DepthEstimator(o.model, revision=o.revision, kind=o.model_kind, device=o.device,
                                                 precision=o.precision, threads=o.torch_threads)
            except ModelLoadError as e:
                raise ConversionError(f"mde: {e}") from None
            self._describe = {**self._estimator.describe(),
                              **_mapping_record(self.model_kind, self.mapping, o.exp_scale, o.exp_rate)}
        return self._estimator

    # -- enumeration ------------------------------------------------------------------------------------
    def items(self) -> list[str]:
        """Folder by folder (sorted walk): a folder's images (sorted), then its archives (sorted), each in
        archive order, then its subfolders."""
        assert self.root is not None
        if self.root.is_file():
            return [f"{self.root.name}{TAR_SEP}{m}" for m in self._tar(self.root.name).images]
        files = [p for p in self.rel_items("**/*") if not any(part.startswith(".") for part in p.split("/"))]
        clash = next((p for p in files if TAR_SEP in p), None)
        if clash is not None:
            raise ConversionError(f"mde: {self.root / clash}: '{TAR_SEP}' in a file or folder name is reserved for "
                                  "archive members; rename it")

        def walk_order(p: str) -> tuple:  # a folder's images, then its archives, then its subfolders (pre-order)
            folder, _, name = p.rpartition("/")
            return (tuple(folder.split("/")) if folder else (), name.lower().endswith(".tar"), name)

        out: list[str] = []
        for p in sorted((p for p in files if _is_image_name(p.rpartition("/")[2]) or p.lower().endswith(".tar")),
                        key=walk_order):
            if p.lower().endswith(".tar"):
                try:
                    members = self._tar(p).images
                except (ConversionError, OSError) as e:  # one archive that does not open is that archive's skip
                    self.skip_at_enumeration(p, "unreadable_archive", str(e).removeprefix("mde: "))
                    continue
                out.extend(f"{p}{TAR_SEP}{m}" for m in members)
            else:
                out.append(p)
        return out

    def sequence_of(self, item: str) -> str:
        return self._container(item)[0]

    def _container(self, item: str) -> tuple[str, str]:
        """(container, name in it): an archive's relative path, or a folder's (marked with a trailing /)."""
        if TAR_SEP in item:
            tar, _, member = item.partition(TAR_SEP)
            return tar, member
        head, _, name = item.rpartition("/")
        return head + "/", name

    def _tar(self, rel: str) -> TarIndex:
        with self._cache_lock:
            idx = self._tars.get(rel)
            if idx is None:
                assert self.root is not None
                idx = TarIndex(self.root if self.root.is_file() else self.root / rel)
                self._tars[rel] = idx
                while len(self._tars) > _LRU:
                    self._tars.popitem(last=False)
            self._tars.move_to_end(rel)
            return idx

    # -- labels -----------------------------------------------------------------------------------------
    def _class_of(self, name: str) -> dict[str, Any]:
        with self._lock:
            if self._class_index is None:
                names = self._class_list if self._class_list is not None else self._top_level_classes()
                self._class_index = {n: i for i, n in enumerate(names)}
        if self._class_list is not None and name not in self._class_index:
            raise SkipInput("unknown_class", f"class {name!r} is not in --classes {self.options.classes}")
        return {"class": self._class_index[name], "class_name": name} if name in self._class_index else \
            {"class_name": name}

    def _top_level_classes(self) -> list[str]:
        assert self.root is not None
        if self.root.is_file():
            return [self.root.name[:-4]] if self.options.tar_classes == "stem" else []
        names = set()
        for e in os.scandir(self.root):
            if e.name.startswith("."):
                continue
            if e.is_dir() and self.options.folder_classes:
                names.add(e.name)
            elif self.options.tar_classes == "stem" and e.is_file() and e.name.lower().endswith(".tar"):
                names.add(e.name[:-4])
        return sorted(names)

    def _labels(self, item: str) -> dict[str, Any]:
        o = self.options
        container, member = self._container(item)
        if container.endswith("/"):
            rel = container[:-1]
            if o.folder_classes and rel:
                return self._class_of(rel.split("/", 1)[0])
            return {}
        if o.tar_classes == "stem":
            return self._class_of(container.rpartition("/")[2][:-4])
        if o.tar_classes == "cls":
            tar = self._tar(container)
            cls_member = tar.cls.get(_wds_split(member)[0])
            if cls_member is not None:
                text = tar.read(cls_member).decode("utf-8", "replace").strip()
                try:
                    return {"class": int(text)}
                except ValueError:
                    raise SkipInput("bad_label", f"{container}::{cls_member} holds {text[:40]!r}, not an integer") \
                        from None
        return {}

    # -- reading ----------------------------------------------------------------------------------------
    def _read_bytes(self, item: str) -> bytes:
        container, member = self._container(item)
        if container.endswith("/"):
            check_file_size(self.path(item), item)
            return self.path(item).read_bytes()
        return self._tar(container).read(member)

    def _prepare(self, item: str) -> _Prepared | SkipInput:
        """Read, decode, check and preprocess one image (runs in a loader thread)."""
        t0 = time.perf_counter()
        o = self.options
        try:
            try:
                data = self._read_bytes(item)
            except OSError as e:
                return SkipInput("unreadable", str(e))
            rgb = decode_rgb(data, item)
            problem = image_problem(rgb, min_side=o.min_image_side, min_std=o.min_image_std,
                                    skip_grayscale=o.skip_grayscale)
            if problem:
                return SkipInput(problem[0], problem[1])
            labels = self._labels(item)
            return _Prepared(item, self.estimator.preprocess(rgb), rgb.shape[:2], labels)
        except SkipInput as e:
            return e
        except Exception as e:  # one bad image must not sink its batch; as_skip keeps what must stop the run
            failure = as_skip(e)
            if failure is None:
                raise
            return failure
        finally:
            with self._lock:
                self.timing["decode_s"] += time.perf_counter() - t0

    def _submit(self, items: list[str]) -> list[tuple[str, Future]]:
        """Start reading + decoding + preprocessing ``items`` on the loader threads."""
        _ = self.estimator  # loaded here, before a loader thread needs its processor
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.options.loader_threads, thread_name_prefix="mde-load")
        return [(it, self._pool.submit(self._prepare, it)) for it in items]

    def _infer(self, futures: list[tuple[str, Future]]) -> list[tuple[str, DepthSample | SkipInput]]:
        """Wait for one batch's images, run the model on them together, pair each item with its outcome."""
        t0 = time.perf_counter()
        prepared = [(it, f.result()) for it, f in futures]
        self.timing["wait_s"] += time.perf_counter() - t0
        ok = [p for _, p in prepared if isinstance(p, _Prepared)]
        o = self.options
        t1 = time.perf_counter()
        depths = self.estimator.infer([p.pixel_values for p in ok], [p.image_hw for p in ok], mapping=self.mapping,
                                      max_side=o.max_side, scale=o.exp_scale, rate=o.exp_rate) if ok else []
        self.timing["model_s"] += time.perf_counter() - t1
        self.timing["images"] += len(ok)
        self.timing["batches"] += 1
        by_item = {p.item: (SkipInput("flat_prediction", str(d)) if isinstance(d, Exception) else self._sample(p, d))
                   for p, d in zip(ok, depths)}
        return [(it, by_item.get(it, p)) for it, p in prepared]  # type: ignore[misc]

    def _sample(self, p: _Prepared, depth: np.ndarray) -> DepthSample:
        d = self._describe
        extra = {"mde": {**d, "image_size": [int(p.image_hw[0]), int(p.image_hw[1])],
                         "model_input_size": [int(p.pixel_values.shape[-2]), int(p.pixel_values.shape[-1])]}}
        enc = f"RGB → {d['model']} ({d['prediction']}) → {d['formula']}"
        return DepthSample(origin={"path": p.item}, depth=depth, source_encoding=enc,
                           sensor=f"mde:{Path(d['model']).name}", split=self.options.split, labels=p.labels,
                           extra=extra)

    def read_unit(self, items: list[str]) -> Iterator[tuple[str, Iterator[DepthSample]]]:
        """A work unit in batches of ``--batch-size`` consecutive items; batch k+1 is decoded while the model
        runs batch k. Batches depend only on the unit's items, so a resumed or parallel run batches alike."""
        B = self.options.batch_size
        batches = [items[i:i + B] for i in range(0, len(items), B)]
        ahead = self._submit(batches[0]) if batches else []
        for k in range(len(batches)):
            current = ahead
            ahead = self._submit(batches[k + 1]) if k + 1 < len(batches) else []
            for item, outcome in self._infer(current):
                yield item, _emit(outcome)

    def read(self, item: str) -> Iterator[DepthSample]:
        """One image on its own (a batch of one); the engine goes through :meth:`read_unit`."""
        [(_, outcome)] = self._infer(self._submit([item]))
        yield from _emit(outcome)


def _emit(outcome: DepthSample | SkipInput) -> Iterator[DepthSample]:
    if isinstance(outcome, SkipInput):
        raise outcome
    yield outcome


def _mapping_record(kind: str, mapping: str, scale: float, rate: float) -> dict[str, Any]:
    from defm_data.convert.sources.mde import describe_mapping

    return describe_mapping(kind, mapping, scale, rate)
