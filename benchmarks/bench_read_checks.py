"""What the readers' checks cost: samples per CPU-second of ``iter_samples``, ``MixtureStream`` and ``verify``
beside the floor.

The floor is the minimal reader FORMAT.md describes — ``tarfile`` + ``zstandard`` + numpy, no checks at all —
over the same shards in the same process. Frames are the bench_loader frames (real Redwood/TUM/SUN/GraspNet
depth, 640×480). ``--before REV`` runs the same measurement with the ``defm_data`` package of a git revision
(its own process), so the cost of the record validator, the strict tar scanner, bounded decoding and the index
checks reads off one table. The versions' processes alternate, ``--repeat`` rounds, and each figure is the best
round (a loaded machine slows rounds, not versions).

The last row times the checks alone on the same samples — the key's characters, the record validator, the key
digest the stream compares with the index row, the zstd frame header — less the ``json.loads`` of the record
that every reader pays, as a share of a streamed sample's time.

Run: ``python benchmarks/bench_read_checks.py [--samples 600] [--before REV]``.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))
from _revisions import export_revision, run_child  # noqa: E402

_CHILD = r"""
import json, sys, tarfile, time
import numpy as np, torch, zstandard
torch.set_num_threads(1)
from defm_data.sets.reader import iter_samples
from defm_data.sets.verify import verify_set
from defm_data.stream import MixtureStream

d, repeat = sys.argv[1], int(sys.argv[2])
shards = sorted(__import__("glob").glob(d + "/*.tar"))

def floor():
    dctx, n = zstandard.ZstdDecompressor(), 0
    for p in shards:
        with tarfile.open(p) as tf:
            for ti in tf:
                if ti.name.endswith(".json"):
                    meta = json.loads(tf.extractfile(ti).read())
                elif ti.name.endswith(".depth.zst"):
                    st = meta["storage"]
                    a = np.frombuffer(dctx.decompress(tf.extractfile(ti).read()), st["dtype"]).reshape(st["shape"])
                    a.astype(np.float32) / np.float32(st["divisor"])
                    n += 1
    return n

def best(fn):
    fn()  # warm the page cache and the imports
    out = []
    for _ in range(repeat):
        t0 = time.process_time()  # CPU seconds: what one core delivers, less sensitive to a shared machine's load
        n = fn()
        out.append(n / (time.process_time() - t0))
    return max(out)

# the checks alone, on every sample: the key's characters, the record validator, the key digest the stream compares
# with its index row, and the zstd frame header read before decoding
from defm_data.format.keys import check_key
from defm_data.format.validate import check_record
from defm_data.stream.index import key_digest
records = []
for p in shards:
    with tarfile.open(p) as tf:
        for ti in tf:
            if ti.name.endswith(".json"):
                raw = tf.extractfile(ti).read()
            elif ti.name.endswith(".depth.zst"):
                records.append((ti.name.split(".", 1)[0], raw, tf.extractfile(ti).read()))

def checks():
    for key, raw, payload in records:
        check_key(key)
        check_record(json.loads(raw), key)
        key_digest(key)
        zstandard.get_frame_parameters(payload)
    return len(records)

def loads_only():
    for key, raw, payload in records:
        json.loads(raw)
    return len(records)

res = {"floor": best(floor),
       "iter_samples": best(lambda: sum(1 for _ in iter_samples(d, with_seg=False))),
       "MixtureStream": best(lambda: sum(1 for _ in MixtureStream(d, index_cache=False, with_seg=False))),
       "verify": best(lambda: verify_set(d).samples_checked),
       "checks": best(checks), "loads": best(loads_only)}
print(json.dumps(res))
"""


def write_set(n: int, d: Path, per_shard: int) -> Path:
    from bench_loader import base_frames, make_frame

    from defm_data.convert.units import index_row
    from defm_data.format import manifest as mf
    from defm_data.format.record import encode_sample
    from defm_data.format.sample import DepthSample
    from defm_data.format.shards import ShardSink

    bases = base_frames(REPO.parent / "shared" / "realdata")
    d.mkdir(parents=True)
    sink = ShardSink(d, "bench", max_count=per_shard)
    for i in range(n):
        key = f"bench_{i:06d}"
        members, rec = encode_sample(DepthSample(origin={"path": f"{i:06d}"}, codes=make_frame(bases, i),
                                                 divisor=1000.0), source="bench", key=key)
        sink.add(key, members, index_row(rec))
    shards, rows = sink.close()
    mf.write_index(d / mf.INDEX_NAME, rows)
    mf.atomic_write_json(d / mf.MANIFEST_NAME, mf.new_manifest(
        source="bench", options={}, curation_options=None, shards=[s.to_json() for s in shards], skipped={},
        curation={"kept": n, "dropped": {}}))
    return d


def run(pythonpath: Path, d: Path, repeat: int) -> dict:
    m = run_child(_CHILD, [d, repeat], pythonpath, cwd=d.parent)
    if "error" in m:
        raise SystemExit(m.get("stderr", m["error"]))
    return m


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=600)
    ap.add_argument("--per-shard", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--before", default=None, help="git revision to compare with (its defm_data package)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_read_checks_") as tmp:
        root = Path(tmp)
        d = write_set(args.samples, root / "set", args.per_shard)
        versions = {"this tree": REPO}
        if args.before:
            versions[args.before[:12]] = export_revision(args.before, root / "before")
        cols: dict[str, dict] = {}
        for _ in range(args.repeat):
            for name, path in versions.items():
                got = run(path, d, 1)
                cols[name] = {k: max(v, cols.get(name, {}).get(k, 0.0)) for k, v in got.items()}
        print(f"{args.samples} frames 640x480 in shards of {args.per_shard}; samples per CPU-second, best of {args.repeat} rounds "
              f"(in brackets: ÷ the floor measured in the same process)")
        print(f"{'reader':16s}" + "".join(f"{c:>24s}" for c in cols))
        for k in ("floor", "iter_samples", "MixtureStream", "verify"):
            cells = "".join(f"{v[k]:15.0f} ({v[k] / v['floor']:.2f}×)" for v in cols.values())
            print(f"{k:16s}{cells}")
        # what the checks take of one streamed sample: their time (less the record's json.loads, which every
        # reader pays, the floor too) ÷ the stream's time, a sample each
        cells = "".join(f"{100 * (1 / v['checks'] - 1 / v['loads']) * v['MixtureStream']:20.1f} %  "
                        for v in cols.values())
        print(f"{'checks':16s}{cells}  (record validator, key digest, zstd frame header: share of a stream sample)")


if __name__ == "__main__":
    main()
