"""Curation of a set on S3 (moto's server behind the fault proxy), end to end: ``embed`` and ``curate`` the set at
its s3:// URL, ``shard --selection`` into s3://, and a mixture with ``selection:`` streamed from there; every
result equals the one of the same set's local copy."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from _curate_data import make_scene_set
from _remote_servers import TEST_SECRET, cache_environment, environment, fast_retries, s3_fixture

from defm_data.cli import app
from defm_data.storage import fs as rfs
from defm_data.stream import MixtureStream

pytestmark = pytest.mark.timeout(300)
torch.set_num_threads(1)
runner = CliRunner()
s3 = pytest.fixture(scope="module")(s3_fixture)
#: 18 scenes, 6 near-copies of them (three of scenes in the same shard, three of the other shard), 2 flat frames
SCENES = [(s, 0) for s in range(18)] + [(s, 1) for s in (0, 3, 9, 12, 14, 16)] + [(-1, 0)] * 2


@pytest.fixture(autouse=True)
def _fast_retries(monkeypatch):
    fast_retries(monkeypatch)


@pytest.fixture(scope="module")
def sets(s3, tmp_path_factory):
    """The set ``r`` locally and, file for file the same, at an s3:// URL."""
    work = tmp_path_factory.mktemp("curate-remote")
    env = {**cache_environment(work), "DEFM_DATA_CACHE": str(work / "cache")}
    with environment(env):
        local = make_scene_set(work / "r", "r", SCENES, [12, 14])
        url = s3.url("curate", "r")
        for p in sorted(local.iterdir()):
            rfs.put_file(p, f"{url}/{p.name}")
        yield work, local, url


def invoke(*args: str) -> str:
    r = runner.invoke(app, [*args, "--no-progress"])
    assert r.exit_code == 0, r.output
    return r.output


def curate(inp: str, store: Path, out: Path) -> str:
    return invoke("curate", inp, "--embeddings", str(store), "--dedup-eps", "0.01", "--target-count", "12",
                  "--out", str(out))


def test_curating_a_set_on_s3_equals_curating_it_locally(s3, sets, tmp_path):
    work, local, url = sets
    invoke("embed", url, "--model", "thumbnail", "--out", str(tmp_path / "emb_remote"))
    invoke("embed", str(local), "--model", "thumbnail", "--out", str(tmp_path / "emb_local"))
    said = curate(url, tmp_path / "emb_remote", tmp_path / "sel_remote")
    assert curate(str(local), tmp_path / "emb_local", tmp_path / "sel_local") == said.replace(
        str(tmp_path / "sel_remote"), str(tmp_path / "sel_local"))
    assert said.startswith("kept 12 of 26 samples; balance 6; semantic_duplicate 6; zero_embedding 2")
    # the rows, and the pictures drawn from the set's shards, are the local copy's
    for name in ("selection.parquet", "clusters.png", "duplicates.png", "cluster_sizes.png"):
        assert (tmp_path / "sel_remote" / name).read_bytes() == (tmp_path / "sel_local" / name).read_bytes(), name
    remote_meta = json.loads((tmp_path / "sel_remote" / "selection.json").read_text())
    local_meta = json.loads((tmp_path / "sel_local" / "selection.json").read_text())
    assert remote_meta["counts"] == local_meta["counts"] and remote_meta["embeddings"] == local_meta["embeddings"]
    assert remote_meta["inputs"][0]["sets"][0]["path"] == url
    assert TEST_SECRET not in (tmp_path / "sel_remote" / "selection.json").read_text()
    # the URL's rows also come from the local copy's store (the same shards, by sha256)
    curate(url, tmp_path / "emb_local", tmp_path / "sel_cross")
    assert (tmp_path / "sel_cross" / "selection.parquet").read_bytes() == \
        (tmp_path / "sel_local" / "selection.parquet").read_bytes()

    # shard --selection from s3 into s3: the objects of the local result, the manifest counting the same reasons
    out_url = s3.url("curate", "r_curated")
    invoke("shard", url, "--selection", str(tmp_path / "sel_remote"), "--out", out_url)
    invoke("shard", str(local), "--selection", str(tmp_path / "sel_local"), "--out", str(tmp_path / "r_curated"))
    remote_objects = {rel: hashlib.sha256(rfs.read_bytes(f"{out_url}/{rel}")).hexdigest()
                      for rel in rfs.list_objects(out_url) if rel != "manifest.json"}
    local_files = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in (tmp_path / "r_curated").iterdir()
                   if p.is_file() and p.name != "manifest.json" and not p.name.startswith(".")}
    assert remote_objects == local_files and len(remote_objects) >= 2
    rm = json.loads(rfs.read_bytes(f"{out_url}/manifest.json"))
    lm = json.loads((tmp_path / "r_curated" / "manifest.json").read_text())
    assert rm["num_samples"] == lm["num_samples"] == 12
    assert rm["curation"] == lm["curation"] and rm["curation"]["dropped"] == local_meta["counts"]["by_reason"]

    # a mixture of the s3 set with its selection streams the kept samples
    kept = {(s["key"]) for s in MixtureStream(
        {"sources": [{"name": "r", "path": url, "selection": str(tmp_path / "sel_remote"), "repeat": 1}]},
        index_cache=False)}
    assert len(kept) == 12
    assert kept == {s["key"] for s in MixtureStream({"sources": [{"name": "r", "path": out_url, "repeat": 1}]},
                                                    index_cache=False)}
