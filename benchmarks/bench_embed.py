"""``defm-data embed`` into an embedding store beside the encoder's own forward pass on the same batches, from one run.

For each embedder — the tiny ViT (``vit_tiny14`` at 112 px, the ``tiny`` pretraining config), a small CNN student
(ResNet-18×0.5 + BiFPN at 128 px, the demo's distilled student) and the ``thumbnail`` descriptor (16×16) — rows:

* ``decode``: reading the set with ``iter_samples`` (what any reader pays, for context);
* ``forward``: the encoder's forward pass alone, over the very batches ``embed`` feeds it (decoded and prepared
  beforehand, held in memory); for the thumbnail, which has no forward pass, decoding and describing the frames in
  a plain loop (its floor);
* ``embed, 1 process``: :func:`defm_data.eval.embed_store.embed_mixture` writing a fresh store: read the shards,
  decode, the input path, the forward pass, the Parquet parts and records, the manifest;
* ``embed, N workers`` (``--workers``): the same with N processes.

A row's CPU ms per image (this process and its workers, every thread) says what it costs where no core is free;
img/s and the ratios say what it gets from this machine. Every row runs with the same torch threads (``--threads``, default 1: the VM's two cores are shared, where two
intra-op threads swing by factors under load); ``embed`` reads and prepares the next batch in a thread while the
current one is encoded. Rows run round by round in a rotating order (benchmarks/_rounds.py); a rate is the median
round, a ratio the median of the rounds' own ratios with their range.

Frames: the demo's 160×128 synthetic frames, and 640×480 real-derived frames (the bench_loader frames, uint16 mm),
``--distinct`` frames each stored under several keys (decoding costs the same per sample either way).

Then ``load_mixture_embeddings`` of ``--load-rows`` imported embeddings (D = 384, float16, one Parquet file in a
random order, row groups of 100 000) against a set of that many samples (its manifest and index: an import reads
nothing else), each in a fresh interpreter: seconds, peak RSS, and the growth exponent of the time.

Run: ``python benchmarks/bench_embed.py [--frames 1024] [--rounds 3] [--workers 2] [--threads 1]
[--load-rows 100000 1000000]`` (``--skip-throughput`` for the loader alone).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

from _rounds import per_round_ratio, rotated  # noqa: E402
from bench_stats import write_set  # noqa: E402

from defm_data.convert.sources.synth import REGIMES, render  # noqa: E402
from defm_data.curate.thumbnail import thumbnails  # noqa: E402
from defm_data.eval.embed_store import embed_mixture  # noqa: E402
from defm_data.eval.embedders import EncoderEmbedder, ThumbnailEmbedder  # noqa: E402
from defm_data.format.record import encode_sample  # noqa: E402
from defm_data.format.sample import DepthSample  # noqa: E402
from defm_data.malloc import keep_freed_memory  # noqa: E402
from defm_data.models.encoder import Encoder  # noqa: E402
from defm_data.models.registry import create_model  # noqa: E402
from defm_data.sets.reader import iter_samples  # noqa: E402
from defm_data.util import batched  # noqa: E402

BATCH = 64


def synthetic_encoded(n: int) -> list:
    out = []
    for i in range(n):
        f = render(0, REGIMES[i % 3], i)
        out.append(encode_sample(DepthSample(origin={"path": str(i)}, depth=f.depth), source="bench",
                                 key=f"bench_{i:07d}", float_storage="f16"))
    return out


def real_encoded(n: int, realdata: Path) -> list:
    from bench_loader import base_frames, make_frame

    bases = base_frames(realdata)
    return [encode_sample(DepthSample(origin={"path": str(i)}, codes=make_frame(bases, i), divisor=1000.0),
                          source="bench", key=f"bench_{i:07d}") for i in range(n)]


def embedders() -> dict[str, object]:
    torch.manual_seed(0)
    vit = Encoder(create_model("vit_tiny14").eval(), name="vit_tiny14", preset="defm", input_size=112)
    cnn = Encoder(create_model("resnet18", width_mult=0.5).eval(), name="resnet18x0.5", preset="defm",
                  input_size=128)
    out = {"tiny ViT (vit_tiny14, 112 px)": EncoderEmbedder(vit),
           "CNN student (ResNet-18x0.5 + BiFPN, 128 px)": EncoderEmbedder(cnn),
           "thumbnail (16x16)": ThumbnailEmbedder(16)}
    for e in out.values():
        e.describe()  # the weights' digest, computed once (it is not part of the throughput)
    return out


def cpu_seconds() -> float:
    """CPU time of this process and of its finished children (the forked workers), threads included."""
    import resource

    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def forward_row(embedder, set_dir: Path, n: int):
    """The forward pass alone over embed's own batches, prepared beforehand (the thumbnail: decode and describe)."""
    if isinstance(embedder, ThumbnailEmbedder):
        def loop() -> None:
            for b in batched((s["depth"] for s in iter_samples(set_dir, with_seg=False)), BATCH):
                thumbnails(b, embedder.size)

        return n, loop
    depths = [s["depth"] for s in iter_samples(set_dir, with_seg=False)]
    prepared = [embedder.prepare(b) for b in batched(depths, BATCH)]
    del depths
    return sum(len(x) for x in prepared), lambda: [embedder.encode(x) for x in prepared]


#: in a fresh interpreter; VmHWM, not ru_maxrss, which keeps the forking parent's peak across exec on Linux
LOAD_CHILD = """
import json, re, sys, time
from defm_data.curate.store import load_mixture_embeddings
t0 = time.perf_counter()
e = load_mixture_embeddings(sys.argv[1], sys.argv[2], cache_dir=sys.argv[3])
assert e.status_counts()["ok"] == e.n
hwm = int(re.search(r"VmHWM:\\s+(\\d+)", open("/proc/self/status").read()).group(1)) / 1024
print(json.dumps({"seconds": time.perf_counter() - t0, "peak_mb": hwm}))
"""


def fake_set(d: Path, n: int, per_shard: int = 1000) -> list[str]:
    """A set's manifest and index of ``n`` samples (no shards: an import reads only these); returns the keys."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from defm_data.format import manifest as mf

    d.mkdir(parents=True)
    shards = [{"path": f"bench-{i:06d}.tar", "num_samples": min(per_shard, n - i * per_shard), "bytes": 0,
               "sha256": "0" * 64} for i in range((n + per_shard - 1) // per_shard)]
    keys = [f"bench_{i:09d}_{i * 2654435761 % 2**32:08x}" for i in range(n)]
    pq.write_table(pa.table({"key": keys, "shard": [s["path"] for s in shards for _ in range(s["num_samples"])],
                             "valid_fraction": np.ones(n, np.float32)}), d / mf.INDEX_NAME)
    mf.atomic_write_json(d / mf.MANIFEST_NAME, mf.new_manifest(source="bench", options={}, curation_options=None,
                                                               shards=shards, skipped={}, curation={}))
    return keys


def import_file(path: Path, keys: list[str], dim: int = 384) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    rng = np.random.default_rng(0)
    order = rng.permutation(len(keys))
    arr = np.asarray(keys)
    with pq.ParquetWriter(str(path), pa.schema([("source", pa.string()), ("key", pa.string()),
                                                ("embedding", pa.list_(pa.float16(), dim))])) as w:
        for a in range(0, len(keys), 100_000):
            idx = order[a:a + 100_000]
            v = rng.standard_normal((len(idx), dim)).astype(np.float16)
            w.write_table(pa.table({"source": ["bench"] * len(idx), "key": arr[idx],
                                    "embedding": pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), dim)}))


def loader_rows(sizes: list[int], root: Path) -> None:
    import subprocess

    print("load_mixture_embeddings of imported embeddings (D 384 float16, random order), a fresh interpreter each")
    print(f"{'rows':>10s} {'seconds':>9s} {'rows/s':>10s} {'peak RSS MB':>12s}")
    got = []
    for n in sizes:
        d = root / f"load{n}"
        keys = fake_set(d / "set", n)
        import_file(d / "emb.parquet", keys)
        del keys
        r = subprocess.run([sys.executable, "-c", LOAD_CHILD, str(d / "set"), str(d / "emb.parquet"),
                            str(d / "cache")], check=True, capture_output=True, text=True)
        res = json.loads(r.stdout.strip().splitlines()[-1])
        got.append((n, res["seconds"], res["peak_mb"]))
        print(f"{n:10d} {res['seconds']:9.1f} {n / res['seconds']:10.0f} {res['peak_mb']:12.0f}")
        shutil.rmtree(d, ignore_errors=True)
    if len(got) >= 2:
        (n0, t0, m0), (n1, t1, m1) = got[0], got[-1]
        print(f"growth from {n0} to {n1}: time exponent {np.log(t1 / t0) / np.log(n1 / n0):.2f}, "
              f"peak RSS x{m1 / m0:.2f} for x{n1 / n0:.0f} rows")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=1024)
    ap.add_argument("--per-shard", type=int, default=256)
    ap.add_argument("--distinct", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--realdata", type=Path, default=REPO.parent / "shared" / "realdata")
    ap.add_argument("--load-rows", type=int, nargs="*", default=[100_000, 1_000_000])
    ap.add_argument("--skip-throughput", action="store_true")
    args = ap.parse_args()
    keep_freed_memory()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="bench_embed_") as tmp:
        root = Path(tmp)
        if not args.skip_throughput:
            throughput(args, root)
        if args.load_rows:
            loader_rows(args.load_rows, root)


def throughput(args: argparse.Namespace, root: Path) -> None:
    models = embedders()
    frame_sets = {"160x128 synthetic": synthetic_encoded(args.distinct)}
    if args.realdata.exists():
        frame_sets["640x480 real-derived"] = real_encoded(args.distinct, args.realdata)
    shards = max(1, args.frames // args.per_shard)
    n = shards * args.per_shard
    print(f"{n} frames in {shards} shards per frame size; batch {BATCH}; torch threads {args.threads}; "
          f"{args.rounds} rounds, rows interleaved in a rotating order; {os.cpu_count()} cores")
    print(f"{'frames':22s} {'embedder':44s} {'row':24s} {'img/s':>8s} {'x forward':>10s} {'range':>12s} "
          f"{'CPU ms/img':>10s}")
    for frames_name, encoded in frame_sets.items():
        set_dir = write_set(encoded, root / frames_name.replace(" ", "_"), shards, args.per_shard)
        for model_name, emb in models.items():
            fwd_n, fwd = forward_row(emb, set_dir, n)
            out = root / "store"

            def embed(workers: int, emb=emb) -> None:
                shutil.rmtree(out, ignore_errors=True)
                embed_mixture(set_dir, emb, out, batch_size=BATCH, workers=workers, progress=False)

            def decode() -> None:
                for _ in iter_samples(set_dir, with_seg=False):
                    pass

            runs = {"decode": (n, decode), "forward": (fwd_n, fwd), "embed, 1 process": (n, lambda: embed(1)),
                    f"embed, {args.workers} workers": (n, lambda: embed(args.workers))}
            rates: dict[str, list[float]] = {k: [] for k in runs}
            cpu: dict[str, list[float]] = {k: [] for k in runs}
            for r in range(args.rounds):
                for name in rotated(list(runs), r):
                    k, fn = runs[name]
                    c0, t0 = cpu_seconds(), time.perf_counter()
                    fn()
                    rates[name].append(k / (time.perf_counter() - t0))
                    cpu[name].append((cpu_seconds() - c0) / k * 1e3)
            for name in runs:
                m, lo, hi = per_round_ratio(rates[name], rates["forward"])
                print(f"{frames_name:22s} {model_name:44s} {name:24s} {np.median(rates[name]):8.1f} "
                      f"{m:10.2f} {lo:6.2f}-{hi:.2f} {np.median(cpu[name]):10.2f}")
            w, wlo, whi = per_round_ratio(rates[f"embed, {args.workers} workers"], rates["embed, 1 process"])
            print(f"{'':22s} {'':44s} {args.workers} workers vs 1 process: {w:.2f}x ({wlo:.2f}-{whi:.2f})")
            sys.stdout.flush()
    print(f"load average at the end: {os.getloadavg()[0]:.2f}; "
          f"{json.dumps({'torch': torch.__version__})}")


if __name__ == "__main__":
    main()
