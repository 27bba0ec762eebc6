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
    (lambda m: m["shards"][0].update(path=7), "unsafe shard path"),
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
