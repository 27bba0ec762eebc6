"""``defm-data view``: a set's or a mixture's frames as a Rerun recording (``.rrd``), in 3D where the frame allows.

Per source, ``/<source>/camera`` holds a ``Pinhole`` from each frame's intrinsics and ``/<source>/camera/depth``
the frame as ``DepthImage(meter=1)`` (float32 metres, 0 = hole), which the viewer back-projects into a point cloud;
``/<source>/record`` holds the frame's JSON record as text. A frame that is not a pinhole frame of planar depth —
no intrinsics, ray distance, or a ``projection`` that is not a pinhole (a LiDAR range image) — goes to
``/<source>/image/depth`` as an image only, and its record text says why. Frames sit on the ``sample`` timeline
(their position in the source, stored order). Columns are sent in blocks of frames (``send_columns``), not one
call per frame.

rerun-sdk is the optional extra ``view`` (``pip install 'defm-data[view]'``). ``.rrd`` files are read only by the
same and the next minor version of the viewer, so the extra pins the minor version.
"""
from __future__ import annotations

import itertools
import json
import os
import re
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from .. import storage
from ..format.projection import NotPinholeError, describe, pinhole_intrinsics
from ..sets.reader import ReadErrors, iter_samples
from ..stream.mixture import load_mixture
from .gather import ReportError

#: frames per ``send_columns`` call (a block of 640×480 float32 frames is 79 MB)
BLOCK = 64
APP_ID = "defm-data"


@dataclass
class ViewSummary:
    out: Path
    frames: dict[str, int] = field(default_factory=dict)  # per source
    image_only: dict[str, int] = field(default_factory=dict)  # of those, frames shown without a camera
    errors: dict[str, int] = field(default_factory=dict)  # samples that did not decode, by reason
    seconds: float = 0.0


def entity_name(source: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]", "_", source) or "_"


def pinhole_problem(meta: dict[str, Any]) -> str | None:
    """Why a frame cannot be back-projected through a pinhole camera, or None when it can."""
    try:
        intrinsics = pinhole_intrinsics(meta)
    except NotPinholeError:
        return f"{describe(meta)} (range, not planar z): not a pinhole frame, shown as an image only"
    if meta.get("depth_type") != "planar":
        return f"depth_type {meta.get('depth_type')!r} (not planar z): not back-projected, shown as an image only"
    if not isinstance(intrinsics, dict):
        return "no intrinsics: shown as an image only"
    return None


class _Columns:
    """The frames of one entity waiting to be sent as columns."""

    def __init__(self) -> None:
        self.index: list[int] = []
        self.depth: list[np.ndarray] = []
        self.intrinsics: list[tuple[float, float, float, float]] = []
        self.text: list[str] = []

    def __len__(self) -> int:
        return len(self.index)


def _record_text(sample: dict[str, Any], problem: str | None) -> str:
    head = f"{sample['key']}" + (f"\n\n{problem}" if problem else "")
    return head + "\n\n" + json.dumps(sample["meta"], indent=1, sort_keys=True)


def _send(rr: Any, rec: Any, base: str, cols: _Columns, camera: bool) -> None:
    n = len(cols)
    times = [rr.TimeColumn("sample", sequence=np.asarray(cols.index, np.int64))]
    if camera:
        k = np.zeros((n, 3, 3), np.float32)
        for i, (fx, fy, cx, cy) in enumerate(cols.intrinsics):
            k[i] = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
        res = np.asarray([[d.shape[1], d.shape[0]] for d in cols.depth], np.float32)
        rec.send_columns(f"{base}/camera", indexes=times,
                         columns=rr.Pinhole.columns(image_from_camera=k, resolution=res))
    fmt = [rr.components.ImageFormat(width=d.shape[1], height=d.shape[0], channel_datatype="F32") for d in cols.depth]
    buffers = [np.ascontiguousarray(d, np.float32).reshape(-1).view(np.uint8) for d in cols.depth]
    rec.send_columns(f"{base}/{'camera' if camera else 'image'}/depth", indexes=times,
                     columns=rr.DepthImage.columns(buffer=buffers, format=fmt, meter=np.ones(n, np.float32)))


def _frames(paths: tuple[Any, ...], errors: ReadErrors) -> Iterator[dict[str, Any]]:
    for p in paths:
        yield from iter_samples(p, errors=errors, with_seg=False)


def write_recording(target: Any, out: str | os.PathLike, *, limit: int | None = None, spawn: bool = False,
                    progress: bool = True) -> ViewSummary:
    """Write ``out`` (.rrd) with up to ``limit`` frames per source (stored order); ``spawn`` opens the viewer."""
    try:
        import rerun as rr
    except ImportError:
        raise ReportError("defm-data view needs rerun-sdk: pip install 'defm-data[view]'") from None
    t0 = time.perf_counter()
    out = Path(out)
    if storage.is_remote(str(out)) or out.is_dir():
        raise ReportError(f"{out}: --out names the local .rrd file to write")
    if limit is not None and limit < 1:
        raise ReportError(f"--limit must be >= 1, got {limit}")
    mixture = load_mixture(target)
    summary = ViewSummary(out)
    tmp = out.with_name(f".{out.name}.part")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        rec = rr.RecordingStream(APP_ID, recording_id=f"defm-data:{storage.display(str(target))}",
                                 send_properties=False)
        rec.save(tmp)
    except OSError as e:
        raise ReportError(f"{out}: cannot write ({e.strerror or e})") from e
    from tqdm import tqdm

    errors = ReadErrors()
    try:
        used: set[str] = set()
        for src in mixture.sources:
            base = f"/{entity_name(src.name)}"
            while base in used:  # two names that sanitise alike ("a b", "a_b") keep entities of their own
                base += "_"
            used.add(base)
            pending = {True: _Columns(), False: _Columns()}
            n = image_only = 0
            with tqdm(total=limit, desc=f"view {src.name}", unit="frame", disable=not progress) as bar:
                for s in itertools.islice(_frames(src.paths, errors), limit):
                    problem = pinhole_problem(s["meta"])
                    cols = pending[problem is None]
                    cols.index.append(n)
                    cols.depth.append(s["depth"])
                    if problem is None:
                        k = s["meta"]["intrinsics"]
                        cols.intrinsics.append((k["fx"], k["fy"], k["cx"], k["cy"]))
                    else:
                        image_only += 1
                    cols.text.append(_record_text(s, problem))
                    n += 1
                    bar.update(1)
                    if len(cols) >= BLOCK:
                        _flush(rr, rec, base, cols, problem is None)
                        pending[problem is None] = _Columns()
            for camera, cols in pending.items():
                if len(cols):
                    _flush(rr, rec, base, cols, camera)
            summary.frames[src.name] = n
            summary.image_only[src.name] = image_only
        rec.flush()
        rec.disconnect()
        os.replace(tmp, out)
    except BaseException:
        try:
            rec.disconnect()
        finally:
            tmp.unlink(missing_ok=True)
        raise
    summary.errors = dict(errors.counts)
    summary.seconds = time.perf_counter() - t0
    if spawn:  # the viewer that ships with rerun-sdk, on the finished file; it outlives this command
        subprocess.Popen([sys.executable, "-m", "rerun", str(out)], start_new_session=True,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return summary


def _flush(rr: Any, rec: Any, base: str, cols: _Columns, camera: bool) -> None:
    _send(rr, rec, base, cols, camera)
    rec.send_columns(f"{base}/record", indexes=[rr.TimeColumn("sample", sequence=np.asarray(cols.index, np.int64))],
                     columns=rr.TextDocument.columns(text=cols.text, media_type=["text/plain"] * len(cols)))
