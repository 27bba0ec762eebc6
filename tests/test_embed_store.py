"""``defm-data embed`` into an embedding store and ``load_mixture_embeddings`` back: the rows, the same bytes
whatever the workers, parts or executor, resume after ``kill -9``, and the refusals of stale stores."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from _procs import kill_when

from defm_data.cli import app
from defm_data.convert.engine import ConvertSpec, convert
from defm_data.curate import store_manifest as sm
from defm_data.curate.store import load_mixture_embeddings
from defm_data.curate.thumbnail import thumbnails
from defm_data.eval.embed_store import embed_mixture
from defm_data.format.manifest import read_index
from defm_data.sets.reader import iter_samples

runner = CliRunner()


def _synth(out: Path, count: int, seed: int, per_shard: int, **options) -> Path:
    convert(ConvertSpec(source="synthetic", root=None, out=str(out), samples_per_shard=per_shard, zstd_level=3,
                        options={"count": count, "seed": seed, "width": 64, "height": 48, **options}),
            progress=False)
    return out


@pytest.fixture(scope="module")
def mix(tmp_path_factory) -> Path:
    """Two sources: 'alpha' (one set of 5 shards), 'beta' (two sets of 2 shards each)."""
    root = tmp_path_factory.mktemp("embed-mix")
    _synth(root / "a", 26, 0, 6)
    _synth(root / "b1", 10, 1, 6)
    _synth(root / "b2", 7, 2, 4)
    (root / "mix.yaml").write_text("sources:\n  - {name: alpha, path: a, weight: 1}\n"
                                   "  - {name: beta, path: [b1, b2], weight: 2}\n")
    return root


@pytest.fixture(scope="module")
def vit(tmp_path_factory) -> Path:
    """A tiny ViT export of fixed random weights (a registry name alone is a new random init every time)."""
    import torch

    from defm_data.models.exports import export_encoder
    from defm_data.models.registry import create_model

    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("vit") / "vit"
    export_encoder(out, create_model("vit_tiny14"), name="vit_tiny14", input_size=28)
    return out


def _files(store: Path) -> dict[str, bytes]:
    return {str(p.relative_to(store)): p.read_bytes() for p in sorted(store.rglob("*"))
            if p.is_file() and p.name != ".defm-lock"}


def _mixture_samples(mix: Path) -> list[tuple[str, dict]]:
    return [(src, s) for src, sets in (("alpha", ["a"]), ("beta", ["b1", "b2"])) for d in sets
            for s in iter_samples(mix / d, with_seg=False)]


def test_thumbnail_store_round_trip(mix, tmp_path):
    s = embed_mixture(mix / "mix.yaml", "thumbnail", tmp_path / "st", progress=False)
    assert s.finished and s.parts_total == 5 + 2 + 2 and s.rows_written == 43 and s.dim == 256
    man = json.loads((tmp_path / "st" / "manifest.json").read_text())
    assert man["format"] == "defm-embedding-store" and man["version"] == 1 and man["dtype"] == "float16"
    assert man["embedder"]["name"] == "thumbnail" and man["embedder"]["input_size"] == 16
    assert [s_["name"] for s_ in man["inputs"]["sources"]] == ["alpha", "beta"]
    assert [len(st["shards"]) for src in man["inputs"]["sources"] for st in src["sets"]] == [5, 2, 2]
    assert man["num_rows"] == 43 and man["digest"] == s.digest and man["skipped"] == {}
    part = pq.read_table(tmp_path / "st" / man["parts"][0]["file"])
    assert part.schema.names == ["source", "key", "embedding"]
    assert str(part.schema.field("embedding").type) == "fixed_size_list<element: halffloat not null>[256]"

    e = load_mixture_embeddings(mix / "mix.yaml", tmp_path / "st", cache_dir=tmp_path / "cache")
    samples = _mixture_samples(mix)
    assert e.n == 43 and e.dim == 256 and e.sources == ("alpha", "beta") and e.digest == s.digest
    assert e.keys.to_pylist() == [x["key"] for _, x in samples]  # index order = stored order here
    assert e.source_id.tolist() == [0] * 26 + [1] * 17
    expect = thumbnails([x["depth"] for _, x in samples]).astype(np.float16)
    np.testing.assert_array_equal(np.asarray(e.vectors), expect)
    vf = np.concatenate([read_index(mix / d / "index.parquet", ["valid_fraction"]).column(0).to_numpy()
                         for d in ("a", "b1", "b2")])
    np.testing.assert_array_equal(e.valid_fraction, vf.astype(np.float32))
    assert e.status_counts() == {"ok": 43, "no_embedding": 0, "nonfinite_embedding": 0, "zero_embedding": 0}
    assert isinstance(e.vectors, np.memmap)
    # a set on its own aligns against the same store (by contents), and a second load maps the cache
    one = load_mixture_embeddings(mix / "b2", tmp_path / "st", cache_dir=tmp_path / "cache")
    np.testing.assert_array_equal(np.asarray(one.vectors), expect[36:])
    again = load_mixture_embeddings(mix / "mix.yaml", tmp_path / "st", cache_dir=tmp_path / "cache")
    assert again.keys.to_pylist() == e.keys.to_pylist()
    assert len([p for p in (tmp_path / "cache").iterdir() if not p.name.startswith(".")]) == 2


def test_same_bytes_whatever_workers_and_parts(mix, vit, tmp_path):
    kw = dict(model=str(vit), batch_size=4, progress=False)
    one = embed_mixture(mix / "mix.yaml", out=tmp_path / "one", **kw)
    two = embed_mixture(mix / "mix.yaml", out=tmp_path / "two", workers=2, **kw)
    p0 = embed_mixture(mix / "mix.yaml", out=tmp_path / "parts", part="1/3", **kw)
    p1 = embed_mixture(mix / "mix.yaml", out=tmp_path / "parts", part="0/3", **kw)
    assert not p0.finished and not p1.finished and not (tmp_path / "parts" / "manifest.json").exists()
    p2 = embed_mixture(mix / "mix.yaml", out=tmp_path / "parts", part="2/3", **kw)
    assert p2.finished and p0.parts_in_run + p1.parts_in_run + p2.parts_in_run == 9
    ref = _files(tmp_path / "one")
    assert len(ref) == 2 + 2 * 9
    assert _files(tmp_path / "two") == ref and _files(tmp_path / "parts") == ref
    assert one.digest == two.digest == p2.digest
    # a rerun of a complete store does nothing
    again = embed_mixture(mix / "mix.yaml", out=tmp_path / "one", **kw)
    assert again.finished and again.parts_run == 0 and again.parts_done_before == 9


def _embed_part(args: tuple) -> None:
    mix_yaml, out, part = args
    embed_mixture(mix_yaml, "thumbnail", out, part=part, progress=False)


def test_parts_running_at_once_complete_the_store_once(mix, tmp_path):
    """Three part processes at once: each locks its slice, the manifest is written by whichever finds the others
    done, under the lock the others wait for, and the store equals one made by a single run."""
    import multiprocessing as mp

    embed_mixture(mix / "mix.yaml", "thumbnail", tmp_path / "one", progress=False)
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_embed_part, args=((mix / "mix.yaml", tmp_path / "parts", f"{i}/3"),))
             for i in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
    assert [p.exitcode for p in procs] == [0, 0, 0]
    assert _files(tmp_path / "parts") == _files(tmp_path / "one")


@pytest.mark.slow
def test_the_ray_executor_gives_the_same_bytes(mix, vit, tmp_path, monkeypatch):
    """A local Ray, started and stopped by the run: the encoder is shipped to its workers once (its start, a
    process importing torch per CPU, is most of this test's time)."""
    ray = pytest.importorskip("ray")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    kw = dict(model=str(vit), batch_size=4, progress=False)
    local = embed_mixture(mix / "mix.yaml", out=tmp_path / "local", **kw)
    assert not ray.is_initialized()
    r = embed_mixture(mix / "mix.yaml", out=tmp_path / "ray", executor="ray", **kw)
    assert not ray.is_initialized() and r.finished and r.parts_run == 9
    assert _files(tmp_path / "ray") == _files(tmp_path / "local") and r.digest == local.digest


@pytest.mark.slow
def test_kill_minus_9_then_rerun_redoes_only_missing_parts(vit, tmp_path):
    src = _synth(tmp_path / "set", 36, 4, 3)  # 12 parts
    args = ["embed", str(src), "--model", str(vit), "--size", "224", "--batch-size", "3", "--no-progress"]
    embed_mixture(src, str(vit), tmp_path / "ref", size=224, batch_size=3, progress=False)
    victim = tmp_path / "victim"
    records = lambda: len(list((victim / "parts").glob("part-*.json"))) if (victim / "parts").is_dir() else 0  # noqa
    kill_when(args + ["--out", str(victim)], lambda: records() >= 3)
    assert not (victim / "manifest.json").exists()
    done = records()
    assert 3 <= done < 12
    s = embed_mixture(src, str(vit), victim, size=224, batch_size=3, progress=False)
    assert s.finished and s.parts_done_before == done and s.parts_run == 12 - done
    assert _files(victim) == _files(tmp_path / "ref")  # a temporary file of the killed run is gone too


def test_stale_stores_are_refused_and_overwrite_removes_only_its_own_files(mix, tmp_path):
    st = tmp_path / "st"
    embed_mixture(mix / "b1", "thumbnail", st, progress=False)
    (st / "README.txt").write_text("mine")
    (st / "parts" / "notes.txt").write_text("mine too")
    with pytest.raises(sm.StoreError, match=r"input_size: store 16, now 8.*pass --overwrite"):
        embed_mixture(mix / "b1", "thumbnail", st, size=8, progress=False)
    with pytest.raises(sm.StoreError, match="dtype: store 'float16', now 'float32'"):
        embed_mixture(mix / "b1", "thumbnail", st, dtype="float32", progress=False)
    with pytest.raises(sm.StoreError, match="sources: store"):
        embed_mixture(mix / "mix.yaml", "thumbnail", st, progress=False)
    with pytest.raises(sm.StoreError, match="cannot be combined with --part"):
        embed_mixture(mix / "b1", "thumbnail", st, size=8, overwrite=True, part="0/2", progress=False)
    s = embed_mixture(mix / "b1", "thumbnail", st, size=8, overwrite=True, progress=False)
    assert s.finished and s.dim == 64 and s.parts_run == 2
    assert (st / "README.txt").read_text() == "mine" and (st / "parts" / "notes.txt").read_text() == "mine too"

    # a set that changed after the store was made: refused by embed and by the loader
    changed = _synth(tmp_path / "b1", 10, 1, 6)
    embed_mixture(changed, "thumbnail", tmp_path / "st2", progress=False)
    _synth(tmp_path / "b1x", 10, 9, 6)
    for name in ("manifest.json", "index.parquet", "synthetic-000000-0000.tar", "synthetic-000001-0000.tar"):
        (changed / name).write_bytes((tmp_path / "b1x" / name).read_bytes())
    with pytest.raises(sm.StoreError, match=r"set .*b1: 2 shard\(s\) new or changed"):
        embed_mixture(changed, "thumbnail", tmp_path / "st2", progress=False)
    with pytest.raises(sm.StoreError, match=r"does not hold the embeddings of set .*b1"):
        load_mixture_embeddings(changed, tmp_path / "st2", cache_dir=tmp_path / "cache")


def test_unfinished_foreign_and_damaged_stores(mix, tmp_path):
    st = tmp_path / "st"
    embed_mixture(mix / "mix.yaml", "thumbnail", st, part="0/2", progress=False)
    with pytest.raises(sm.StoreError, match=r"unfinished embedding store \(4 of 9 parts"):
        load_mixture_embeddings(mix / "mix.yaml", st, cache_dir=tmp_path / "cache")
    embed_mixture(mix / "mix.yaml", "thumbnail", st, part="1/2", progress=False)
    load_mixture_embeddings(mix / "mix.yaml", st, cache_dir=tmp_path / "cache")
    # a part changed after the manifest: refused by its sha256, not read
    man = json.loads((st / "manifest.json").read_text())
    p = st / man["parts"][3]["file"]
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 1
    p.write_bytes(bytes(data))
    with pytest.raises(sm.StoreError, match="sha256 differs"):
        load_mixture_embeddings(mix / "mix.yaml", st, cache_dir=tmp_path / "cache2")
    # a manifest that lies: a part outside the store, a shard it does not hold, JSON nested too deep
    good = (st / "manifest.json").read_text()
    for edit, message in ((lambda m: m["parts"][0].update(file="../../etc/passwd"), "must be the part file"),
                          (lambda m: m["parts"][2].update(shard="other.tar"), r"does not name input shard 2"),
                          (lambda m: m.update(dim=10**9), r"dim 1000000000 is not in \[1, 65536\]")):
        m = json.loads(good)
        edit(m)
        (st / "manifest.json").write_text(json.dumps(m))
        with pytest.raises(sm.StoreError, match=message):
            load_mixture_embeddings(mix / "mix.yaml", st, cache_dir=tmp_path / "cache3")
    (st / "manifest.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(sm.StoreError, match="not valid JSON"):
        load_mixture_embeddings(mix / "mix.yaml", st, cache_dir=tmp_path / "cache3")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "holiday.jpg").write_bytes(b"x")
    from defm_data.format.outdir import OutputError

    with pytest.raises(OutputError, match="not empty and not an embedding store"):
        embed_mixture(mix / "b1", "thumbnail", foreign, progress=False)
    with pytest.raises(OutputError, match="--out lies inside the input"):
        embed_mixture(mix / "b1", "thumbnail", mix / "b1" / "emb", progress=False)


def test_cli_embed_store_and_refusal(mix, tmp_path):
    r = runner.invoke(app, ["embed", str(mix / "mix.yaml"), "--model", "thumbnail", "--out", str(tmp_path / "st"),
                            "--workers", "2", "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "9 parts embedded now, 0 already done, of 9; 43 rows written" in r.output and "complete: digest" in r.output
    r = runner.invoke(app, ["embed", str(mix / "mix.yaml"), "--model", "thumbnail", "--size", "4",
                            "--out", str(tmp_path / "st"), "--no-progress"])
    assert r.exit_code == 2 and "error:" in r.output and "pass --overwrite" in r.output
    r = runner.invoke(app, ["embed", str(mix / "b1"), "--model", "thumbnail", "--out", str(tmp_path / "f.npy"),
                            "--part", "0/2"])
    assert r.exit_code == 2 and "--part apply to an embedding store" in r.output


def test_unreadable_samples_are_counted_and_a_missing_shard_stops_the_run(tmp_path):
    from _setmaker import make_set

    from defm_data.format.codec import DEPTH_MEMBER

    def ramp(i: int, h: int, w: int) -> np.ndarray:  # depth with a layout (a flat frame's descriptor is zero)
        return (1000 + 50 * np.arange(w)[None, :] + 30 * np.arange(h)[:, None] + i).astype(np.uint16)

    d = make_set(tmp_path / "s", "s", [4, 4, 4], codes_fn=ramp, extra_members={5: {DEPTH_MEMBER: b"not zstd"}})
    st = embed_mixture([d], "thumbnail", tmp_path / "st", progress=False)
    assert st.finished and st.rows_written == 11 and st.skipped == {"corrupt_sample": 1}
    man = json.loads((tmp_path / "st" / "manifest.json").read_text())
    assert man["skipped"] == {"corrupt_sample": 1} and [p["rows"] for p in man["parts"]] == [4, 3, 4]
    e = load_mixture_embeddings([d], tmp_path / "st", cache_dir=tmp_path / "cache")
    assert e.status.tolist() == [0] * 5 + [1] + [0] * 6 and not np.asarray(e.vectors[5]).any()
    assert e.info["store_skipped"] == {"corrupt_sample": 1} and e.status_counts()["no_embedding"] == 1

    (d / "s-0001-0000.tar").unlink()
    with pytest.raises(sm.StoreError, match=r"s-0001-0000\.tar: cannot read the shard .*nothing was committed for it"):
        embed_mixture(d, "thumbnail", tmp_path / "st2", progress=False)
    assert sorted(p.name for p in (tmp_path / "st2" / "parts").iterdir()) == \
        ["part-000000.json", "part-000000.parquet"]  # the shard before it is kept; nothing half-written
