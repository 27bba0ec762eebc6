"""``defm-data embed`` of a set on S3 (moto's server behind the fault proxy): the store equals the local set's,
also with forked workers, the URL is recorded without credentials, and the loader aligns against the URL."""
from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from _remote_servers import TEST_SECRET, cache_environment, environment, fast_retries, s3_fixture

from defm_data.cli import app
from defm_data.convert.engine import ConvertSpec, convert
from defm_data.curate.store import load_mixture_embeddings

pytestmark = pytest.mark.timeout(300)
runner = CliRunner()
s3 = pytest.fixture(scope="module")(s3_fixture)


@pytest.fixture(autouse=True)
def _fast_retries(monkeypatch):
    fast_retries(monkeypatch)


@pytest.fixture(scope="module")
def sets(s3, tmp_path_factory):
    work = tmp_path_factory.mktemp("embed-remote")
    env = cache_environment(work)
    with environment(env):
        def spec(out):
            return ConvertSpec(source="synthetic", root=None, out=str(out), samples_per_shard=6, zstd_level=3,
                               options={"count": 20, "seed": 7, "width": 64, "height": 48})

        convert(spec(work / "local"), progress=False)
        url = s3.url("embed-synth")
        convert(spec(url), progress=False)
        yield work, url


def test_embedding_a_set_on_s3_equals_embedding_it_locally(sets, tmp_path):
    work, url = sets
    args = ["--model", "thumbnail", "--no-progress"]
    r = runner.invoke(app, ["embed", url, "--out", str(tmp_path / "remote"), "--workers", "2", *args])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["embed", str(work / "local"), "--out", str(tmp_path / "local"), *args])
    assert r.exit_code == 0, r.output
    parts = sorted((tmp_path / "local" / "parts").glob("part-*"))
    assert len(parts) == 8
    for p in parts:
        assert (tmp_path / "remote" / "parts" / p.name).read_bytes() == p.read_bytes(), p.name
    man = json.loads((tmp_path / "remote" / "manifest.json").read_text())
    assert man["inputs"]["sources"][0]["sets"][0]["path"] == url
    assert TEST_SECRET not in (tmp_path / "remote" / "manifest.json").read_text()
    assert man["digest"] == json.loads((tmp_path / "local" / "manifest.json").read_text())["digest"]

    remote = load_mixture_embeddings(url, tmp_path / "remote", cache_dir=tmp_path / "cache")
    local = load_mixture_embeddings(work / "local", tmp_path / "local", cache_dir=tmp_path / "cache")
    assert remote.keys.to_pylist() == local.keys.to_pylist() and remote.n == 20
    np.testing.assert_array_equal(np.asarray(remote.vectors), np.asarray(local.vectors))
    # the remote set's embeddings also align from the local copy's store: the same shards, by sha256
    cross = load_mixture_embeddings(url, tmp_path / "local", cache_dir=tmp_path / "cache")
    np.testing.assert_array_equal(np.asarray(cross.vectors), np.asarray(local.vectors))
