"""The selection on disk and its consumers: writer, reader, hostile files, MixtureStream, shard, stats (the CLI
end to end, from converted sets through ``embed``: tests/test_curate_end_to_end.py)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from hypothesis import given, settings, strategies as st
from typer.testing import CliRunner

from _curate_data import mixture_embeddings, planted
from _setmaker import make_set
from defm_data.cli import app
from defm_data.curate import run as curate_run
from defm_data.curate.config import CurateConfig, CurateError
from defm_data.curate.output import inputs_of, write_selection
from defm_data.curate.pipeline import curate
from defm_data.format.manifest import read_index
from defm_data.format.selection import Selection, SelectionError
from defm_data.stream import MixtureStream, load_mixture

torch.set_num_threads(1)
EPS = 0.01


@pytest.fixture(scope="module")
def sets(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("cursets")
    make_set(d / "big", "big", [150, 90, 160])
    make_set(d / "small", "small", [120])
    make_set(d / "other", "other", [30])
    return d


def _mixture(sets: Path) -> dict:
    return {"seed": 1, "sources": [{"name": "big", "path": str(sets / "big"), "weight": 2.0},
                                   {"name": "small", "path": str(sets / "small"), "weight": 1.0}]}


def _embeddings(mixture) -> "object":
    """The mixture's rows in the contract's order (source by source, set by set, index.parquet order)."""
    keys, src = [], []
    for i, s in enumerate(mixture.sources):
        for p in s.paths:
            k = read_index(Path(p) / "index.parquet", ["key"]).column("key").to_pylist()
            keys += k
            src += [i] * len(k)
    x = planted(n=len(keys), d=16, concepts=6, groups=30, group_size=(2, 6), seed=3)
    x = np.random.default_rng(0).permutation(x)[:len(keys)]
    vf = np.random.default_rng(1).random(len(keys)).astype(np.float32)
    return mixture_embeddings(x, tuple(s.name for s in mixture.sources), source_id=np.asarray(src), keys=keys,
                              valid_fraction=vf, digest="test-embeddings")


@pytest.fixture(scope="module")
def selection(sets, tmp_path_factory):
    mix = load_mixture(_mixture(sets))
    emb = _embeddings(mix)
    r = curate(emb, CurateConfig(dedup_eps=EPS, target_count=300, seed=2), shares=curate_run.epoch_shares(mix, emb))
    out = tmp_path_factory.mktemp("sel") / "sel"
    meta = write_selection(out, emb, r, inputs=inputs_of(mix))
    return out, emb, r, meta, mix


def _kept_keys(emb, r) -> dict[str, set[str]]:
    keys = emb.keys.to_pylist()
    out: dict[str, set[str]] = {}
    for i in np.flatnonzero(r.keep):
        out.setdefault(emb.sources[emb.source_id[i]], set()).add(keys[i])
    return out


def test_selection_files_follow_the_contract(selection, tmp_path):
    out, emb, r, meta, mix = selection
    t = pq.read_table(out / "selection.parquet")
    assert t.num_rows == emb.n
    assert t.column_names == ["source", "key", "keep", "reason", "duplicate_of", "duplicate_of_source", "similarity",
                              "cluster_l1", "cluster_l2", "cluster_l3"]
    rows = t.to_pylist()
    assert [x["key"] for x in rows] == emb.keys.to_pylist()
    for x in rows:
        assert x["keep"] == (x["reason"] is None)
        if x["reason"] == "semantic_duplicate":
            assert x["duplicate_of"] is not None and x["similarity"] > 1 - EPS - 1e-6
        if x["reason"] is None or x["reason"] == "balance":
            assert x["duplicate_of"] is None and x["cluster_l1"] is not None
    survived_dedup = {x["key"] for x in rows if x["reason"] in (None, "balance")}  # what a duplicate names
    assert all(x["duplicate_of"] in survived_dedup for x in rows if x["reason"] == "semantic_duplicate")
    m = json.loads((out / "selection.json").read_text())
    assert m["format"] == "defm-selection" and m["version"] == 1 and m["levels"] == 3
    assert m["counts"]["kept"] == 300 == sum(x["keep"] for x in rows)
    assert m["counts"]["by_reason"]["semantic_duplicate"] == sum(x["reason"] == "semantic_duplicate" for x in rows)
    assert set(m["counts"]["by_source"]) == {"big", "small"} and "level_1" in m["entropy"]
    assert m["embeddings"] == "test-embeddings"
    # the budget follows the mixture's shares (2:1); a source short of its share gives the rest to the others
    by_src = m["counts"]["by_source"]
    pool_small = by_src["small"]["kept"] + by_src["small"]["dropped"].get("balance", 0)
    assert by_src["small"]["kept"] == min(100, pool_small) and by_src["big"]["kept"] == 300 - by_src["small"]["kept"]
    # same inputs, same bytes
    again = tmp_path / "again"
    write_selection(again, emb, curate(emb, CurateConfig(dedup_eps=EPS, target_count=300, seed=2),
                                       shares=curate_run.epoch_shares(mix, emb)), inputs=inputs_of(mix))
    for name in ("selection.parquet", "selection.json"):
        assert (again / name).read_bytes() == (out / name).read_bytes()


def test_out_folder_rules(selection, tmp_path):
    out, emb, r, meta, mix = selection
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(CurateError, match="not empty and not a selection"):
        write_selection(foreign, emb, r, inputs=inputs_of(mix))
    assert (foreign / "notes.txt").read_text() == "mine"
    sel = tmp_path / "sel"
    write_selection(sel, emb, r, inputs=inputs_of(mix))
    with pytest.raises(CurateError, match="pass --overwrite"):
        write_selection(sel, emb, r, inputs=inputs_of(mix))
    (sel / "mine.txt").write_text("x")
    with pytest.raises(CurateError, match="did not write"):
        write_selection(sel, emb, r, inputs=inputs_of(mix), overwrite=True)
    (sel / "mine.txt").unlink()
    write_selection(sel, emb, r, inputs=inputs_of(mix), overwrite=True)
    assert sorted(p.name for p in sel.iterdir()) == ["selection.json", "selection.parquet"]
    assert not list(tmp_path.glob(".*"))  # no staging or old folder left


def test_stream_streams_only_kept_samples(selection, sets, tmp_path):
    out, emb, r, meta, mix = selection
    kept = _kept_keys(emb, r)
    m = _mixture(sets)
    for s in m["sources"]:  # one natural pass over each source's kept samples
        s["selection"] = str(out)
        s["repeat"] = 1
        del s["weight"]
    ds = MixtureStream(m, index_cache=tmp_path / "ix")
    assert ds.sizes == [len(kept["big"]), len(kept["small"])]
    got: dict[str, list[str]] = {}
    for s in ds:
        got.setdefault(s["source"], []).append(s["key"])
    for name, keys in got.items():
        assert len(keys) == len(set(keys)) == len(kept[name]) and set(keys) == kept[name]  # one pass, kept only
    assert ds.errors["index_mismatch"] == 0
    again = MixtureStream(m, index_cache=tmp_path / "ix")  # the filtered index comes from the cache
    assert again.fingerprint == ds.fingerprint
    assert [x["key"] for x in again] == [x["key"] for x in MixtureStream(m, index_cache=False)]
    plain = MixtureStream(_mixture(sets), index_cache=tmp_path / "ix")
    assert plain.fingerprint != ds.fingerprint and plain.sizes == [400, 120]


def test_a_selection_for_other_inputs_is_refused(selection, sets, tmp_path):
    out = selection[0]
    m = {"sources": [{"name": "other", "path": str(sets / "other"), "weight": 1, "selection": str(out)}]}
    with pytest.raises(SelectionError, match="made for other inputs"):
        MixtureStream(m, index_cache=False)


def _rewrite(src: Path, dst: Path, table: pa.Table, **meta_changes) -> Path:
    dst.mkdir()
    pq.write_table(table, dst / "selection.parquet")
    meta = json.loads((src / "selection.json").read_text())
    meta["parquet_bytes"] = (dst / "selection.parquet").stat().st_size
    meta.update(meta_changes)
    (dst / "selection.json").write_text(json.dumps(meta))
    return dst


def test_hostile_selection_files(selection, sets, tmp_path):
    out, emb, r, meta, mix = selection
    t = pq.read_table(out / "selection.parquet")
    manifest = json.loads((sets / "small" / "manifest.json").read_text())
    keys = read_index(sets / "small" / "index.parquet", ["key"]).column("key")
    Selection(out).kept_mask(manifest, keys, "small")  # the real one passes
    cases = {
        "no column 'keep'": _rewrite(out, tmp_path / "nokeep", t.drop_columns(["keep"])),
        "column 'keep' is int64": _rewrite(out, tmp_path / "intkeep", t.set_column(
            2, "keep", pa.array(np.asarray(t.column("keep").to_pylist(), np.int64)))),
        "rows, but the inputs": _rewrite(out, tmp_path / "short", t.slice(0, t.num_rows - 1)),
        "format is": _rewrite(out, tmp_path / "fmt", t, format="something-else"),
        "not valid JSON": None,
        "truncated": None,
        "duplicate keys|has key": _rewrite(out, tmp_path / "dup", pa.concat_tables([t.slice(0, t.num_rows - 1),
                                                                                   t.slice(t.num_rows - 2, 1)])),
        "keep and reason disagree": _rewrite(out, tmp_path / "disagree", t.set_column(
            2, "keep", pa.array([True] * t.num_rows))),
    }
    bad_json = tmp_path / "badjson"
    bad_json.mkdir()
    (bad_json / "selection.json").write_text("{not json")
    cases["not valid JSON"] = bad_json
    trunc = tmp_path / "trunc"
    trunc.mkdir()
    data = (out / "selection.parquet").read_bytes()
    (trunc / "selection.parquet").write_bytes(data[: len(data) // 2])
    (trunc / "selection.json").write_text((out / "selection.json").read_text())
    cases["truncated"] = trunc
    for match, d in cases.items():
        with pytest.raises(SelectionError, match=match):
            Selection(d).kept_mask(manifest, keys, "small")
    with pytest.raises(SelectionError, match="no selection.json"):
        Selection(tmp_path / "missing")


def test_shard_materialises_the_selection_and_counts_reasons(selection, sets, tmp_path):
    from defm_data.sets.reader import iter_samples
    from defm_data.sets.stats import compute_stats

    out, emb, r, meta, mix = selection
    kept = _kept_keys(emb, r)
    res = CliRunner().invoke(app, ["shard", str(sets / "big"), "--out", str(tmp_path / "big_sel"), "--selection",
                                   str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    man = json.loads((tmp_path / "big_sel" / "manifest.json").read_text())
    assert man["num_samples"] == len(kept["big"])
    assert {s["key"] for s in iter_samples(tmp_path / "big_sel")} == kept["big"]
    assert man["curation"]["dropped"] == meta["counts"]["by_source"]["big"]["dropped"]
    assert man["options"]["selection"]["digest"] == Selection(out).digest
    # stats over the selection equal stats over the materialised subset
    a = compute_stats(sets / "big", tmp_path / "a.json", selection=str(out), plot=False, progress=False)
    b = compute_stats(tmp_path / "big_sel", tmp_path / "b.json", plot=False, progress=False)
    assert a["num_samples"] == b["num_samples"] == len(kept["big"])
    assert np.allclose(a["mean"], b["mean"], rtol=1e-12) and np.allclose(a["std"], b["std"], rtol=1e-12)
    full = compute_stats(sets / "big", tmp_path / "c.json", plot=False, progress=False)
    assert full["num_samples"] == 400
    res = CliRunner().invoke(app, ["shard", str(sets / "other"), "--out", str(tmp_path / "o"), "--selection", str(out)])
    assert res.exit_code == 2 and "made for other inputs" in res.output


def test_set_batches_in_any_row_groups_and_key_batches(selection, sets, tmp_path, monkeypatch):
    """The reader checks row group by row group against index keys that come in batches of any size."""
    from defm_data.curate import output

    out, emb, r, meta, mix = selection
    monkeypatch.setattr(output, "ROW_GROUP", 7)
    small_groups = tmp_path / "sel"
    write_selection(small_groups, emb, r, inputs=inputs_of(mix))
    assert pq.ParquetFile(small_groups / "selection.parquet").metadata.num_row_groups > 50
    manifest = json.loads((sets / "big" / "manifest.json").read_text())
    keys = read_index(sets / "big" / "index.parquet", ["key"]).column("key")
    want = Selection(out).set_table(manifest, keys, "big", ("key", "keep", "reason"))
    batches = [keys.slice(i, 3) for i in range(0, len(keys), 3)]
    got = pa.concat_tables(Selection(small_groups).set_batches(manifest, batches, "big", ("key", "keep", "reason")))
    assert got.equals(want)
    with pytest.raises(SelectionError, match="has 399 index rows, the selection 400"):
        list(Selection(small_groups).set_batches(manifest, [keys.slice(0, 399)], "big"))
    with pytest.raises(SelectionError, match="more than the 400 index rows"):
        list(Selection(small_groups).set_batches(manifest, [keys, keys.slice(0, 1)], "big"))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 9))
def test_picks_are_the_same_in_any_batching(seed, parts):
    """curate's pictures choose in one batch, the report in many: the same samples either way, and the clusters'
    members by the rule (kept first, the dropped taking at most half the places while kept ones remain)."""
    from defm_data.curate.picks import DuplicatePairs, LargestClusters

    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 300))
    labels = rng.integers(-1, int(rng.integers(1, 20)), n)
    kept = rng.random(n) < rng.random()
    sim = rng.choice([0.95, 0.97, 0.99, np.nan], n).astype(np.float32)
    keys = pa.array([f"k{i}" for i in range(n)])
    cuts = np.sort(rng.integers(0, n + 1, parts - 1))
    spans = list(zip(np.concatenate([[0], cuts]), np.concatenate([cuts, [n]])))

    def run(batches):
        c, p = LargestClusters(clusters=4, per_cluster=6), DuplicatePairs(pairs=7, seed=seed)
        for a, b in batches:
            c.count(labels[a:b], kept[a:b])
        for a, b in batches:
            c.offer(labels[a:b], kept[a:b], lambda idx, a=a: (idx + a).tolist())
            p.offer(keys[a:b], sim[a:b], lambda idx, a=a: (idx + a).tolist())
        return c.largest(), c.members, p.chosen

    one, many = run([(0, n)]), run(spans)
    assert one == many
    largest, members, chosen = one
    for c, size, n_kept in largest:
        rows = np.flatnonzero(labels == c)
        assert size == len(rows) and n_kept == int(kept[rows].sum())
        k, d = rows[kept[rows]], rows[~kept[rows]]
        assert members[c] == np.concatenate([k[: 6 - min(len(d), 3)], d])[:6].tolist()
    assert len(chosen) == min(7, n) and len(set(chosen)) == len(chosen)
    lowest = np.lexsort((np.arange(n), np.nan_to_num(sim, nan=np.inf)))[:3]
    assert chosen[:3] == lowest.tolist()
