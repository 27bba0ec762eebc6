"""The format pieces the scaled-out passes stand on: headers from a template, one read that hashes, the index's
sha256 in the manifest, the plan's inputs in one buffer, the finishing ``--part`` writing the set once."""
from __future__ import annotations

import hashlib
import io
import json
import tarfile
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings, strategies as st

from defm_data.convert.engine import ConvertSpec, convert
from defm_data.convert.plan import ItemList
from defm_data.format.manifest import ManifestError, load_manifest
from defm_data.format.shards import HashingReader, _gnu_header, member_header
from defm_data.format.tarscan import parse_sample, _unsigned_checksum
from defm_data.sets.reader import KNOWN_MEMBERS
from defm_data.sets.verify import verify_set


@settings(max_examples=300, deadline=None)
@given(st.text(min_size=0, max_size=140), st.one_of(st.integers(0, 8 ** 11 + 5), st.integers(0, 1 << 40)))
def test_a_header_from_the_template_is_tarfiles_own(name, size):
    assert member_header(name, size) == _gnu_header(name, size)


@settings(max_examples=200, deadline=None)
@given(st.binary(min_size=512, max_size=512))
def test_the_header_checksum_summed_in_c_is_tarfiles(hdr):
    assert _unsigned_checksum(hdr) == sum(hdr[:148]) + 256 + sum(hdr[156:])


@settings(max_examples=100, deadline=None)
@given(st.binary(min_size=0, max_size=5000), st.lists(st.tuples(st.integers(0, 6000), st.integers(0, 700)),
                                                      max_size=12), st.booleans())
def test_one_read_that_seeks_hashes_the_whole_file_once(data, reads, copy):
    """Forward jumps are hashed as passed, backward seeks re-read without hashing again, the rest at the end."""
    out = io.BytesIO()
    r = HashingReader(io.BytesIO(data), len(data), bufsize=64, copy_to=out if copy else None)
    for pos, n in reads:
        r.seek(pos)
        assert r.read(n) == data[pos:pos + n]
    assert r.hexdigest() == hashlib.sha256(data).hexdigest()
    if copy:
        assert out.getvalue() == data


def test_a_plain_sample_and_one_with_a_long_name_parse_alike():
    """The stream's fast path for plain members and the general walk give the same members; a long name (a GNU
    header before the member) takes the general walk."""
    from defm_data.format.shards import member_bytes

    members = {"json": b'{"a": 1}', "depth.zst": b"\x28\xb5\x2f\xfd" + b"z" * 700}
    for key in ("k_0001", "k" * 120):
        blob = member_bytes(key, members)
        got_key, got = parse_sample(blob, frozenset(KNOWN_MEMBERS), "x")
        assert got_key == key and {k: bytes(v) for k, v in got.items()} == members
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.PAX_FORMAT) as tf:  # pax headers: the general walk
        for ext, data in members.items():
            ti = tarfile.TarInfo(f"k_0001.{ext}")
            ti.size = len(data)
            ti.pax_headers = {"comment": "x"}
            tf.addfile(ti, io.BytesIO(data))
    key, got = parse_sample(buf.getvalue().rstrip(b"\0") + bytes(-len(buf.getvalue().rstrip(b"\0")) % 512),
                            frozenset(KNOWN_MEMBERS), "x")
    assert key == "k_0001" and {k: bytes(v) for k, v in got.items()} == members


def _synth(out: Path, **kw) -> ConvertSpec:
    return ConvertSpec(source="synthetic", root=None, out=str(out), samples_per_shard=4, zstd_level=1,
                       options={"count": 12, "seed": 2, "width": 24, "height": 16}, **kw)


def test_the_manifest_records_the_index_sha256_and_verify_checks_it(tmp_path):
    d = tmp_path / "s"
    convert(_synth(d), progress=False)
    m = load_manifest(d)
    assert m["index_sha256"] == hashlib.sha256((d / "index.parquet").read_bytes()).hexdigest()
    assert verify_set(d).ok
    # the same rows, written again with other Parquet settings: only the file's sha256 tells
    pq.write_table(pq.read_table(d / "index.parquet"), d / "index.parquet", compression="zstd")
    problems = verify_set(d).problems
    assert len(problems) == 1 and "index.parquet: sha256" in problems[0] and "manifest says" in problems[0]
    # a manifest from before the index's sha256 was recorded still reads and verifies, row by row
    m.pop("index_sha256")
    (d / "manifest.json").write_text(json.dumps(m))
    assert verify_set(d).ok
    m["index_sha256"] = "not hex"
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ManifestError, match="index_sha256"):
        load_manifest(d)


def test_the_finishing_part_writes_the_set_once(tmp_path):
    """Two parts that both find every unit done: the second leaves the first's index and manifest alone."""
    from defm_data.convert import engine
    from defm_data.convert.plan import converter_for, make_plan

    d = tmp_path / "s"
    convert(_synth(d), part="0/2", progress=False)
    first = convert(_synth(d), part="1/2", progress=False)
    assert first.finished
    before = {n: (d / n).read_bytes() for n in ("manifest.json", "index.parquet")}
    spec = _synth(d)
    conv = converter_for(spec)
    assert engine._finalize_if_complete(d, make_plan(spec, conv), spec, conv)
    assert {n: (d / n).read_bytes() for n in before} == before


def test_the_plans_inputs_live_in_one_buffer():
    names = ["a/0.png", "b/é.png", "c/1.png"]
    items = ItemList.of(names)
    assert list(items) == names and items[1] == "b/é.png" and items[-1] == "c/1.png" and items[1:] == names[1:]
    assert items.body == "\n".join(names).encode() and len(ItemList.of([])) == 0
    assert list(ItemList.of([""])) == [""] and len(ItemList.of(["", ""])) == 2
    with pytest.raises(IndexError):
        items[3]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 3000), st.integers(0, 900)), max_size=60), st.integers(1, 7),
       st.integers(1, 9000), st.integers(1, 9))
def test_the_cut_of_the_second_pass_is_the_sinks(tmp_path_factory, sizes, max_count, max_bytes, chunk):
    """shard writes every new shard on its own; where each one ends must be where one ShardSink ends it."""
    import numpy as np

    from defm_data.format.shards import ShardSink, member_bytes, sample_size_estimate
    from defm_data.sets.shard_layout import ShardCutter

    members = [{"json": b"j" * a, "depth.zst": b"d" * b} for a, b in sizes]
    sink = ShardSink(tmp_path_factory.mktemp("cut"), "c", max_count=max_count, max_bytes=max_bytes)
    for i, m in enumerate(members):
        sink.add(f"k{i}", m, {})
    shards, _ = sink.close()
    cutter = ShardCutter(max_count=max_count, max_bytes=max_bytes)
    out = np.asarray([len(member_bytes(f"k{i}", m)) for i, m in enumerate(members)], np.int64)
    est = np.asarray([sample_size_estimate(m) for m in members], np.int64)
    for a in range(0, len(members), chunk):
        cutter.feed(out[a:a + chunk], est[a:a + chunk])
    assert np.diff(cutter.cuts()).tolist() == [s.num_samples for s in shards]
