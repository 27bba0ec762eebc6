"""The whole-set passes over S3 (moto behind a counting proxy): ``verify`` and ``shard`` read each shard's bytes
once — the same read hashes and decodes it — and give what they give on a local copy."""
from __future__ import annotations

import pytest

from _remote_servers import environment, s3_fixture

from defm_data.convert.engine import ConvertSpec, convert
from defm_data.sets.setops import build_set
from defm_data.sets.verify import verify_set
from defm_data.storage import fs as rfs

pytestmark = pytest.mark.timeout(300)
s3 = pytest.fixture(scope="module")(s3_fixture)


@pytest.fixture(scope="module")
def sets(s3, tmp_path_factory):
    root = tmp_path_factory.mktemp("scale-remote")
    env = {"DEFM_STAGING": str(root / "staging"), "DEFM_REMOTE_CACHE": str(root / "remote-cache"),
           "DEFM_PASS_JOURNALS": str(root / "journals")}
    with environment(env):
        spec = dict(source="synthetic", root=None, samples_per_shard=8, zstd_level=1,
                    options={"count": 40, "seed": 3, "width": 64, "height": 48})
        local = root / "local"
        convert(ConvertSpec(out=str(local), **spec), progress=False)
        url = s3.url("scale")
        convert(ConvertSpec(out=url, **spec), progress=False)
        yield local, url, root


def _shard_bytes(url: str) -> int:
    return sum(n for name, n in rfs.list_objects(url).items() if name.endswith(".tar"))


def test_remote_verify_reads_each_shard_once(s3, sets):
    local, url, _ = sets
    verify_set(url)  # the manifest and index are fetched once per node: warm them
    before = s3.proxy.body_bytes
    rep = verify_set(url, workers=2)
    assert rep.ok and rep.samples_checked == 40 and rep.problems == verify_set(local).problems
    sent = s3.proxy.body_bytes - before
    assert _shard_bytes(url) <= sent < 1.05 * _shard_bytes(url)


def test_remote_shard_reads_each_input_shard_once_and_writes_the_local_bytes(s3, sets):
    local, url, root = sets
    build_set([local], root / "from-local", samples_per_shard=6, val_fraction=0.2, val_out=root / "val-local")
    verify_set(url)
    before = s3.proxy.body_bytes
    build_set([url], root / "from-s3", samples_per_shard=6, val_fraction=0.2, val_out=root / "val-s3")
    sent = s3.proxy.body_bytes - before
    assert _shard_bytes(url) <= sent < 1.05 * _shard_bytes(url)
    for a, b in (("from-local", "from-s3"), ("val-local", "val-s3")):
        got = {p.name: p.read_bytes() for p in (root / b).glob("*.tar")}
        assert got and got == {p.name: p.read_bytes() for p in (root / a).glob("*.tar")}
        assert (root / a / "index.parquet").read_bytes() == (root / b / "index.parquet").read_bytes()
