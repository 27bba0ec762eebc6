"""The storage layer against a real S3 API (moto in server mode behind a fault-injecting proxy) and a real HTTP
server with Range support: ranged reads, retries, metadata and shard caches, prefetching, redaction."""
from __future__ import annotations

import hashlib
import multiprocessing as mp
import os

import pytest

from _remote_servers import TEST_SECRET, RangeHTTPServer, s3_fixture

from defm_data import storage
from defm_data.storage import fs, retry
from defm_data.storage.cache import ShardCache, parse_bytes
from defm_data.storage.errors import ObjectChanged
from defm_data.storage.options import options_for, parse_option_args
from defm_data.storage.reader import ReadOptions, RemoteReader

pytestmark = pytest.mark.timeout(120)

s3 = pytest.fixture(scope="module")(s3_fixture)


@pytest.fixture(autouse=True)
def _fresh_caches(tmp_path, monkeypatch):
    monkeypatch.setenv("DEFM_REMOTE_CACHE", str(tmp_path / "remote-cache"))
    monkeypatch.setattr(retry, "DEFAULT_POLICY", retry.RetryPolicy(attempts=4, base_s=0.01, cap_s=0.05))


def put(s3, name: str, data: bytes) -> str:
    url = s3.url(name)
    fs.put_bytes(url, data)
    return url


@pytest.fixture(params=["signed-url", "sdk"])
def read_path(request, monkeypatch):
    """Both ways a ranged read can go: a plain GET of a signed URL, or the SDK's own ranged read."""
    monkeypatch.setenv("DEFM_SIGNED_READS", "1" if request.param == "signed-url" else "0")
    return request.param


def test_ranged_read_fetches_exactly_the_range(s3, read_path):
    data = os.urandom(200_000)
    url = put(s3, "t/ranged.bin", data)
    before = s3.proxy.body_bytes
    assert fs.read_range(url, 12_345, 50_000) == data[12_345:62_345]
    assert s3.proxy.body_bytes - before == 50_000
    assert fs.read_range(url, 199_990, 100) == data[199_990:]  # past the end: short, never padded
    assert storage.size_of(url) == 200_000
    assert storage.sha256(url) == __import__("hashlib").sha256(data).hexdigest()


def test_missing_object_fails_at_once_without_retries(s3, read_path):
    before = retry.STATS.retries
    with pytest.raises(storage.ObjectNotFound, match="s3://sets/t/nope.bin"):
        fs.read_range(s3.url("t/nope.bin"), 0, 10)
    assert retry.STATS.retries == before
    assert not storage.exists(s3.url("t/nope.bin"))


def test_503_slowdown_is_retried_with_backoff_and_counted(s3, read_path):
    url = put(s3, "t/throttled.bin", b"x" * 1000)
    left = {"n": 3}

    def fail(method, path, headers):
        if method == "GET" and path.split("?")[0].endswith("/t/throttled.bin") and left["n"] > 0:
            left["n"] -= 1
            return True
        return False

    s3.proxy.fail = fail
    try:
        before = retry.STATS.snapshot().get("throttled", 0)
        assert fs.read_range(url, 10, 20) == b"x" * 20
        assert retry.STATS.snapshot()["throttled"] - before == 3
    finally:
        s3.proxy.fail = None


def test_persistent_503_gives_up_with_a_clear_redacted_message(s3, read_path):
    url = put(s3, "t/down.bin", b"y" * 100)
    s3.proxy.fail = lambda m, p, h: m == "GET"
    try:
        with pytest.raises(storage.StorageError) as e:
            fs.read_range(url, 0, 10)
    finally:
        s3.proxy.fail = None
    msg = str(e.value)
    assert "s3://sets/t/down.bin" in msg and "after 4 tries" in msg
    assert TEST_SECRET not in msg and os.environ["AWS_ACCESS_KEY_ID"] not in msg


def test_connection_reset_is_transient():
    assert retry.transient_kind(ConnectionResetError("reset by peer")) == "connection"
    assert retry.transient_kind(TimeoutError()) == "timeout"
    assert retry.transient_kind(FileNotFoundError("x")) is None
    assert retry.transient_kind(ValueError("bad")) is None
    delays = [retry.RetryPolicy(base_s=0.2, cap_s=1.0).delay(i, __import__("random").Random(0)) for i in range(8)]
    assert all(0 <= d <= min(1.0, 0.2 * 2 ** i) for i, d in enumerate(delays))


def test_environment_gives_the_endpoint_and_cli_options_override(s3, monkeypatch):
    assert options_for(s3.url("x"))["endpoint_url"] == s3.endpoint
    assert parse_option_args(["a.b=1", "anon=false", "endpoint_url=http://h:9"]) == \
        {"a": {"b": 1}, "anon": False, "endpoint_url": "http://h:9"}
    with pytest.raises(storage.StorageError, match="KEY=VALUE"):
        parse_option_args(["novalue"])


def test_credentials_never_reach_a_message(s3):
    storage.register("s3://private-bucket", {"secret": "opt-secret-value-123", "endpoint_url": s3.endpoint})
    e = storage.StorageError("failed with opt-secret-value-123 and " + TEST_SECRET + " at https://u:pw@h/x?sig=abc")
    assert "opt-secret-value-123" not in str(e) and TEST_SECRET not in str(e)
    assert "pw@" not in str(e) and "sig=abc" not in str(e)
    with pytest.raises(storage.StorageError, match="credentials in a URL are refused"):
        storage.check_url("s3://KEY:SECRET@bucket/set")


def test_metadata_is_fetched_once_per_version(s3):
    url = put(s3, "t/meta/manifest.json", b'{"v": 1}')
    gets = lambda: s3.proxy.requests  # noqa: E731
    p1 = storage.local_copy(url)
    n1 = gets()
    p2 = storage.local_copy(url)
    assert p1 == p2 and p1.read_bytes() == b'{"v": 1}'
    assert gets() - n1 == 1  # only the HEAD that checks the ETag
    put(s3, "t/meta/manifest.json", b'{"v": 2}')
    p3 = storage.local_copy(url)
    assert p3 != p1 and p3.read_bytes() == b'{"v": 2}' and not p1.exists()


def _ensure_in_child(args):
    url, root, limit, env = args
    os.environ.update(env)
    return str(ShardCache(root, limit).ensure(url, 300_000))


def test_shard_cache_fetches_once_across_processes_and_respects_its_limit(s3, tmp_path):
    shards = [put(s3, f"t/cache/s{i}.tar", bytes([i]) * 300_000) for i in range(6)]
    root = tmp_path / "shards"
    limit = 1_000_000  # three shards
    with mp.get_context("spawn").Pool(3) as pool:
        before = s3.proxy.body_bytes
        paths = pool.map(_ensure_in_child, [(shards[0], root, limit, dict(os.environ))] * 3)
    assert len(set(paths)) == 1
    # three processes, one download; without a manifest's sha256 each names the version by the object's ETag,
    # which fs.info reads with a one-byte ranged GET
    assert s3.proxy.body_bytes - before == 300_000 + 3
    cache = ShardCache(root, limit)
    for i, u in enumerate(shards):
        p = cache.ensure(u, 300_000)
        assert p.read_bytes()[:1] == bytes([i])
        assert cache.used_bytes() <= limit
    assert not cache.path_for(shards[0], f"etag:{fs.info(shards[0])['etag']}").exists()  # least recently used first
    with pytest.raises(storage.StorageError, match="does not fit"):
        ShardCache(root, 100_000).ensure(shards[1], 300_000)
    assert parse_bytes("1.5K") == 1536 and parse_bytes("2G") == 2 << 30


def test_shard_cache_keeps_versions_apart_and_refuses_content_other_than_the_manifests(s3, tmp_path):
    url = put(s3, "t/versions/s.tar", b"a" * 1000)
    cache = ShardCache(tmp_path / "shards", 1 << 20)
    sha_a = hashlib.sha256(b"a" * 1000).hexdigest()
    assert cache.ensure(url, 1000, sha_a).read_bytes() == b"a" * 1000
    assert cache.ensure(url, 1000).read_bytes() == b"a" * 1000  # by the current ETag
    put(s3, "t/versions/s.tar", b"b" * 1000)  # replaced under the same URL, same size
    assert cache.ensure(url, 1000).read_bytes() == b"b" * 1000  # a new ETag: fetched anew
    sha_b = hashlib.sha256(b"b" * 1000).hexdigest()
    assert cache.ensure(url, 1000, sha_b).read_bytes() == b"b" * 1000  # the new manifest's shard: fetched anew
    assert cache.ensure(url, 1000, sha_a).read_bytes() == b"a" * 1000  # the old manifest's: its own copy
    other = ShardCache(tmp_path / "other", 1 << 20)  # where no copy of the old version is left
    with pytest.raises(ObjectChanged, match="replaced or changed after the manifest was read"):
        other.ensure(url, 1000, sha_a)
    assert [p for p in (tmp_path / "other").iterdir() if not p.name.endswith(".lock")] == []  # nothing kept


def test_prefetcher_overlaps_latency_and_returns_bytes_in_plan_order(s3):
    data = os.urandom(64 * 1000)
    url = put(s3, "t/pf.bin", data)
    refs = [(url, (i * 7919) % 64 * 1000, 1000) for i in range(48)]
    s3.proxy.latency_s = 0.05
    s3.proxy.max_inflight = 0
    try:
        r = RemoteReader(ReadOptions(concurrency=16))
        r.prefetch(refs, restart=True)
        got = [r.read(*ref) for ref in refs]
    finally:
        s3.proxy.latency_s = 0.0
    assert got == [data[o:o + n] for _, o, n in refs]
    assert 4 <= s3.proxy.max_inflight <= 16  # the GETs overlapped, and no more than the configured number


def test_http_sets_are_read_only_and_support_ranges(tmp_path):
    (tmp_path / "www").mkdir()
    blob = os.urandom(10_000)
    (tmp_path / "www" / "a.bin").write_bytes(blob)
    srv = RangeHTTPServer(tmp_path / "www").start()
    try:
        url = f"{srv.url}/a.bin"
        assert fs.read_range(url, 100, 200) == blob[100:300]
        assert srv.body_bytes == 200
        assert storage.size_of(url) == 10_000
        with pytest.raises(storage.ObjectNotFound):
            fs.read_range(f"{srv.url}/missing.bin", 0, 1)
        with pytest.raises(storage.ReadOnlyLocation):
            fs.put_bytes(url, b"no")
    finally:
        srv.stop()


def test_read_options_are_checked_up_front():
    assert ReadOptions.coerce({"mode": "cached", "cache_bytes": "2G"}).cache_bytes == 2 << 30
    with pytest.raises(storage.StorageError, match="mode must be one of"):
        ReadOptions.coerce("bogus")
    with pytest.raises(storage.StorageError, match="unknown keys"):
        ReadOptions.coerce({"mdoe": "cached"})
