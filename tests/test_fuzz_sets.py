"""Property-based fuzzing of finished sets: one mutation per example, each in a fresh copy of a real converted set.

Mutations: bit flips in tar headers and in member payloads, truncations of a shard, a record field set to a value
of the wrong type or range (written by a "hostile writer" who re-stamps the manifest's sha256s and the index, so
only the content can give it away), and index rows pointing elsewhere. For every mutation:

* no exception escapes ``iter_samples``, ``MixtureStream`` (two ranks), ``compute_stats`` or ``verify_set``;
* ``verify_set`` fails whenever the mutation changed a byte of the set;
* each rank of the stream yields exactly as many samples as on the intact set;
* a record the validator must refuse is counted as ``corrupt_sample`` by the sequential reader.

Two sets: a small synthetic conversion (with seg maps and labels) and a conversion of real frames from
``../shared/realdata``. Hypothesis runs derandomised (a fixed seed per test), with no deadline and no example
database, so ``make test`` always runs the same 700 + 300 mutations.
"""
from __future__ import annotations

import json
import math
import shutil
import tarfile
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from defm_data.convert.engine import ConvertSpec, convert
from defm_data.format import manifest as mf
from defm_data.format.shards import TarShard
from defm_data.sets.reader import ReadErrors, iter_samples
from defm_data.sets.stats import compute_stats
from defm_data.sets.verify import verify_set
from defm_data.stream import MixtureStream

settings.register_profile("defm-fuzz", derandomize=True, deadline=None, database=None, print_blob=False,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
FUZZ = settings.get_profile("defm-fuzz")
WORLD = 2


@dataclass
class Pristine:
    """A converted set and what the mutations need to know about it."""

    root: Path
    shards: list[str]
    sizes: dict[str, int]
    headers: dict[str, list[int]]  # member header offsets per shard
    payloads: dict[str, list[tuple[int, int]]]  # (data offset, size) of each member per shard
    samples: list[tuple[str, str, list[tuple[str, bytes]]]]  # (shard, key, [(member name, data)]) in order
    per_rank: int


def _pristine(root: Path) -> Pristine:
    m = mf.load_manifest(root)
    shards = [s["path"] for s in m["shards"]]
    headers, payloads, samples, sizes = {}, {}, [], {}
    for name in shards:
        p = root / name
        sizes[name] = p.stat().st_size
        with tarfile.open(p) as tf:
            infos = tf.getmembers()
            headers[name] = [ti.offset for ti in infos]
            payloads[name] = [(ti.offset_data, ti.size) for ti in infos if ti.size]
            by_key: dict[str, list[tuple[str, bytes]]] = {}
            for ti in infos:
                by_key.setdefault(ti.name.split(".", 1)[0], []).append((ti.name, tf.extractfile(ti).read()))
        samples += [(name, k, v) for k, v in by_key.items()]
    n = m["num_samples"]
    assert verify_set(root).ok
    return Pristine(root, shards, sizes, headers, payloads, samples, n // WORLD)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> Pristine:
    out = tmp_path_factory.mktemp("fuzz") / "synthetic"
    convert(ConvertSpec(source="synthetic", root=None, out=str(out), samples_per_shard=2,
                        options={"count": 8, "seed": 5, "width": 48, "height": 36}), progress=False)
    p = _pristine(out)
    assert len(p.samples) == 8 and len(p.shards) == 4
    return p


@pytest.fixture(scope="module")
def real(tmp_path_factory, realdata) -> Pristine:
    """The folder converter over 64×48 crops of the real Redwood frames (mm, with their sensor holes), written as
    the 16-bit PNGs they came from: real values at a size that keeps a thousand examples fast."""
    tree = tmp_path_factory.mktemp("fuzz_in")
    for i in range(2):
        frame = cv2.imread(str(realdata / f"open3d_rgbd/depth/0000{i}.png"), cv2.IMREAD_UNCHANGED)
        for j, (y, x) in enumerate(((0, 0), (200, 300), (400, 540), (100, 100))):
            crop = frame[y:y + 48, x:x + 64]
            assert crop.dtype == np.uint16 and (crop > 0).any()
            cv2.imwrite(str(tree / f"redwood_{i}_{j}.png"), crop)
    out = tree.parent / "real"
    convert(ConvertSpec(source="folder", root=str(tree), out=str(out), samples_per_shard=2,
                        options={"scale": 0.001}), progress=False)
    p = _pristine(out)
    assert len(p.samples) == 8 and len(p.shards) == 4
    return p


# ------------------------------------------------------------------------------------------------- mutations

#: record fields and values each of which breaks a validator rule
BAD_FIELDS = {
    ("storage",): [None, [], "zstd", 3], ("storage", "dtype"): [">u2", "|O", "<i8", None, 2],
    ("storage", "shape"): [[1, 1], [24], [0, 32], [2**40, 2**40], ["24", 32], None], ("storage", "divisor"): [
        0, -1.0, 1e-40, math.nan, math.inf, "1000", True], ("storage", "codec"): ["gzip", None],
    ("storage", "filter"): ["lz4", None], ("storage", "member"): ["../x", "json", 5],
    ("width",): [0, -1, 1.5, "32", None, True, 2**70], ("height",): [0, None, [24]],
    ("valid_fraction",): [-0.1, 1.01, math.nan, None, "0.5"], ("depth_min",): [-1.0, math.inf, None],
    ("depth_max",): [math.nan, "x"], ("depth_median",): [-5.0, None], ("record_version",): [0, 99, "1", None],
    ("key",): ["other", None, 7], ("origin",): [None, "path", []], ("labels",): [None, [], "cone"],
    ("intrinsics",): ["k", [1, 2]], ("depth_type",): ["ray distance", None], ("source",): [None, 1],
    ("split",): [None, []], ("sensor",): [3, []], ("seg",): [None, [], "mask"],
}
INDEX_COLUMNS = ("offset", "size", "key", "shard")


def flip(data: bytearray, pos: int, bit: int) -> None:
    data[pos] ^= 1 << bit


def _rewrite_shard(root: Path, p: Pristine, name: str, replace: dict[str, bytes]) -> None:
    """Rewrite one shard with some members replaced, then re-stamp the index and manifest to match it."""
    (root / name).unlink()
    shard = TarShard(root, name)
    entries = {}
    for sh, key, members in p.samples:
        if sh != name:
            continue
        exts = {n.split(".", 1)[1]: replace.get(n, data) for n, data in members}
        entries[key] = shard.add(key, exts)
    info = shard.close()
    t = pq.read_table(root / mf.INDEX_NAME).to_pylist()
    for r in t:
        if r["shard"] == name and r["key"] in entries:
            r["offset"], r["size"] = entries[r["key"]].offset, entries[r["key"]].size
    pq.write_table(pa.Table.from_pylist(t, schema=mf.INDEX_SCHEMA), root / mf.INDEX_NAME)
    m = json.loads((root / mf.MANIFEST_NAME).read_text())
    for s in m["shards"]:
        if s["path"] == name:
            s["bytes"], s["sha256"] = info.bytes, info.sha256
    m["total_bytes"] = sum(s["bytes"] for s in m["shards"])
    mf.atomic_write_json(root / mf.MANIFEST_NAME, m)


def _set_field(record: dict, path: tuple, value: Any) -> dict:
    out = json.loads(json.dumps(record))
    node = out
    for k in path[:-1]:
        if not isinstance(node.get(k), dict):
            node[k] = {}
        node = node[k]
    node[path[-1]] = value
    return out


@st.composite
def mutations(draw, p: Pristine) -> tuple:
    kind = draw(st.sampled_from(["header_flip", "payload_flip", "any_flip", "truncate", "record", "index"]))
    shard = draw(st.sampled_from(p.shards))
    if kind == "header_flip":
        return kind, shard, draw(st.sampled_from(p.headers[shard])) + draw(st.integers(0, 511)), draw(st.integers(0, 7))
    if kind == "payload_flip":
        off, size = draw(st.sampled_from(p.payloads[shard]))
        return kind, shard, off + draw(st.integers(0, size - 1)), draw(st.integers(0, 7))
    if kind == "any_flip":
        return kind, shard, draw(st.integers(0, p.sizes[shard] - 1)), draw(st.integers(0, 7))
    if kind == "truncate":
        return kind, shard, draw(st.integers(0, p.sizes[shard] - 1))
    if kind == "record":
        j = draw(st.integers(0, len(p.samples) - 1))
        path = draw(st.sampled_from(sorted(BAD_FIELDS)))
        return kind, j, path, draw(st.sampled_from(BAD_FIELDS[path]))
    row = draw(st.integers(0, len(p.samples) - 1))
    col = draw(st.sampled_from(INDEX_COLUMNS))
    if col in ("offset", "size"):
        value = draw(st.one_of(st.integers(-2**40, 2**40), st.sampled_from([-512, 512, 1024, -1])))
    elif col == "key":
        value = draw(st.one_of(st.sampled_from([k for _, k, _ in p.samples]), st.text(max_size=12)))
    else:
        value = draw(st.one_of(st.sampled_from(p.shards), st.text(max_size=12)))
    other = draw(st.integers(0, len(p.samples) - 1))
    return kind, row, col, value, other


def apply(p: Pristine, root: Path, mutation: tuple) -> tuple[bool, bool]:
    """Apply one mutation to the copy at ``root``; returns (bytes changed, the validator must refuse a record)."""
    kind = mutation[0]
    if kind.endswith("flip"):
        _, shard, pos, bit = mutation
        data = bytearray((root / shard).read_bytes())
        flip(data, pos, bit)
        (root / shard).write_bytes(bytes(data))
        return True, False
    if kind == "truncate":
        _, shard, length = mutation
        (root / shard).write_bytes((root / shard).read_bytes()[:length])
        return True, False
    if kind == "record":
        _, j, path, value = mutation
        shard, key, members = p.samples[j]
        name = f"{key}.json"
        record = json.loads(dict(members)[name])
        _rewrite_shard(root, p, shard, {name: json.dumps(_set_field(record, path, value)).encode()})
        return True, True
    _, row, col, value, other = mutation
    rows = pq.read_table(root / mf.INDEX_NAME).to_pylist()
    rows.sort(key=lambda r: (r["shard"], r["offset"]))
    if col in ("offset", "size") and value in (-512, 512, 1024, -1):
        value = rows[row][col] + value if value != 1024 else rows[other][col]
    if rows[row][col] == value:
        return False, False
    rows[row][col] = value
    pq.write_table(pa.Table.from_pylist(rows, schema=mf.INDEX_SCHEMA), root / mf.INDEX_NAME)
    return True, False


def check(p: Pristine, mutation: tuple, scratch: Path) -> None:
    root = Path(tempfile.mkdtemp(dir=scratch))
    try:
        shutil.copytree(p.root, root / "set")
        d = root / "set"
        changed, must_refuse = apply(p, d, mutation)
        errors = ReadErrors()
        n = sum(1 for _ in iter_samples(d, errors=errors))
        event(f"{mutation[0]}: {', '.join(sorted(errors.counts)) or 'no read error'}")
        assert n <= len(p.samples)
        if must_refuse:
            assert errors.counts.get("corrupt_sample", 0) >= 1, (mutation, errors.counts)
        for rank in range(WORLD):
            stream = MixtureStream(d, index_cache=False, rank=rank, world_size=WORLD)
            assert sum(1 for _ in stream) == p.per_rank == len(stream)
        compute_stats(d, root / "stats.json", plot=False, progress=False, resume=False)
        rep = verify_set(d)
        if changed:
            assert not rep.ok, mutation
    finally:
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    """Copies live in memory where there is a tmpfs: the readers' work, not the disk's fsyncs, is what is timed."""
    shm = Path("/dev/shm")
    if shm.is_dir():
        d = Path(tempfile.mkdtemp(prefix="defm-fuzz-", dir=shm))
        yield d
        shutil.rmtree(d, ignore_errors=True)
    else:
        yield tmp_path_factory.mktemp("fuzz_scratch")


@settings(FUZZ, max_examples=700)
@given(data=st.data())
def test_fuzz_synthetic_set(synthetic, scratch, data):
    check(synthetic, data.draw(mutations(synthetic)), scratch)


@settings(FUZZ, max_examples=300)
@given(data=st.data())
def test_fuzz_real_set(real, scratch, data):
    check(real, data.draw(mutations(real)), scratch)
