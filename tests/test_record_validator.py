"""The record validator: every rule refuses what it should, and every reader turns a refusal into a count."""
from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest

from _hostile import sample_members, with_record, write_set
from defm_data.format.record import SampleError, decode_members
from defm_data.format.validate import check_record
from defm_data.sets.preview import preview_grid
from defm_data.sets.reader import ReadErrors, iter_samples
from defm_data.sets.setops import build_set
from defm_data.sets.stats import compute_stats
from defm_data.sets.verify import verify_set
from defm_data.stream import MixtureStream

NAN, INF = math.nan, math.inf
DELETE = object()  # as a value: the field is removed

# (field path, bad value, text the refusal must contain)
BAD = [
    (("storage",), DELETE, "storage"), (("width",), DELETE, "width"), (("key",), DELETE, "key"),
    (("storage", "divisor"), DELETE, "divisor"), (("record_version",), DELETE, "record_version"),
    ((), [], "record"), ((), None, "record"),
    (("record_version",), 2, "record_version"), (("record_version",), "1", "record_version"),
    (("record_version",), True, "record_version"),
    (("key",), "other_key", "key"), (("source",), 3, "source"), (("split",), None, "split"),
    (("origin",), "x.png", "origin"), (("sensor",), ["k"], "sensor"),
    (("width",), 0, "width"), (("width",), 8.0, "width"), (("height",), -6, "height"), (("height",), None, "height"),
    (("width",), 9, "disagrees"), (("depth_type",), "ray distance", "depth_type"),
    (("intrinsics",), [525.0], "intrinsics"), (("intrinsics", "fx"), NAN, "intrinsics.fx"),
    (("intrinsics", "fy"), -1.0, "intrinsics.fy"), (("intrinsics", "cx"), "a", "intrinsics.cx"),
    (("storage",), None, "storage"), (("storage",), [1, 2], "storage"), (("storage",), "zstd", "storage"),
    (("storage", "member"), "../x.zst", "storage.member"), (("storage", "member"), "json", "storage.member"),
    (("storage", "codec"), "gzip", "codec"), (("storage", "codec"), None, "codec"),
    (("storage", "dtype"), ">u2", "dtype"), (("storage", "dtype"), "|O", "dtype"), (("storage", "dtype"), "<U4", "dtype"),
    (("storage", "dtype"), "<i2", "dtype"), (("storage", "dtype"), ["<u2"], "dtype"),
    (("storage", "shape"), [6], "shape"), (("storage", "shape"), [6, 8, 1], "shape"),
    (("storage", "shape"), [6, "8"], "shape"), (("storage", "shape"), [6, True], "shape"),
    (("storage", "shape"), [-6, 8], "shape"), (("storage", "shape"), [8, 6], "disagrees"),
    (("storage", "shape"), None, "shape"), (("storage", "shape"), [10**6, 10**6], "limit"),
    (("storage", "filter"), "lz4", "filter"), (("storage", "filter"), 0, "filter"),
    (("storage", "divisor"), NAN, "divisor"), (("storage", "divisor"), 1e-40, "divisor"),
    (("storage", "divisor"), 0, "divisor"), (("storage", "divisor"), -1000.0, "divisor"),
    (("storage", "divisor"), INF, "divisor"), (("storage", "divisor"), "1000", "divisor"),
    (("storage", "divisor"), None, "divisor"), (("storage", "divisor"), True, "divisor"),
    (("storage", "invalid"), 65535, "invalid"), (("storage", "unit"), "mm", "unit"),
    (("valid_fraction",), 1.5, "valid_fraction"), (("valid_fraction",), NAN, "valid_fraction"),
    (("valid_fraction",), None, "valid_fraction"), (("depth_min",), -0.5, "depth_min"),
    (("depth_max",), INF, "depth_max"), (("depth_median",), "1.0", "depth_median"),
    (("depth_min",), 100.0, "increasing"),
    (("labels",), [3], "labels"), (("labels", "class"), "cone", "labels.class"), (("extra",), 5, "extra"),
    (("seg",), None, "seg"), (("seg",), [], "seg"), (("seg", "dtype"), "<f4", "seg"),
    (("seg", "shape"), [6, 9], "seg.shape"), (("seg", "member"), "depth.zst", "seg.member"),
    (("seg", "classes"), "a,b", "seg.classes"), (("seg", "ignore"), 1.5, "seg.ignore"),
]


def _mutated(rec: dict, path: tuple, value):
    if not path:
        return value
    out = copy.deepcopy(rec)
    node = out
    for p in path[:-1]:
        node = node[p]
    if value is DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return out


@pytest.fixture(scope="module")
def honest():
    members, rec = sample_members("v_000003", 3, seg=True)
    rec = dict(rec, intrinsics={"fx": 5.0, "fy": 5.0, "cx": 3.5, "cy": 2.5})
    return with_record(members, rec), rec


def test_honest_records_pass(honest):
    members, rec = honest
    out = decode_members("v_000003", members)
    assert out["depth"].shape == (6, 8) and out["seg"].shape == (6, 8) and check_record(rec, "v_000003") is rec


@pytest.mark.parametrize("path, value, text", BAD, ids=[f"{'.'.join(p) or 'record'}={'deleted' if v is DELETE else repr(v)}" for p, v, _ in BAD])
def test_each_rule_refuses_with_the_field_named(honest, path, value, text):
    members, rec = honest
    with pytest.raises(SampleError, match=text.replace(".", r"\.")):
        decode_members("v_000003", with_record(members, _mutated(rec, path, value)))


def test_a_shape_that_disagrees_with_the_bytes_is_refused(honest):
    members, rec = honest
    wider = dict(rec, width=16, storage=dict(rec["storage"], shape=[6, 16]), seg=dict(rec["seg"], shape=[6, 16]))
    with pytest.raises(SampleError, match="declares 96 bytes"):
        decode_members("v_000003", with_record(members, wider))


def test_malformed_json_of_every_kind_is_a_sample_error(honest):
    members, _ = honest
    for raw in (b"", b"\xff\xfe", b"[" * 100_000 + b"]" * 100_000, b'{"record_version": ' + b"9" * 10_000 + b"}",
                b"NaN", b'{"a": 1} trailing'):
        with pytest.raises(SampleError, match="json"):
            decode_members("v_000003", {**members, "json": raw})
    with pytest.raises(SampleError, match="unsafe sample key"):
        decode_members("../etc", members)


@pytest.fixture
def bad_set(tmp_path, honest) -> Path:
    """10 samples; 3, 5 and 7 carry records a careless writer emitted (the manifest's sha256s match)."""
    _, rec = honest
    broken = {3: (("storage",), None), 5: (("storage", "divisor"), NAN), 7: (("seg",), None)}
    entries = []
    for i in range(10):
        key = f"v_{i:06d}"
        members, r = sample_members(key, i, seg=True)
        if i in broken:
            members = with_record(members, _mutated(r, *broken[i]))
        entries.append((key, members))
    return write_set(tmp_path / "bad", "v", entries, per_shard=4)


def test_every_reader_counts_what_the_validator_refuses(bad_set, tmp_path):
    errors = ReadErrors()
    keys = [s["key"] for s in iter_samples(bad_set, errors=errors)]
    assert keys == [f"v_{i:06d}" for i in (0, 1, 2, 4, 6, 8, 9)] and errors.counts == {"corrupt_sample": 3}
    rep = verify_set(bad_set)
    assert not rep.ok and sum("corrupt_sample" in p for p in rep.problems) == 2  # two shards hold them
    st = MixtureStream(bad_set, index_cache=False, shuffle=False)
    out = list(st)
    assert len(out) == 10 and st.errors["corrupt_sample"] >= 3 and st.errors["substituted"] == 3
    assert all(np.isfinite(s["depth"]).all() for s in out)
    stats = compute_stats(bad_set, tmp_path / "stats.json", plot=False, progress=False)
    assert stats["num_samples"] == 7 and stats["errors"] == {"corrupt_sample": 3}
    assert preview_grid(iter_samples(bad_set), tmp_path / "p.png", n=16).exists()
    made = build_set([bad_set], tmp_path / "copy")["out"]
    assert made["num_samples"] == 7 and made["skipped"]["corrupt_input"]["count"] == 3
    assert verify_set(tmp_path / "copy").ok


def test_verify_checks_the_summary_against_the_depth(tmp_path):
    members, rec = sample_members("v_000000", 0)
    lying = with_record(members, dict(rec, depth_max=rec["depth_max"] * 2))
    d = write_set(tmp_path / "lie", "v", [("v_000000", lying)])
    rep = verify_set(d)
    assert not rep.ok and any("depth_max decodes to" in p for p in rep.problems)
    assert json.loads(lying["json"])["depth_max"] == 2.0
