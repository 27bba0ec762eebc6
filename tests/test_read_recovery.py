"""No silent truncation, no unchecked index: a broken tar is counted and the rest of the shard recovered from
the index; ``shard`` refuses damaged inputs; ``verify`` checks every index row against the tar; an index row
pointing elsewhere never makes the stream deliver a sample in another's place."""
from __future__ import annotations

import os
import tarfile
from collections import Counter
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from _setmaker import key_index, make_set
from defm_data.cli import app
from defm_data.convert.engine import ConvertSpec, convert
from defm_data.sets.reader import ReadErrors, iter_samples, iter_shard
from defm_data.sets.setops import SetOpError, build_set
from defm_data.sets.stats import compute_stats
from defm_data.sets.verify import verify_set
from defm_data.stream import MixtureStream

N = 20


@pytest.fixture
def one_shard(tmp_path) -> Path:
    return make_set(tmp_path / "s", "s", [N])


def _rows(d: Path) -> list[dict]:
    return pq.read_table(d / "index.parquet").to_pylist()


def _shard(d: Path) -> Path:
    return next(d.glob("*.tar"))


def _edit(path: Path, pos: int, fn) -> None:
    data = bytearray(path.read_bytes())
    fn(data, pos)
    path.write_bytes(bytes(data))


def _flip(data: bytearray, pos: int) -> None:
    data[pos] ^= 0x04


def _member_header(d: Path, key: str, ext: str) -> int:
    """Byte offset of the tar header of member ``<key>.<ext>``."""
    with tarfile.open(_shard(d)) as tf:
        return tf.getmember(f"{key}.{ext}").offset


def _read(d: Path) -> tuple[list[int], ReadErrors]:
    errors = ReadErrors()
    return [key_index(s["key"]) for s in iter_samples(d, errors=errors)], errors


@pytest.mark.parametrize("ext", ["json", "depth.zst"])
def test_a_flipped_header_bit_loses_one_sample_not_the_shard(one_shard, tmp_path, ext):
    # a sample's first header (json) or a header in the middle of a sample (depth.zst)
    _edit(_shard(one_shard), _member_header(one_shard, "s_000007", ext) + 100, _flip)
    got, errors = _read(one_shard)
    assert got == [i for i in range(N) if i != 7]
    assert errors.counts == {"corrupt_tar": 1} and "resuming at byte" in errors.examples["corrupt_tar"][0]
    stats = compute_stats(one_shard, tmp_path / "st.json", plot=False, progress=False, resume=False)
    assert stats["num_samples"] == N - 1 and stats["errors"] == {"corrupt_tar": 1}
    rep = verify_set(one_shard)
    assert not rep.ok and any("sha256" in p for p in rep.problems) and any("corrupt_tar" in p for p in rep.problems)


def test_a_zeroed_header_is_not_an_end_of_archive(one_shard):
    pos = _member_header(one_shard, "s_000005", "json")
    _edit(_shard(one_shard), pos, lambda data, p: data.__setitem__(slice(p, p + 512), bytes(512)))
    got, errors = _read(one_shard)
    assert got == [i for i in range(N) if i != 5] and errors.counts == {"corrupt_tar": 1}
    assert "after the end-of-archive marker" in errors.examples["corrupt_tar"][0]


def test_a_truncated_shard_is_counted_with_what_it_lost(one_shard):
    rows = {key_index(r["key"]): r for r in _rows(one_shard)}
    shard = _shard(one_shard)
    shard.write_bytes(shard.read_bytes()[:rows[12]["offset"] + 700])
    got, errors = _read(one_shard)
    assert got == list(range(12)) and errors.counts == {"truncated_shard": 1}
    assert "8 indexed samples lie past the end" in errors.examples["truncated_shard"][0]


def test_a_missing_end_marker_is_a_truncation(one_shard):
    shard = _shard(one_shard)
    end = max(r["offset"] + r["size"] for r in _rows(one_shard))
    shard.write_bytes(shard.read_bytes()[:end])  # every sample intact, the end-of-archive blocks gone
    got, errors = _read(one_shard)
    assert got == list(range(N)) and errors.counts == {"truncated_shard": 1}
    assert "without an end-of-archive marker" in errors.examples["truncated_shard"][0]


def test_shard_refuses_damaged_inputs_unless_told(one_shard, tmp_path):
    _edit(_shard(one_shard), _member_header(one_shard, "s_000003", "json") + 60, _flip)
    with pytest.raises(SetOpError, match=r"sha256 differs.*--skip-corrupt"):
        build_set([one_shard], tmp_path / "out")
    assert not (tmp_path / "out").exists()
    r = CliRunner().invoke(app, ["shard", str(one_shard), "--out", str(tmp_path / "out")])
    assert r.exit_code == 2 and r.output.startswith("error: ") and _shard(one_shard).name in r.output
    r = CliRunner().invoke(app, ["shard", str(one_shard), "--out", str(tmp_path / "out"), "--skip-corrupt"])
    assert r.exit_code == 0, r.output
    assert f"out: {N - 1} samples" in r.output and "skipped 1 corrupt input samples" in r.output
    assert verify_set(tmp_path / "out").ok
    assert sorted(key_index(s["key"]) for s in iter_samples(tmp_path / "out")) == [i for i in range(N) if i != 3]


def _write_rows(d: Path, rows: list[dict]) -> None:
    schema = pq.read_schema(d / "index.parquet")
    pq.write_table(pa.Table.from_pylist(rows, schema=schema), d / "index.parquet")


@pytest.mark.parametrize("edit", ["offset_of_next", "size_short", "size_long", "key", "shard", "swap"])
def test_index_rows_pointing_elsewhere_fail_verify_and_never_stream_unnoticed(one_shard, edit):
    rows = sorted(_rows(one_shard), key=lambda r: r["offset"])
    r3, r4 = rows[3], rows[4]
    if edit == "offset_of_next":
        r3["offset"] = r4["offset"]
    elif edit == "size_short":
        r3["size"] -= 512
    elif edit == "size_long":
        r3["size"] += 512
    elif edit == "key":
        r3["key"] = "s_999999"
    elif edit == "shard":
        r3["shard"] = "elsewhere.tar"
    else:
        r3["offset"], r4["offset"] = r4["offset"], r3["offset"]
        r3["size"], r4["size"] = r4["size"], r3["size"]
    _write_rows(one_shard, rows)
    rep = verify_set(one_shard)
    assert not rep.ok and any("index" in p for p in rep.problems), rep.problems
    st = MixtureStream(one_shard, index_cache=False, shuffle=False)
    got = [s["key"] for s in st]
    assert len(got) == N  # per-rank counts never change
    e = st.errors
    assert e["index_mismatch"] + e["corrupt_tar"] >= 1
    # every repeat is a counted substitute: no sample silently streamed in another's place
    assert sum(n - 1 for n in Counter(got).values()) == e["substituted"] >= 1


def test_the_index_cache_follows_an_edited_index(one_shard, tmp_path):
    cache = tmp_path / "cache"
    first = MixtureStream(one_shard, index_cache=cache, shuffle=False)
    before = [s["key"] for s in first]
    rows = sorted(_rows(one_shard), key=lambda r: r["offset"])
    rows[3]["offset"] = rows[4]["offset"]
    _write_rows(one_shard, rows)
    st = MixtureStream(one_shard, index_cache=cache, shuffle=False)
    after = [s["key"] for s in st]
    assert before != after and st.errors["index_mismatch"] >= 1
    assert st.fingerprint == first.fingerprint  # the shards did not change: resume states still fit


def test_a_conversion_part_recovers_from_its_unit_index(tmp_path):
    part = tmp_path / "part"
    convert(ConvertSpec(source="synthetic", root=None, out=str(part), samples_per_shard=6,
                        options={"count": 12, "seed": 1, "width": 48, "height": 36}), part="0/2", progress=False)
    assert not (part / "manifest.json").exists() and list((part / "units").glob("unit-*.parquet"))
    shard = sorted(part.glob("*.tar"))[0]
    with tarfile.open(shard) as tf:
        names = [ti for ti in tf.getmembers() if ti.name.endswith(".json")]
    _edit(shard, names[2].offset + 100, _flip)
    errors = ReadErrors()
    got = [s["key"] for s in iter_shard(shard, errors=errors)]
    assert len(got) == len(names) - 1 and errors.counts == {"corrupt_tar": 1}
    assert "resuming at byte" in errors.examples["corrupt_tar"][0]


def test_index_key_digests_match_the_readers_digest():
    import random
    import string

    from defm_data.stream.index import MAX_KEY_BYTES, key_digests, key_digest

    rng = random.Random(0)
    keys = ["", "a", "synthetic_00000005_outdoor_f36f694c", "é☃x", "k" * MAX_KEY_BYTES, "k" * (MAX_KEY_BYTES + 1)]
    keys += ["".join(rng.choice(string.ascii_letters + "_-") for _ in range(rng.randint(1, 140))) for _ in range(2000)]
    for arr in (pa.chunked_array([pa.array(keys[:700]), pa.array(keys[700:] + [None])]),
                pa.chunked_array([pa.array(keys).slice(3, 50)])):
        digests, usable = key_digests(arr)
        for d, ok, k in zip(digests.tolist(), usable.tolist(), arr.to_pylist()):
            if k is None or len(k.encode()) > MAX_KEY_BYTES:
                assert (d, ok) == (0, False)
            else:
                assert (d, ok) == (key_digest(k), True)
    assert len({key_digest(k) for k in keys}) == len(set(keys))


@pytest.mark.timeout(120)
def test_a_shard_that_is_a_fifo_is_refused_not_waited_on(tmp_path):
    d = make_set(tmp_path / "f", "f", [6, 6])
    fifo = sorted(d.glob("*.tar"))[1]
    fifo.unlink()
    os.mkfifo(fifo)
    got, errors = _read(d)
    assert got == list(range(6)) and errors.counts == {"unreadable_shard": 1}
    rep = verify_set(d)
    assert not rep.ok and any("not a regular file" in p for p in rep.problems)
    st = MixtureStream(d, index_cache=False, shuffle=False)
    assert len(list(st)) == 12 and st.errors["unreadable_shard"] >= 6
    with pytest.raises(SetOpError, match="not a regular file"):
        build_set([d], tmp_path / "out")


def test_without_an_index_a_broken_tar_still_keeps_what_decodes(one_shard):
    shard = _shard(one_shard)
    end = max(r["offset"] + r["size"] for r in _rows(one_shard))
    (one_shard / "index.parquet").unlink()
    shard.write_bytes(shard.read_bytes()[:end])  # no end-of-archive marker, and no index to consult
    got, errors = _read(one_shard)
    assert got == list(range(N)) and errors.counts == {"truncated_shard": 1}
    assert "no index to recover the rest from" in errors.examples["truncated_shard"][0]


def test_a_library_read_without_errors_says_what_it_skipped_once_per_shard(tmp_path, caplog):
    """``iter_samples`` / ``iter_shard`` without ``errors=``: the set of 8 with one flipped header bit yields 7,
    and says so once for the damaged shard, with the reason and count; nothing for the healthy shard."""
    d = make_set(tmp_path / "e", "e", [4, 4])
    shards = sorted(d.glob("*.tar"))
    with tarfile.open(shards[1]) as tf:
        pos = tf.getmember("e_000005.json").offset
    _edit(shards[1], pos + 100, _flip)
    with caplog.at_level("WARNING", logger="defm_data.sets.reader"):
        got = [key_index(s["key"]) for s in iter_samples(d)]
    assert got == [0, 1, 2, 3, 4, 6, 7]
    (rec,) = [r for r in caplog.records if r.name == "defm_data.sets.reader"]
    msg = rec.getMessage()
    assert shards[1].name in msg and "skipped 1 sample (corrupt_tar: 1)" in msg and "errors='raise'" in msg
    caplog.clear()
    with caplog.at_level("WARNING", logger="defm_data.sets.reader"):
        it = iter_shard(shards[1])
        assert [key_index(next(it)["key"]) for _ in range(2)] == [4, 6]
        it.close()  # a caller that stops early still hears what was skipped before it stopped
    assert len([r for r in caplog.records if "skipped 1 sample" in r.getMessage()]) == 1
    caplog.clear()
    errors = ReadErrors()  # a caller that counts is not warned: it reports the counts itself
    with caplog.at_level("WARNING", logger="defm_data.sets.reader"):
        assert len(list(iter_samples(d, errors=errors))) == 7
    assert errors.counts == {"corrupt_tar": 1} and not caplog.records
    from defm_data.sets.reader import SampleReadError

    it = iter_samples(d, errors="raise")
    assert [key_index(next(it)["key"]) for _ in range(5)] == [0, 1, 2, 3, 4]
    with pytest.raises(SampleReadError, match=rf"corrupt_tar: .*{shards[1].name}"):
        next(it)
    with pytest.raises(TypeError, match="errors= must be"):
        list(iter_samples(d, errors="skip"))
