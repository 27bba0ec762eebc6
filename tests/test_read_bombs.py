"""Decompression bombs and huge claims are refused within bounded memory by every reader.

The readers run in a subprocess: first over a clean set (so every code path is loaded), then, under an
address-space limit of the clean run's peak + 384 MiB, over a set whose members are bombs. A reader that sized
its output from the frame header or the record's shape would hit MemoryError there (and the test fails).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zstandard

from _hostile import rle_frame, sample_members, with_record, write_set
from _memlimit import run_child
from defm_data.format import codec
from defm_data.format.limits import DEFAULT_MAX_DECODED_BYTES

GiB = 1 << 30

_CHILD = r"""
from defm_data.sets.reader import ReadErrors, iter_samples
from defm_data.sets.stats import compute_stats
from defm_data.sets.verify import verify_set
from defm_data.stream import MixtureStream

def run(d):
    errors = ReadErrors()
    n = sum(1 for _ in iter_samples(d, errors=errors))
    rep = verify_set(d)
    stream = MixtureStream({"sources": [{"name": "s", "path": d, "weight": 1}]}, index_cache=False, shuffle=False)
    streamed = len(list(stream))
    stats = compute_stats(d, d + "-stats.json", plot=False, progress=False, resume=False)
    return {"read": n, "errors": dict(errors.counts), "verify_ok": rep.ok, "verify": rep.problems,
            "streamed": streamed, "stream_errors": stream.errors,
            "stats_samples": stats["num_samples"], "stats_errors": stats["errors"]}

clean = run(sys.argv[1])
base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
limit_address_space(384 * 2**20)
bombs = run(sys.argv[2])
bombs["rss_growth"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - base_rss
print(json.dumps({"clean": clean, "bombs": bombs}))
"""


def _bomb_set(root: Path) -> tuple[Path, int]:
    """4 honest samples and 4 bombs; returns the set and the number of bombs."""
    entries = []
    for i in range(4):
        key = f"b_{i:06d}"
        entries.append((key, sample_members(key, i)[0]))
    members, rec = sample_members("b_000010", 10)
    # 1. a 64 KiB frame that declares (and holds) 2 GiB, behind an honest 6x8 record
    entries.append(("b_000010", {**members, "depth.zst": rle_frame(2 * GiB)}))
    # 2. the same without a content size in its header: stream-decoded, stopped at byte 6*8*2 + 1
    members, rec = sample_members("b_000011", 11)
    entries.append(("b_000011", {**members, "depth.zst": rle_frame(2 * GiB, declare=False)}))
    # 3. a record claiming 100000x100000 with a frame without content size: refused before any allocation
    members, rec = sample_members("b_000012", 12)
    huge = dict(rec, width=100_000, height=100_000, storage=dict(rec["storage"], shape=[100_000, 100_000]))
    entries.append(("b_000012", {**with_record(members, huge), "depth.zst": rle_frame(2 * GiB, declare=False)}))
    # 4. a claim just inside the limit (8192x8192 uint16 = 128 MiB) whose frame expands to 2 GiB: costs <= 128 MiB
    members, rec = sample_members("b_000013", 13)
    big = dict(rec, width=8192, height=8192, storage=dict(rec["storage"], shape=[8192, 8192]))
    entries.append(("b_000013", {**with_record(members, big), "depth.zst": rle_frame(2 * GiB, declare=False)}))
    return write_set(root / "bombs", "b", entries, per_shard=5), 4


def test_rle_frames_decode_to_what_they_claim():
    assert zstandard.ZstdDecompressor().decompress(rle_frame(300_000, byte=7)) == b"\x07" * 300_000
    assert zstandard.ZstdDecompressor().decompressobj().decompress(rle_frame(300_000, declare=False)) == bytes(300_000)
    assert len(rle_frame(2 * GiB)) < 65 * 1024


def test_bombs_are_refused_and_counted_in_bounded_memory(tmp_path):
    clean = write_set(tmp_path / "clean", "b", [(f"b_{i:06d}", sample_members(f"b_{i:06d}", i)[0]) for i in range(8)],
                      per_shard=5)
    bombs, n_bombs = _bomb_set(tmp_path)
    res = run_child(_CHILD, clean, bombs)
    c, b = res["clean"], res["bombs"]
    assert c["read"] == 8 and c["verify_ok"] and c["streamed"] == 8 and c["stats_samples"] == 8
    assert b["read"] == 4 and b["errors"] == {"corrupt_sample": n_bombs}
    assert not b["verify_ok"] and sum("do not decode" in p for p in b["verify"]) == 2  # both shards
    assert b["streamed"] == 8 and b["stream_errors"]["corrupt_sample"] >= n_bombs
    assert b["stream_errors"]["substituted"] == n_bombs
    assert b["stats_samples"] == 4 and b["stats_errors"] == {"corrupt_sample": n_bombs}
    assert b["rss_growth"] < 300 * 2**20, b["rss_growth"]


@pytest.mark.parametrize("case, message", [
    ("declared", "declares 2147483648 bytes"),
    ("undeclared", "decodes to more than"),
    ("huge_shape", "exceeds the"),
    ("short", "decoded 96 bytes"),
])
def test_codec_refusals_name_the_reason(case, message):
    storage = {"codec": "zstd", "dtype": "<u2", "shape": [6, 8], "filter": "none", "divisor": 1000.0}
    payload = {"declared": rle_frame(2 * GiB), "undeclared": rle_frame(2 * GiB, declare=False),
               "huge_shape": rle_frame(10), "short": rle_frame(96, declare=False)}[case]
    if case == "huge_shape":
        storage["shape"] = [100_000, 100_000]
    if case == "short":
        storage["shape"] = [8, 8]
    with pytest.raises(codec.CodecError, match=message):
        codec.depth_from_storage(payload, storage)


def test_frame_without_content_size_decodes_exactly():
    arr = (np.arange(480 * 640, dtype=np.uint32) % 6000).astype(np.uint16).reshape(480, 640)
    payload = zstandard.ZstdCompressor(level=3, write_content_size=False, write_checksum=True).compress(arr.tobytes())
    assert zstandard.get_frame_parameters(payload).content_size == zstandard.CONTENTSIZE_UNKNOWN
    storage = {"codec": "zstd", "dtype": "<u2", "shape": [480, 640], "filter": "none"}
    assert np.array_equal(codec.decode_array(payload, storage), arr)
    bad = bytearray(payload)
    bad[-2] ^= 0x10  # the content checksum: caught at the end of the streamed frame
    with pytest.raises(codec.CodecError, match="checksum"):
        codec.decode_array(bytes(bad), storage)


def test_limit_is_documented_and_adjustable(monkeypatch):
    storage = {"codec": "zstd", "dtype": "<f4", "shape": [8192, 8192], "filter": "none"}
    assert codec.array_layout(storage)[3] == DEFAULT_MAX_DECODED_BYTES  # 8192² float32 is exactly the default
    monkeypatch.setenv("DEFM_MAX_DECODED_BYTES", str(1 << 20))
    with pytest.raises(codec.CodecError, match="DEFM_MAX_DECODED_BYTES"):
        codec.array_layout(storage)


def test_tar_member_sizes_are_checked_before_reading(tmp_path):
    import io
    import tarfile

    from defm_data.format.limits import MAX_JSON_BYTES
    from defm_data.sets.reader import ReadErrors, iter_samples

    members, _ = sample_members("b_000000", 0)
    d = write_set(tmp_path / "s", "b", [("b_000000", members), ("b_000001", sample_members("b_000001", 1)[0])])
    shard = next(d.glob("*.tar"))
    # a header that claims an 8 GiB member (checksum correct), appended where the second sample begins
    ti = tarfile.TarInfo("b_000001.json")
    ti.size = 8 * GiB
    hdr = ti.tobuf(tarfile.GNU_FORMAT)
    raw = shard.read_bytes()
    first_end = raw.index(b"b_000001.json") // 512 * 512
    shard.write_bytes(raw[:first_end] + hdr + raw[first_end + 512:])
    errors = ReadErrors()
    assert [s["key"] for s in iter_samples(d, errors=errors)] == ["b_000000"]
    assert errors.counts == {"truncated_shard": 1} and "runs past" in errors.examples["truncated_shard"][0]
    # a json member over the record limit is not read into memory: the sample is corrupt, the tar is fine
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.GNU_FORMAT) as tf:
        for ext, data in (("json", b" " * (MAX_JSON_BYTES + 1)), ("depth.zst", members["depth.zst"])):
            t = tarfile.TarInfo(f"b_000000.{ext}")
            t.size = len(data)
            tf.addfile(t, io.BytesIO(data))
    shard.write_bytes(buf.getvalue())
    errors = ReadErrors()
    assert list(iter_samples(d, errors=errors)) == [] and errors.counts == {"corrupt_sample": 1}
    assert "over the 16777216-byte limit" in errors.examples["corrupt_sample"][0]
