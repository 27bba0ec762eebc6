"""Streaming from object storage: MixtureStream (ranged and cached modes) beside MosaicML Streaming and webdataset.

Run: ``python benchmarks/bench_remote.py [--samples 800] [--latencies 0,20,50] [--workers 4]``
(MosaicML Streaming comes with ``pip install -e ".[bench]"``, best in a virtual environment of its own, since it
pins older numpy; without it that row is skipped).

Setup, all on 127.0.0.1: moto's S3 server in a child process, and in front of it a proxy (another child process)
that holds every request for a fixed latency (0, 20 and 50 ms: the range of first-byte latencies real object
stores show) before forwarding it. The frames are the 640×480 real-derived frames of ``bench_loader.py`` (the
real Redwood, TUM, SUN RGB-D and GraspNet frames, cropped, flipped and rescaled), stored the way each system's
users store them and uploaded to the same server: our shards (zstd depth + JSON record), webdataset tars of 16-bit
PNGs, a Mosaic MDS set of the same PNG bytes. Every loader yields float32 metres, shuffled, through the same
collate (keys + a stacked tensor), in one process and through a DataLoader with ``--workers`` workers.

Reported per loader and latency: samples/s in the steady state (from the first batch to the last, best of
``--repeat`` passes; the time to the first batch, worker start-up included, is printed beside it), read amplification = bytes the proxy
sent back ÷ bytes of the samples yielded (for us the samples' byte ranges; for the peers their stored sample
bytes), the peak size of the loader's local cache folder, and whether our keys equal the local-disk run's.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Iterable

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO / "tests"))

from bench_loader import H, W, base_frames, key_id, make_frame, png_metres, write_mds, write_ours, write_wds  # noqa: E402
from _remote_servers import TEST_KEY_ID, TEST_SECRET, make_bucket, start_moto  # noqa: E402

BUCKET = "bench"
BATCH = 16


# ------------------------------------------------------------------------------------------------- plumbing

def _child(*args: str) -> tuple[subprocess.Popen, int]:
    """One of _aio_s3.py's servers in a child process, and its port."""
    proc = subprocess.Popen([sys.executable, str(REPO / "benchmarks" / "_aio_s3.py"), *args], stdout=subprocess.PIPE,
                            text=True)
    return proc, int(proc.stdout.readline())


def proxy_stats(url: str) -> dict[str, int]:
    import urllib.request

    with urllib.request.urlopen(f"{url}/__proxy_stats", timeout=10) as r:
        return json.loads(r.read())


class Server:
    """The S3 endpoint: ``static`` (_aio_s3.py's read-only endpoint over a folder) or ``moto`` (moto's server), in a
    child process. Objects go in by copying into the served folder (static) or through S3 PUTs (moto)."""

    def __init__(self, kind: str, root: Path):
        self.kind, self.root = kind, root
        if kind == "moto":
            self.moto = start_moto(subprocess_mode=True)
            self.port, self.proc = self.moto.port, None
        else:
            (root / BUCKET).mkdir(parents=True)
            self.proc, self.port = _child("static", str(root))
        self.url = f"http://127.0.0.1:{self.port}"
        if kind == "moto":
            make_bucket(self.url, BUCKET)

    def upload_tree(self, local: Path, prefix: str) -> None:
        if self.kind == "static":
            shutil.copytree(local, self.root / BUCKET / prefix)
            return
        from defm_data.storage import fs as rfs

        for p in sorted(local.rglob("*")):
            if p.is_file():
                rfs.put_file(p, f"s3://{BUCKET}/{prefix}/{p.relative_to(local).as_posix()}")

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.terminate()
            self.proc.wait()
        else:
            self.moto.stop()


def start_proxy(upstream: int, latency_ms: float) -> tuple[subprocess.Popen, str]:
    proc, port = _child("proxy", str(upstream), str(latency_ms))
    return proc, f"http://127.0.0.1:{port}"


def signed(url: str) -> str:
    from defm_data.storage import fs as rfs

    f = rfs.filesystem(url)
    return f.sign(f._strip_protocol(url), expiration=3600)


def dir_size(d: Path) -> int:
    total = 0
    for root, _, files in os.walk(d):
        for f in files:
            try:
                total += os.stat(os.path.join(root, f)).st_size
            except FileNotFoundError:
                pass
    return total


class PeakWatcher:
    """Samples a folder's size every few ms while a pass runs."""

    def __init__(self, d: Path | None):
        self.d, self.peak = d, 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            if self.d is not None and self.d.exists():
                self.peak = max(self.peak, dir_size(self.d))
            time.sleep(0.005)

    def __enter__(self) -> "PeakWatcher":
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join()
        if self.d is not None and self.d.exists():
            self.peak = max(self.peak, dir_size(self.d))


def collate(batch: list[tuple[int, np.ndarray]]) -> tuple[list[int], Any]:
    import torch

    return [k for k, _ in batch], torch.from_numpy(np.stack([d for _, d in batch]))


def in_batches(samples: Iterable[tuple[int, np.ndarray]]) -> Iterable[tuple[list[int], Any]]:
    """In-process batches through the same collate the DataLoader runs use."""
    buf: list = []
    for s in samples:
        buf.append(s)
        if len(buf) == BATCH:
            yield collate(buf)
            buf = []
    if buf:
        yield collate(buf)


# ------------------------------------------------------------------------------------------------- loaders
# each returns a dataset-like iterable of (id, float32 metres) and the bytes one sample "needs" (its stored size)

class OursDataset:
    """MixtureStream as the benchmark sees it: (id, depth) pairs, in-process or through StreamLoader."""

    def __init__(self, src: str, remote: Any, index_cache: Path, workers: int, shuffle_buffer: int | None):
        from defm_data.stream import MixtureStream

        self.stream = MixtureStream(src, seed=0, index_cache=index_cache, with_seg=False, remote=remote,
                                    shuffle_buffer=shuffle_buffer,
                                    transform=lambda s: (key_id(s["key"]), s["depth"]))
        self.workers = workers
        self.sizes = dict(zip(*self._sizes()))

    def _sizes(self):
        ix = self.stream.indexes[0]
        a = ix.arrays()
        import pyarrow.parquet as pq
        from defm_data import storage
        from defm_data.format.manifest import load_manifest

        d = ix.set_dirs[0]
        t = pq.read_table(storage.local_copy(storage.join(d, load_manifest(d)["index"])), columns=["key", "size"])
        return [key_id(k) for k in t.column("key").to_pylist()], t.column("size").to_pylist()

    def passes(self) -> Iterable[tuple[list[int], Any]]:
        if self.workers == 0:
            yield from in_batches(self.stream)
            return
        yield from self.stream.loader(batch_size=BATCH, num_workers=self.workers, collate_fn=collate,
                                      persistent_workers=False)


class WdsDataset:
    def __init__(self, urls: list[str], workers: int, sizes: dict[int, int]):
        self.urls, self.workers, self.sizes = urls, workers, sizes

    def passes(self):
        import webdataset as wds
        from torch.utils.data import DataLoader

        ds = (wds.WebDataset(self.urls, shardshuffle=100, seed=0, empty_check=False, workersplitter=wds.split_by_worker)
              .shuffle(1000).map(lambda s: (key_id(s["__key__"]), png_metres(s["png"]))))
        if self.workers == 0:
            yield from in_batches(ds)
            return
        yield from DataLoader(ds.batched(BATCH, collation_fn=collate), batch_size=None, num_workers=self.workers)


class MosaicDataset:
    def __init__(self, remote: str, cache: Path, workers: int, sizes: dict[int, int]):
        self.remote, self.cache, self.workers, self.sizes = remote, cache, workers, sizes

    def passes(self):
        from streaming import StreamingDataset
        from streaming.base.util import clean_stale_shared_memory
        from torch.utils.data import DataLoader

        clean_stale_shared_memory()
        shutil.rmtree(self.cache, ignore_errors=True)

        class Wrapped(StreamingDataset):
            def __getitem__(self, i):
                s = super().__getitem__(i)
                return key_id(s["key"]), png_metres(s["png"])

        ds = Wrapped(remote=self.remote, local=str(self.cache), shuffle=True, shuffle_seed=9176, batch_size=BATCH)
        if self.workers == 0:
            yield from in_batches(ds)
        else:
            yield from DataLoader(ds, batch_size=BATCH, num_workers=self.workers, collate_fn=collate)
        del ds


def timed(ds, proxy: str | None, cache: Path | None, n: int) -> dict[str, Any]:
    before = proxy_stats(proxy)["body_bytes"] if proxy else 0
    ids: list[int] = []
    first = 0
    with PeakWatcher(cache) as pw:
        t0 = time.perf_counter()
        for keys, depth in ds.passes():
            assert depth.shape[1:] == (H, W) and str(depth.dtype) == "torch.float32"
            if not ids:  # steady state starts with the first batch (worker start-up is reported apart)
                t1, first = time.perf_counter(), len(keys)
            ids += keys
        t2 = time.perf_counter()
    fetched = (proxy_stats(proxy)["body_bytes"] - before) if proxy else 0
    needed = sum(ds.sizes[i] for i in ids)
    assert len(ids) == n, f"yielded {len(ids)} of {n}"
    stream = getattr(ds, "stream", None)  # ours: every checksum (tar headers, zstd xxh64) held, nothing substituted
    clean = None if stream is None else not any(v for k, v in stream.errors.items() if k != "retried")
    return {"rate": (len(ids) - first) / (t2 - t1), "startup": t1 - t0, "amp": fetched / needed if proxy else None,
            "peak": pw.peak, "ids": ids, "clean": clean}


# ------------------------------------------------------------------------------------------------- main

def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=1600)
    ap.add_argument("--per-shard", type=int, default=100)
    ap.add_argument("--latencies", default="0,20,50", help="per-request latencies in ms")
    ap.add_argument("--workers", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--loaders", default="ours-local,ours-ranged,ours-cached,mosaic,webdataset")
    ap.add_argument("--realdata", type=Path, default=REPO.parent / "shared" / "realdata")
    ap.add_argument("--server", choices=("static", "moto"), default="static",
                    help="the S3 endpoint behind the latency proxy (moto's per-request CPU cost dominates on 2 cores)")
    a = ap.parse_args()
    latencies = [float(x) for x in a.latencies.split(",")]
    wanted = a.loaders.split(",")
    try:
        import streaming  # noqa: F401
    except ImportError:
        if "mosaic" in wanted:
            print("(mosaicml-streaming not installed: skipping the MosaicML row; pip install -e '.[bench]')")
            wanted.remove("mosaic")

    import cv2

    tmp = Path(tempfile.mkdtemp(prefix="bench-remote-"))
    server = Server(a.server, tmp / "served")
    env = {"AWS_ACCESS_KEY_ID": TEST_KEY_ID, "AWS_SECRET_ACCESS_KEY": TEST_SECRET, "AWS_DEFAULT_REGION": "us-east-1",
           "AWS_EC2_METADATA_DISABLED": "true", "DEFM_REMOTE_CACHE": str(tmp / "meta-cache"),
           "S3_ENDPOINT_URL": server.url, "AWS_ENDPOINT_URL": server.url}
    os.environ.update(env)
    procs: list[subprocess.Popen] = []
    try:
        bases = base_frames(a.realdata)
        frames = [make_frame(bases, i) for i in range(a.samples)]
        pngs = [cv2.imencode(".png", f)[1].tobytes() for f in frames]
        png_size = {i: len(p) for i, p in enumerate(pngs)}
        ours_dir = write_ours(frames, tmp / "ours", a.per_shard)
        server.upload_tree(ours_dir, "ours")
        wds_urls: list[str] = []
        if "webdataset" in wanted:
            wds_files = write_wds(pngs, tmp / "wds", a.per_shard)
            server.upload_tree(tmp / "wds", "wds")
            wds_urls = [Path(f).name for f in wds_files]
        if "mosaic" in wanted:
            write_mds(pngs, tmp / "mds", a.per_shard)
            server.upload_tree(tmp / "mds", "mds")
        del frames, pngs
        print(f"{a.samples} frames {W}x{H}, {a.per_shard} per shard, {a.server} S3 endpoint; "
              f"ours {dir_size(ours_dir) / 1e6:.0f} MB, "
              f"PNG {sum(png_size.values()) / 1e6:.0f} MB; load average {os.getloadavg()[0]:.2f} at start")

        results: dict[tuple[str, float, int], dict] = {}
        local_ids: dict[int, list[int]] = {}
        for lat in latencies:
            proc, proxy = start_proxy(server.port, lat)
            procs.append(proc)
            os.environ["AWS_ENDPOINT_URL"] = proxy
            os.environ["S3_ENDPOINT_URL"] = proxy  # MosaicML Streaming's endpoint variable
            for workers in (0, a.workers):
                for name in wanted:
                    if name == "ours-local" and lat != latencies[0]:
                        continue
                    cache = None
                    fresh = tmp / f"cache-{len(results)}-{name}"  # a new folder per row: no leftovers of another
                    if name == "ours-local":
                        mk = lambda: OursDataset(str(ours_dir), None, tmp / "ix", workers, None)  # noqa: E731
                        px = None
                    elif name == "ours-ranged":
                        mk = lambda: OursDataset(f"s3://{BUCKET}/ours", "ranged", tmp / "ix", workers, None)  # noqa: E731
                        px = proxy
                    elif name == "ours-cached":
                        cache = fresh
                        mk = lambda: OursDataset(f"s3://{BUCKET}/ours", {"mode": "cached", "cache_dir": str(cache)},  # noqa: E731
                                                 tmp / "ix", workers, None)
                        px = proxy
                    elif name == "mosaic":
                        cache = fresh
                        mk = lambda: MosaicDataset(f"s3://{BUCKET}/mds", cache, workers, png_size)  # noqa: E731
                        px = proxy
                    else:
                        mk = lambda: WdsDataset([f"pipe:curl -s '{signed(f's3://{BUCKET}/wds/{u}')}'"  # noqa: E731
                                                 for u in wds_urls], workers, png_size)
                        px = proxy
                    best = None
                    for rep in range(a.repeat):
                        if cache is not None:
                            cache = fresh.with_name(f"{fresh.name}-{rep}")
                        try:
                            r = timed(mk(), px, cache, a.samples)
                        except Exception as e:  # noqa: BLE001 - a peer failing is a result too; the run goes on
                            print(f"  {lat:4.0f} ms  {name:12s} workers {workers}: FAILED ({type(e).__name__}: "
                                  f"{str(e).splitlines()[0][:160]})", flush=True)
                            continue
                        if best is None or r["rate"] > best["rate"]:
                            best = r
                    if best is None:
                        continue
                    if name == "ours-local":
                        local_ids[workers] = best["ids"]
                    elif name.startswith("ours"):
                        best["same_keys"] = best["ids"] == local_ids.get(workers)
                    results[(name, lat, workers)] = best
                    amp = "" if best["amp"] is None else f"  amplification {best['amp']:.3f}"
                    print(f"  {lat:4.0f} ms  {name:12s} workers {workers}: {best['rate']:7.1f} samples/s "
                          f"(first batch after {best['startup']:.2f} s){amp}"
                          f"  peak cache {best['peak'] / 1e6:6.1f} MB"
                          + (f"  same keys as local: {best['same_keys']}" if "same_keys" in best else "")
                          + ("" if best["clean"] is None else f"  no read errors: {best['clean']}"), flush=True)
            proc.terminate()
            proc.wait()
        print_table(results, latencies, a.workers, wanted)
        print(f"load average at the end: {os.getloadavg()[0]:.2f}")
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        server.stop()
        shutil.rmtree(tmp, ignore_errors=True)


def print_table(results, latencies, workers, wanted) -> None:
    print("\n| loader | latency | samples/s, 1 process | samples/s, %d workers | read amplification | peak cache |" % workers)
    print("| --- | --- | --- | --- | --- | --- |")
    local = {w: results.get(("ours-local", latencies[0], w), {}).get("rate") for w in (0, workers)}
    for lat in latencies:
        for name in wanted:
            if name == "ours-local" and lat != latencies[0]:
                continue
            r0, r4 = results.get((name, lat, 0)), results.get((name, lat, workers))
            if r0 is None or r4 is None:
                continue
            amp = "—" if r4["amp"] is None else f"{r4['amp']:.3f}"
            lat_s = "local disk" if name == "ours-local" else f"{lat:.0f} ms"
            print(f"| {name} | {lat_s} | {r0['rate']:.0f} | {r4['rate']:.0f} | {amp} | {r4['peak'] / 1e6:.0f} MB |")
    for lat in latencies:
        rr = results.get(("ours-ranged", lat, workers))
        mo = results.get(("mosaic", lat, workers))
        if rr and local[workers]:
            line = f"at {lat:.0f} ms: ranged, {workers} workers = {rr['rate'] / local[workers]:.2f}x its local-disk rate"
            if mo:
                line += f", {rr['rate'] / mo['rate']:.2f}x MosaicML Streaming"
            print(line + f"; same keys as local: {rr.get('same_keys')}")


if __name__ == "__main__":
    main()
