"""A manifest is checked before anything trusts it: field types, digests, and paths that stay inside the set."""
from __future__ import annotations

import json

import pytest

from _setmaker import make_set
from defm_data.format.manifest import MANIFEST_NAME, ManifestError, load_manifest
from defm_data.sets.verify import verify_set
from defm_data.stream import MixtureStream


@pytest.mark.parametrize("edit, text", [
    (lambda m: m.update(num_samples="4"), "num_samples"),
    (lambda m: m.update(shards={"path": "x.tar"}), "not a list"),
    (lambda m: m["shards"].append("x.tar"), r"shards\[1\] is not an object"),
    (lambda m: m["shards"][0].update(num_samples=-1), "num_samples"),
    (lambda m: m["shards"][0].update(bytes=None), "bytes"),
    (lambda m: m["shards"][0].update(sha256="ab" * 31 + "zz"), "sha256"),
    (lambda m: m["shards"][0].update(path="/etc/passwd"), "unsafe shard path"),
    (lambda m: m["shards"][0].update(path="../other/x.tar"), "unsafe shard path"),
    (lambda m: m["shards"][0].update(path=7), r"shards\[0\] has no usable 'path' \(7\)"),
    (lambda m: m.update(index="../../index.parquet"), "unsafe index path"),
    (lambda m: m.update(format_version="1"), "format_version"),
    (lambda m: m.update(source=["a"]), "source"),
])
def test_malformed_manifests_are_refused_with_the_field_named(tmp_path, edit, text):
    d = make_set(tmp_path / "s", "s", [4])
    m = json.loads((d / MANIFEST_NAME).read_text())
    edit(m)
    (d / MANIFEST_NAME).write_text(json.dumps(m))
    with pytest.raises(ManifestError, match=text):
        load_manifest(d)
    assert not verify_set(d).ok
    with pytest.raises(ManifestError, match=text):
        MixtureStream(d, index_cache=False)


def test_a_manifest_that_is_not_json_or_not_an_object(tmp_path):
    d = make_set(tmp_path / "s", "s", [2])
    for raw in (b"[1, 2]", b"\xff", b"[" * 100_000):
        (d / MANIFEST_NAME).write_bytes(raw)
        with pytest.raises(ManifestError, match=MANIFEST_NAME):
            load_manifest(d)


@pytest.mark.timeout(120)
def test_a_fifo_in_place_of_the_manifest_or_index_is_refused_not_waited_on(tmp_path):
    import os

    from defm_data.stream.index import StreamIndexError

    d = make_set(tmp_path / "s", "s", [3])
    (d / "index.parquet").unlink()
    os.mkfifo(d / "index.parquet")
    rep = verify_set(d)
    assert not rep.ok and any("not a regular file" in p for p in rep.problems)
    with pytest.raises(StreamIndexError, match="not a regular file"):
        MixtureStream(d, index_cache=False)
    (d / MANIFEST_NAME).unlink()
    os.mkfifo(d / MANIFEST_NAME)
    with pytest.raises(ManifestError, match="not a regular file"):
        load_manifest(d)


def test_an_index_claiming_more_rows_than_the_set_is_refused_before_reading(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from defm_data.stream.index import StreamIndexError

    d = make_set(tmp_path / "s", "s", [3])
    t = pq.read_table(d / "index.parquet")
    pq.write_table(pa.concat_tables([t] * 4), d / "index.parquet")
    with pytest.raises(StreamIndexError, match="12 rows, more than the 3 samples"):
        MixtureStream(d, index_cache=False)
    assert any("12 rows, more than the 3 samples" in p for p in verify_set(d).problems)
