"""``gs://`` and ``az://`` end to end, against Google Cloud Storage's and Azure Blob Storage's emulators
(``gcp-storage-emulator`` and Azurite, in child processes): convert, verify, read, stats, stream in both read
modes, and ``--overwrite``'s server-side swap, each compared with the same set converted locally. The storage
layer is the same fsspec code as for S3 (gcsfs, adlfs); what differs per store is what these tests check."""
from __future__ import annotations

import hashlib
import json
import shutil
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from _remote_servers import AZURITE, EmulatorProcess, copy_with_a_flipped_byte, environment

from defm_data.cli import app
from defm_data.convert.engine import ConvertSpec, convert
from defm_data.sets.reader import iter_samples
from defm_data.sets.stats import compute_stats
from defm_data.storage import fs as rfs
from defm_data.storage import retry
from defm_data.stream import MixtureStream

pytestmark = pytest.mark.timeout(300)
runner = CliRunner()
BUCKET = "sets"


def _available(kind: str) -> str | None:
    """Why the emulator of ``kind`` cannot run here (None: it can)."""
    if kind == "gs":
        if shutil.which("gcp-storage-emulator", path=str(Path(sys.executable).parent)) is None:
            return "gcp-storage-emulator is not installed (make install)"
        try:
            import gcsfs  # noqa: F401
        except ImportError:
            return "gcsfs is not installed (make install)"
        return None
    if not AZURITE.exists():
        return f"Azurite is not installed at {AZURITE} (make install, which needs npm)"
    try:
        import adlfs  # noqa: F401
    except ImportError:
        return "adlfs is not installed (make install)"
    return None


class Store:
    def __init__(self, kind: str, emulator: EmulatorProcess):
        self.kind, self.emulator = kind, emulator

    def url(self, *parts: str) -> str:
        return "/".join([f"{self.kind}://{BUCKET}", *parts])


@pytest.fixture(scope="module", params=["gs", "az"])
def store(request, tmp_path_factory):
    why = _available(request.param)
    if why:
        pytest.skip(why)
    emulator = EmulatorProcess(request.param).start()
    work = tmp_path_factory.mktemp(f"{request.param}-work")
    env = {**emulator.env, "DEFM_STAGING": str(work / "staging"), "DEFM_SHARD_CACHE": str(work / "shard-cache"),
           "DEFM_STREAM_CACHE": str(work / "stream-index"), "DEFM_REMOTE_CACHE": str(work / "remote-cache")}
    try:
        with environment(env):
            emulator.make_bucket(BUCKET)
            yield Store(request.param, emulator)
    finally:
        emulator.stop()


@pytest.fixture(autouse=True)
def _fast_retries(monkeypatch):
    monkeypatch.setattr(retry, "DEFAULT_POLICY", retry.RetryPolicy(attempts=5, base_s=0.01, cap_s=0.05))


def spec(out, count=24, seed=3) -> ConvertSpec:
    return ConvertSpec(source="synthetic", root=None, out=str(out), samples_per_shard=8,
                       options={"count": count, "seed": seed, "width": 64, "height": 48})


def object_hashes(url: str) -> dict[str, str]:
    return {rel: hashlib.sha256(rfs.read_bytes(f"{url}/{rel}")).hexdigest() for rel in rfs.list_objects(url)}


def local_hashes(d: Path) -> dict[str, str]:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.rglob("*"))
            if p.is_file() and not p.name.startswith(".") and ".stats" not in p.parts}


def comparable(h: dict[str, str]) -> dict[str, str]:
    """Every object but the manifest, whose ``created`` time differs between any two runs."""
    return {k: v for k, v in h.items() if k != "manifest.json"}


def pairs(src, **kw) -> list[tuple[str, bytes]]:
    return [(s["key"], s["depth"].tobytes()) for s in MixtureStream(src, seed=5, index_cache=False, **kw)]


@pytest.fixture(scope="module")
def sets(store, tmp_path_factory):
    local = tmp_path_factory.mktemp(f"{store.kind}-local") / "synth"
    convert(spec(local), progress=False)
    url = store.url("synth")
    summary = convert(spec(url), progress=False)
    assert summary.finished and summary.num_samples == 24
    return local, url


def test_convert_gives_the_objects_of_a_local_run_and_verify_passes(store, sets):
    local, url = sets
    assert comparable(object_hashes(url)) == comparable(local_hashes(local))
    r = runner.invoke(app, ["verify", url])
    assert r.exit_code == 0 and "OK: 3 shards, 24 samples" in r.output, r.output
    r = runner.invoke(app, ["convert", "synthetic", "--out", url, "--count", "24"])
    assert r.exit_code == 2 and "already holds a finished set" in r.output, r.output


def test_samples_stats_and_both_stream_modes_equal_the_local_set(store, sets, tmp_path):
    local, url = sets
    assert [(s["key"], s["depth"].tobytes()) for s in iter_samples(url)] == \
        [(s["key"], s["depth"].tobytes()) for s in iter_samples(local)]
    a = compute_stats(url, tmp_path / "remote" / "stats.json", plot=False, progress=False, resume=False)
    b = compute_stats(local, tmp_path / "local" / "stats.json", plot=False, progress=False, resume=False)
    assert a["mean"] == b["mean"] and a["std"] == b["std"] and a["num_pixels"] == b["num_pixels"]
    want = pairs(str(local))
    assert pairs(url) == want
    assert pairs(url, remote={"mode": "cached", "cache_dir": str(tmp_path / "cache")}) == want


def test_verify_catches_a_changed_object(store, sets):
    local, url = sets
    bad = store.url("synth-bad")
    copy_with_a_flipped_byte(url, bad, "synthetic-000001-0000.tar")
    r = runner.invoke(app, ["verify", bad])
    assert r.exit_code == 1 and "synthetic-000001-0000.tar: sha256" in r.output, r.output


def test_overwrite_swaps_the_new_set_in_with_server_side_copies(store, sets, tmp_path):
    local, url = sets
    target = store.url("replaced")
    convert(spec(target), progress=False)
    rfs.put_bytes(f"{target}/notes.txt", b"the user's own notes")
    fresh = tmp_path / "fresh"
    convert(spec(fresh, count=40, seed=9), progress=False)
    summary = convert(spec(target, count=40, seed=9), overwrite=True, progress=False)
    assert summary.finished and summary.num_samples == 40
    after = object_hashes(target)
    assert after.pop("notes.txt") == hashlib.sha256(b"the user's own notes").hexdigest()
    assert comparable(after) == comparable(local_hashes(fresh))  # nothing of the old set or of the staging left
    assert json.loads(rfs.read_bytes(f"{target}/manifest.json"))["num_samples"] == 40
    assert runner.invoke(app, ["verify", target]).exit_code == 0


def test_shard_reads_and_writes_the_store(store, sets):
    local, url = sets
    out = store.url("resharded")
    r = runner.invoke(app, ["shard", url, "--out", out, "--samples-per-shard", "12"])
    assert r.exit_code == 0, r.output
    assert sorted(k for k, _ in pairs(out)) == sorted(k for k, _ in pairs(str(local)))
    assert runner.invoke(app, ["verify", out]).exit_code == 0
