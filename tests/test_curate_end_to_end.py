"""Curation from the CLI, end to end on converted sets: ``embed`` (thumbnail, and a tiny random ViT) → ``curate``
→ ``shard --selection`` → a mixture with ``selection:`` streamed by MixtureStream → ``stats --selection``; the
counts and reasons agree at every step, ``--workers 2`` writes the same bytes, and every decision is the one the
generated data implies (a duplicate names the kept copy of its own scene, a leak the evaluation frame of it)."""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch
import yaml
from typer.testing import CliRunner

from _curate_data import scene_mixture

from defm_data.cli import app
from defm_data.sets.reader import iter_samples
from defm_data.stream import MixtureStream

torch.set_num_threads(1)
runner = CliRunner()
EPS = "0.01"
TARGET = 40
#: what the generated sets hold (see scene_mixture): flat frames, copies of alpha's scenes in val, copies of a
#: scene in the same or the other source; the rest of the pool is cut by balance to TARGET
EXPECTED = {"zero_embedding": 3, "eval_leak": 3, "semantic_duplicate": 16, "balance": 79 - 3 - 3 - 16 - TARGET}


def invoke(*args: str) -> str:
    r = runner.invoke(app, [*args, "--no-progress"])
    assert r.exit_code == 0, r.output
    return r.output


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    root = tmp_path_factory.mktemp("curate-e2e")
    info = scene_mixture(root / "sets")
    (root / "mix.yaml").write_text(yaml.safe_dump(info["mixture"]))
    # one store for the training sources and the evaluation set: a store may hold more sets than a curation uses
    stored = {"sources": info["mixture"]["sources"] + [{"name": "val", "path": str(info["val"]), "weight": 1.0}]}
    (root / "embed.yaml").write_text(yaml.safe_dump(stored))
    invoke("embed", str(root / "embed.yaml"), "--model", "thumbnail", "--out", str(root / "emb"))
    return root, info


def curate_args(root: Path, out: Path, *extra: str) -> list[str]:
    return ["curate", str(root / "mix.yaml"), "--embeddings", str(root / "emb"), "--dedup-eps", EPS,
            "--target-count", str(TARGET), "--against", str(root / "sets" / "v"), "--out", str(out), *extra]


@pytest.fixture(scope="module")
def selection(work):
    root, info = work
    out = invoke(*curate_args(root, root / "sel"))
    return root / "sel", out


def files_of(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


def scene_of(info: dict, source: str | None, key: str) -> tuple[int, int]:
    name, i = key.rsplit("_", 1)
    return info["scenes"][name][int(i)]


def test_curate_decides_what_the_data_implies(work, selection):
    root, info = work
    sel, output = selection
    rows = pq.read_table(sel / "selection.parquet").to_pylist()
    meta = json.loads((sel / "selection.json").read_text())
    by_reason = Counter(x["reason"] for x in rows if not x["keep"])
    assert dict(by_reason) == EXPECTED == meta["counts"]["by_reason"]
    assert meta["counts"]["kept"] == TARGET == sum(x["keep"] for x in rows)
    assert output.startswith(f"kept {TARGET} of 79 samples; balance {EXPECTED['balance']}; eval_leak 3; "
                             "semantic_duplicate 16; zero_embedding 3")
    for s, slot in meta["counts"]["by_source"].items():
        mine = [x for x in rows if x["source"] == s]
        assert slot["total"] == len(mine) == info["sizes"][s]
        assert slot["kept"] == sum(x["keep"] for x in mine)
        assert slot["dropped"] == dict(Counter(x["reason"] for x in mine if not x["keep"]))
    survivors = {(x["source"], x["key"]) for x in rows if x["reason"] in (None, "balance")}
    cross = 0
    for x in rows:
        scene = scene_of(info, x["source"], x["key"])
        if x["reason"] == "semantic_duplicate":  # the kept copy of the same scene, in either source
            assert (x["duplicate_of_source"], x["duplicate_of"]) in survivors
            assert scene_of(info, None, x["duplicate_of"])[0] == scene[0] and x["similarity"] > 1 - float(EPS)
            cross += x["duplicate_of_source"] != x["source"]
        elif x["reason"] == "eval_leak":
            assert x["duplicate_of_source"] == "v" and scene_of(info, None, x["duplicate_of"])[0] == scene[0]
        elif x["reason"] == "zero_embedding":
            assert scene[0] == -1
        else:
            assert x["duplicate_of"] is None and x["cluster_l1"] is not None
    assert cross == 4  # beta's copies of alpha's scenes
    assert set(meta["pictures"]) == {"cluster_sizes.png", "clusters.png", "duplicates.png"}


def test_workers_give_the_same_bytes(work, selection):
    root, _ = work
    invoke(*curate_args(root, root / "sel2", "--workers", "2"))
    assert files_of(root / "sel2") == files_of(selection[0])


def test_shard_stream_and_stats_agree_with_the_selection(work, selection, tmp_path):
    root, info = work
    sel = selection[0]
    rows = pq.read_table(sel / "selection.parquet").to_pylist()
    meta = json.loads((sel / "selection.json").read_text())
    kept = {s: {x["key"] for x in rows if x["source"] == s and x["keep"]} for s in info["sizes"]}
    mix = info["mixture"]
    # shard --selection: each source materialised, the others counted by reason in its manifest
    for src in mix["sources"]:
        paths = src["path"] if isinstance(src["path"], list) else [src["path"]]
        invoke("shard", *paths, "--selection", str(sel), "--name", src["name"], "--out", str(tmp_path / src["name"]))
        man = json.loads((tmp_path / src["name"] / "manifest.json").read_text())
        assert man["num_samples"] == len(kept[src["name"]])
        assert man["curation"]["dropped"] == meta["counts"]["by_source"][src["name"]]["dropped"]
        assert {s["key"] for s in iter_samples(tmp_path / src["name"])} == kept[src["name"]]
    # a mixture whose sources name the selection streams its kept samples, one pass each
    with_sel = {"seed": 0, "sources": [{**s, "selection": str(sel), "repeat": 1} for s in mix["sources"]]}
    for s in with_sel["sources"]:
        s.pop("weight")
    ds = MixtureStream(with_sel, index_cache=tmp_path / "ix")
    assert ds.sizes == [len(kept["alpha"]), len(kept["beta"])]
    streamed: dict[str, list[str]] = {}
    for s in ds:
        streamed.setdefault(s["source"], []).append(s["key"])
    assert {k: sorted(v) for k, v in streamed.items()} == {k: sorted(v) for k, v in kept.items()}
    materialised = {"seed": 0, "sources": [{"name": n, "path": str(tmp_path / n), "repeat": 1} for n in kept]}
    assert MixtureStream(materialised, index_cache=False).sizes == ds.sizes
    # stats --selection, and stats of the mixture that names it, count the kept samples only
    invoke("stats", str(root / "mix.yaml"), "--selection", str(sel), "--out", str(tmp_path / "a.json"), "--no-plot")
    (tmp_path / "with_sel.yaml").write_text(yaml.safe_dump(with_sel))
    invoke("stats", str(tmp_path / "with_sel.yaml"), "--out", str(tmp_path / "b.json"), "--no-plot")
    a, b = (json.loads((tmp_path / f).read_text()) for f in ("a.json", "b.json"))
    assert a["num_samples"] == b["num_samples"] == TARGET and a["mean"] == b["mean"] and a["std"] == b["std"]


def test_refusals(work, selection):
    root, _ = work
    args = curate_args(root, selection[0])
    r = runner.invoke(app, [*args, "--no-progress"])
    assert r.exit_code == 2 and "pass --overwrite" in r.output
    r = runner.invoke(app, [*curate_args(root, root / "s3"), "--mode", "nope", "--no-progress"])
    assert r.exit_code == 2 and "mode must be one of semdedup, components" in r.output
    r = runner.invoke(app, ["curate", str(root / "mix.yaml"), "--embeddings", str(root / "nothing"), "--dedup-eps",
                            EPS, "--out", str(root / "s4"), "--no-progress"])
    assert r.exit_code == 2 and "nothing" in r.output and "Traceback" not in r.output
    assert not (root / "s3").exists() and not (root / "s4").exists()


def test_a_tiny_encoder_store(work, tmp_path):
    """The same path with an encoder's store: a tiny ViT of fixed random weights (which maps these frames within
    1e-4 of each other in cosine distance, so only the balance decides here)."""
    from defm_data.models.exports import export_encoder
    from defm_data.models.registry import create_model

    root, info = work
    torch.manual_seed(0)
    export_encoder(tmp_path / "vit", create_model("vit_tiny14"), name="vit_tiny14", input_size=28)
    invoke("embed", str(root / "mix.yaml"), "--model", str(tmp_path / "vit"), "--out", str(tmp_path / "emb"))
    out = invoke("curate", str(root / "mix.yaml"), "--embeddings", str(tmp_path / "emb"), "--dedup-eps", "0",
                 "--target-count", "30", "--out", str(tmp_path / "sel"))
    meta = json.loads((tmp_path / "sel" / "selection.json").read_text())
    rows = pq.read_table(tmp_path / "sel" / "selection.parquet").to_pylist()
    assert meta["dimension"] == json.loads((tmp_path / "emb" / "manifest.json").read_text())["dim"] > 16 and meta["counts"]["kept"] == 30 == sum(x["keep"] for x in rows)
    assert meta["counts"]["by_reason"] == {"balance": 49} == dict(Counter(x["reason"] for x in rows if not x["keep"]))
    assert out.startswith("kept 30 of 79 samples")
    ds = MixtureStream({"sources": [{**s, "selection": str(tmp_path / "sel")} for s in info["mixture"]["sources"]]},
                       index_cache=False)
    assert sum(ds.sizes) == 30
