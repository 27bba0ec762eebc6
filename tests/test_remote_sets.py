"""Sets on S3 (moto's server behind a fault-injecting proxy) and on a read-only HTTP server, end to end:
convert → s3, verify/inspect/stats/preview/shard from s3, stream equality s3 vs local in both read modes, resume
in a new process, kill -9 mid-upload, --part i/N into one prefix, injected 503s, the cache limit, and no
credential in any file a run writes."""
from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from _remote_servers import (TEST_KEY_ID, TEST_SECRET, RangeHTTPServer, copy_with_a_flipped_byte, environment,
                             files_containing, s3_fixture)

from defm_data.cli import app
from defm_data.convert.engine import ConvertSpec, convert
from defm_data.sets.reader import iter_samples
from defm_data.storage import fs as rfs
from defm_data.storage import retry
from defm_data.stream import MixtureStream

pytestmark = pytest.mark.timeout(300)
REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()

s3 = pytest.fixture(scope="module")(s3_fixture)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """Every cache and staging folder of the run lives here (so the credential scan sees all of them)."""
    root = tmp_path_factory.mktemp("remote-work")
    env = {"DEFM_STAGING": str(root / "staging"), "DEFM_REMOTE_CACHE": str(root / "remote-cache"),
           "DEFM_SHARD_CACHE": str(root / "shard-cache"), "DEFM_STREAM_CACHE": str(root / "stream-index")}
    with environment(env):
        yield root


@pytest.fixture(autouse=True)
def _fast_retries(monkeypatch):
    monkeypatch.setattr(retry, "DEFAULT_POLICY", retry.RetryPolicy(attempts=5, base_s=0.01, cap_s=0.05))


def spec(out, count=40, per_shard=8) -> ConvertSpec:
    return ConvertSpec(source="synthetic", root=None, out=str(out), samples_per_shard=per_shard,
                       options={"count": count, "seed": 3, "width": 64, "height": 48})


def object_hashes(url: str) -> dict[str, str]:
    out = {}
    for rel in rfs.list_objects(url):
        out[rel] = hashlib.sha256(rfs.read_bytes(f"{url}/{rel}")).hexdigest()
    return out


def local_hashes(d: Path) -> dict[str, str]:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.rglob("*"))
            if p.is_file() and not p.name.startswith(".") and ".stats" not in p.parts}


def comparable(h: dict[str, str]) -> dict[str, str]:
    """Every object but the manifest, whose ``created`` time differs between any two runs."""
    return {k: v for k, v in h.items() if k != "manifest.json"}


def manifest_without_time(raw: bytes) -> dict:
    m = json.loads(raw)
    m.pop("created")
    return m


@pytest.fixture(scope="module")
def sets(s3, work):
    """The same synthetic set converted locally and to s3://sets/synth."""
    local = work / "local-synth"
    convert(spec(local), progress=False)
    url = s3.url("synth")
    summary = convert(spec(url), progress=False)
    assert summary.finished and summary.num_samples == 40
    return local, url


def test_convert_to_s3_gives_the_same_objects_as_a_local_run(sets):
    local, url = sets
    remote = object_hashes(url)
    assert comparable(remote) == comparable(local_hashes(local))
    assert manifest_without_time(rfs.read_bytes(f"{url}/manifest.json")) == \
        manifest_without_time((local / "manifest.json").read_bytes())
    with pytest.raises(Exception, match="already holds a finished set"):
        convert(spec(url), progress=False)


def test_verify_inspect_stats_preview_and_iter_samples_read_s3(sets, tmp_path):
    local, url = sets
    r = runner.invoke(app, ["verify", url])
    assert r.exit_code == 0, r.output
    assert "OK: 5 shards, 40 samples" in r.output
    r = runner.invoke(app, ["inspect", url])
    assert r.exit_code == 0 and "40 in 5 shards" in r.output, r.output
    r = runner.invoke(app, ["preview", url, "--out", str(tmp_path / "p.png"), "--n", "4"])
    assert r.exit_code == 0 and (tmp_path / "p.png").stat().st_size > 0, r.output
    r = runner.invoke(app, ["stats", url, "--out", str(tmp_path / "s3" / "stats.json"), "--no-plot", "--no-progress"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["stats", str(local), "--out", str(tmp_path / "loc" / "stats.json"), "--no-plot",
                            "--no-progress"])
    assert r.exit_code == 0, r.output
    a, b = (json.loads((tmp_path / d / "stats.json").read_text()) for d in ("s3", "loc"))
    assert a["mean"] == b["mean"] and a["std"] == b["std"] and a["num_pixels"] == b["num_pixels"]
    got = [(s["key"], s["depth"].tobytes()) for s in iter_samples(url)]
    want = [(s["key"], s["depth"].tobytes()) for s in iter_samples(local)]
    assert got == want and len(got) == 40


def test_report_and_view_read_s3(sets, tmp_path):
    """The report of a set on S3 has the local set's numbers and pictures; the recording has its frames."""
    from defm_data.report.build import build_report
    from defm_data.report.gather import gather

    local, url = sets
    got, want = gather(url, choose=8).sources[0], gather(str(local), choose=8).sources[0]
    assert got.quantiles == want.quantiles and got.resolutions == want.resolutions
    assert [r.key for r in got.chosen] == [r.key for r in want.chosen]
    s = build_report(url, tmp_path / "r.html", samples=8, progress=False)
    assert s.samples == 40 and s.grid == 8 and s.undecodable == 0 and s.unreadable_records == 0
    html = (tmp_path / "r.html").read_text()
    assert html.count("<figure data-key=") == 8 and TEST_SECRET not in html and TEST_KEY_ID not in html
    r = runner.invoke(app, ["view", url, "--out", str(tmp_path / "s.rrd"), "--limit", "5", "--no-progress"])
    assert r.exit_code == 0 and "5 frames" in r.output, r.output


def test_stats_workers_forked_after_s3_reads_equal_one_process(sets, tmp_path, monkeypatch):
    """Forked workers inherit this process's S3 clients and event loop; each must open its own."""
    from defm_data.sets import stats

    local, url = sets
    one = stats.compute_stats(url, tmp_path / "one.json", plot=False, progress=False, resume=False)
    monkeypatch.setattr(stats, "MIN_FRAMES_PER_PROCESS", 1)  # five shards of 8 frames: two processes anyway
    assert stats.processes_for(2, 40, 5) == min(2, stats.usable_cpus())
    two = stats.compute_stats(url, tmp_path / "two.json", workers=2, plot=False, progress=False, resume=False)
    assert two["mean"] == one["mean"] and two["std"] == one["std"] and two["num_samples"] == 40
    assert two["shards"]["computed"] == 5


def test_verify_catches_a_changed_object_on_s3(s3, sets):
    local, url = sets
    bad = s3.url("synth-bad")
    copy_with_a_flipped_byte(url, bad, "synthetic-000001-0000.tar")
    r = runner.invoke(app, ["verify", bad])
    assert r.exit_code == 1 and "synthetic-000001-0000.tar: sha256" in r.output, r.output


def _stream_pairs(src, **kw):
    st = MixtureStream(src, seed=5, index_cache=False, **kw)
    return [(s["key"], s["depth"].tobytes()) for s in st], st


@pytest.mark.parametrize("mode", ["ranged", "cached"])
def test_stream_over_s3_equals_the_local_stream(sets, mode, work):
    local, url = sets
    want, _ = _stream_pairs(str(local))
    got, st = _stream_pairs(url, remote={"mode": mode, "cache_dir": str(work / f"cache-{mode}")})
    assert got == want
    assert all(v == 0 for k, v in st.errors.items())


def test_cached_stream_after_overwrite_reads_the_new_set_not_the_cached_old_one(s3, work, set_b):
    """The shard cache keeps copies by the manifest's sha256: a set replaced under the same URLs (same shard names,
    other bytes) is fetched anew, and streams exactly as the new set does locally."""
    target = s3.url("cached-then-replaced")
    convert(spec(target), progress=False)
    cache = {"mode": "cached", "cache_dir": str(work / "cache-replaced")}
    old, _ = _stream_pairs(target, remote=cache)
    convert(spec_b(target), overwrite=True, progress=False)
    local_b = work / "local-b"
    convert(spec_b(local_b), progress=False)
    want, _ = _stream_pairs(str(local_b))
    got, st = _stream_pairs(target, remote=cache)
    assert got == want and got != old
    assert all(v == 0 for v in st.errors.values())


def test_a_shard_replaced_after_the_manifest_was_read_is_refused_not_served(sets, s3, work):
    """A cached stream that loaded a manifest, then finds other bytes under a shard's URL, counts the shard as
    unreadable (and substitutes) instead of serving content its index does not describe."""
    local, url = sets
    target = s3.url("replaced-under-a-stream")
    for rel in rfs.list_objects(url):
        rfs.put_bytes(f"{target}/{rel}", rfs.read_bytes(f"{url}/{rel}"))
    st = MixtureStream(target, seed=5, index_cache=False,
                       remote={"mode": "cached", "cache_dir": str(work / "cache-under-a-stream")})
    first = sorted(k for k in rfs.list_objects(target) if k.endswith(".tar"))[0]
    data = bytearray(rfs.read_bytes(f"{target}/{first}"))
    data[-2000] ^= 0xFF  # same size, other content
    rfs.put_bytes(f"{target}/{first}", bytes(data))
    n = sum(1 for _ in st)
    assert n == 40 and st.errors["unreadable_shard"] >= 1


def test_stream_over_s3_with_dataloader_workers_equals_local(sets):
    local, url = sets
    want, _ = _stream_pairs(str(local))
    st = MixtureStream(url, seed=5, index_cache=False)
    keys = [k for b in st.loader(batch_size=4, num_workers=2, collate_fn=lambda b: [s["key"] for s in b]) for k in b]
    assert keys == [k for k, _ in want]


RESUME_SCRIPT = r"""
import json, sys
from defm_data.stream import MixtureStream
url, n, state = sys.argv[1], int(sys.argv[2]), sys.argv[3]
st = MixtureStream(url, seed=5)
if state != "-":
    st.load_state_dict(json.loads(state))
keys = []
for s in st:
    keys.append(s["key"])
    if len(keys) == n:
        break
print(json.dumps({"keys": keys, "state": st.state_dict()}))
"""


def test_resume_from_s3_in_a_new_process(sets, s3):
    local, url = sets
    env = {**os.environ, "PYTHONPATH": str(REPO)}

    def run(n, state):
        out = subprocess.run([sys.executable, "-c", RESUME_SCRIPT, url, str(n), state], env=env, check=True,
                             capture_output=True, text=True, timeout=120).stdout
        return json.loads(out.strip().splitlines()[-1])

    first = run(13, "-")
    second = run(1000, json.dumps(first["state"]))
    want = [k for k, _ in _stream_pairs(str(local))[0]]
    assert first["keys"] + second["keys"] == want
    assert TEST_SECRET not in json.dumps(first["state"])


def test_injected_503s_are_retried_and_counted_in_stream_errors(sets, s3):
    local, url = sets
    want, _ = _stream_pairs(str(local))
    st = MixtureStream(url, seed=5, index_cache=False)  # index fetched before the faults start
    seen: dict[tuple[str, str], int] = {}
    lock = threading.Lock()

    def first_try_of_every_third_ranged_get(method, path, headers):
        # per distinct request, not per attempt: concurrent readers in lock-step could otherwise meet the failing
        # turn on every retry of one request, whatever the retry budget
        if method == "GET" and path.split("?")[0].endswith(".tar") and "Range" in headers:
            with lock:
                key = (path.split("?")[0], headers["Range"])
                if key in seen:
                    return False
                seen[key] = len(seen)
                return seen[key] % 3 == 0
        return False

    s3.proxy.fail = first_try_of_every_third_ranged_get
    before = s3.proxy.injected
    try:
        got = [(s["key"], s["depth"].tobytes()) for s in st]
    finally:
        s3.proxy.fail = None
    injected = s3.proxy.injected - before
    assert got == want
    assert injected >= 10
    assert st.errors["retried"] == injected
    assert st.errors["substituted"] == 0 and st.state_dict()["errors"]["retried"] == injected


def test_cache_limit_is_respected_while_streaming(sets, work):
    local, url = sets
    shard_bytes = max(rfs.list_objects(url)[f] for f in rfs.list_objects(url) if f.endswith(".tar"))
    limit = 2 * shard_bytes + 1000
    cache_dir = work / "cache-limit"
    peak = {"v": 0}
    stop = threading.Event()

    def watch():
        while not stop.is_set():
            sizes = {}  # by inode: a scan that meets a rename (.partial → shard) sees one file under both names
            try:
                for e in os.scandir(cache_dir):
                    if not e.name.endswith(".lock"):
                        try:
                            st = e.stat()
                        except FileNotFoundError:
                            continue
                        sizes[st.st_ino] = st.st_size
            except FileNotFoundError:
                pass
            used = sum(sizes.values())
            peak["v"] = max(peak["v"], used)
            time.sleep(0.001)

    t = threading.Thread(target=watch)
    t.start()
    try:
        got, st = _stream_pairs(url, shuffle_buffer=8, remote={"mode": "cached", "cache_dir": str(cache_dir),
                                                                 "cache_bytes": limit})
    finally:
        stop.set()
        t.join()
    want, _ = _stream_pairs(str(local), shuffle_buffer=8)
    assert got == want
    assert 0 < peak["v"] <= limit + shard_bytes


KILL_SCRIPT = r"""
import sys
from defm_data.convert.engine import ConvertSpec, convert
convert(ConvertSpec(source="synthetic", root=None, out=sys.argv[1], samples_per_shard=8,
                    options={"count": 40, "seed": 3, "width": 64, "height": 48}), progress=False)
"""


def test_kill_9_during_upload_then_rerun_gives_the_same_objects(sets, s3, work):
    local, url = sets
    target = s3.url("killed")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    s3.proxy.latency_s = 0.08  # slow uploads, so the kill lands between a unit's shards and its record
    try:
        proc = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, target], env=env)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 120:
            names = rfs.list_objects(target) if proc.poll() is None else {}
            if any(n.endswith(".tar") for n in names) and "units/unit-000002.json" not in names:
                if "units/unit-000000.json" in names:
                    break
            if proc.poll() is not None:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the conversion finished before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        s3.proxy.latency_s = 0.0
    partial = rfs.list_objects(target)
    assert "manifest.json" not in partial and "units/unit-000004.json" not in partial
    summary = convert(spec(target), progress=False)
    assert summary.finished and summary.units_done_before >= 1
    assert comparable(object_hashes(target)) == comparable(object_hashes(url)) == comparable(local_hashes(local))


def test_parts_from_two_machines_into_one_prefix(sets, s3, work, monkeypatch):
    local, url = sets
    target = s3.url("parts")
    monkeypatch.setenv("DEFM_STAGING", str(work / "machine-a"))
    a = convert(spec(target), part="0/2", progress=False)
    assert not a.finished and "manifest.json" not in rfs.list_objects(target)
    monkeypatch.setenv("DEFM_STAGING", str(work / "machine-b"))
    b = convert(spec(target), part="1/2", progress=False)
    assert b.finished
    assert comparable(object_hashes(target)) == comparable(local_hashes(local))
    r = runner.invoke(app, ["verify", target])
    assert r.exit_code == 0, r.output


def test_shard_from_s3_to_s3_and_overwrite(sets, s3):
    local, url = sets
    out, val = s3.url("resharded"), s3.url("resharded-val")
    r = runner.invoke(app, ["shard", url, "--out", out, "--samples-per-shard", "16", "--val-fraction", "0.25",
                            "--val-out", val])
    assert r.exit_code == 0, r.output
    assert {k for k, _ in _stream_pairs(out)[0]} | {k for k, _ in _stream_pairs(val)[0]} == \
        {k for k, _ in _stream_pairs(str(local))[0]}
    r = runner.invoke(app, ["shard", url, "--out", out])
    assert r.exit_code == 2 and "already holds a finished set" in r.output
    first = object_hashes(out)
    r = runner.invoke(app, ["shard", url, "--out", out, "--overwrite", "--samples-per-shard", "8"])
    assert r.exit_code == 0, r.output
    assert runner.invoke(app, ["verify", out]).exit_code == 0
    after = object_hashes(out)
    assert not any(k.startswith(".defm-staging/") for k in after)
    assert {k for k in first if k.endswith(".tar")}.isdisjoint(after) or after != first  # the new packing replaced it
    assert len([k for k in after if k.endswith(".tar")]) == 5  # 40 samples, 8 a shard: no shard of the old set left


def _users_prefix(s3, name: str) -> tuple[str, dict[str, str]]:
    """A prefix holding only the user's own objects, one named like a shard the conversion writes."""
    target = s3.url(name)
    rfs.put_bytes(f"{target}/holiday.jpg", b"the user's photo")
    rfs.put_bytes(f"{target}/synthetic-000000-0000.tar", b"the user's archive, named like a shard")
    rfs.put_bytes(f"{target}/manifest.json", b'{"what": "the user\'s own manifest, not a set"}')
    return target, object_hashes(target)


@pytest.mark.parametrize("overwrite", [False, True])
def test_convert_and_shard_refuse_a_prefix_of_the_users_own_objects(sets, s3, overwrite):
    """The local rule: a non-empty output that is not a defm-data set is refused, with or without --overwrite,
    and every object in it stays byte-identical."""
    local, url = sets
    target, before = _users_prefix(s3, f"users-own-{overwrite}")
    flag = ["--overwrite"] if overwrite else []
    r = runner.invoke(app, ["convert", "synthetic", "--out", target, "--count", "8", "--no-progress", *flag])
    assert r.exit_code == 2, r.output
    assert "not empty and not a defm-data set (3 objects: holiday.jpg, manifest.json" in r.output, r.output
    r = runner.invoke(app, ["shard", url, "--out", target, *flag])
    assert r.exit_code == 2 and "not empty and not a defm-data set" in r.output, r.output
    with pytest.raises(Exception, match="not a defm-data set"):
        convert(spec(target), overwrite=overwrite, progress=False)
    assert object_hashes(target) == before


def _replaced_set(s3, name: str, work) -> tuple[str, dict[str, str]]:
    """Set A (the ``sets`` spec) at ``name``, beside an object of the user's; returns the URL and its objects."""
    target = s3.url(name)
    convert(spec(target), progress=False)
    rfs.put_bytes(f"{target}/notes.txt", b"the user's own notes")
    return target, object_hashes(target)


def spec_b(out):
    """Set B: other frames, more units than set A (so some of its names are new)."""
    return ConvertSpec(source="synthetic", root=None, out=str(out), samples_per_shard=8,
                       options={"count": 56, "seed": 9, "width": 64, "height": 48})


@pytest.fixture(scope="module")
def set_b(s3, work):
    url = s3.url("synth-b")
    convert(spec_b(url), progress=False)
    return url


def test_overwrite_that_fails_leaves_the_old_set_readable_and_a_rerun_finishes(s3, work, set_b):
    target, before = _replaced_set(s3, "replaced-fails", work)
    s3.proxy.fail = lambda method, path, headers: method == "PUT" and "/.defm-staging/units/unit-000003" in path
    try:
        with pytest.raises(Exception, match="unit-000003"):
            convert(spec_b(target), overwrite=True, progress=False)
    finally:
        s3.proxy.fail = None
    now = object_hashes(target)
    assert {k: v for k, v in now.items() if not k.startswith(".defm-staging/")} == before
    assert "units/unit-000002.json" in {k[len(".defm-staging/"):] for k in now}  # the new set's finished units
    assert runner.invoke(app, ["verify", target]).exit_code == 0
    assert len(list(iter_samples(target))) == 40

    summary = convert(spec_b(target), overwrite=True, progress=False)
    assert summary.finished and summary.units_done_before >= 3 and summary.num_samples == 56  # unit 3 from staging
    after = object_hashes(target)
    assert after.pop("notes.txt") == before["notes.txt"]
    assert comparable(after) == comparable(object_hashes(set_b))  # nothing of set A or of the staging is left
    assert runner.invoke(app, ["verify", target]).exit_code == 0


def copies_failing_after(n: int):
    """A FaultProxy rule: server-side copies (S3 PUTs with ``x-amz-copy-source``) fail for good after ``n``
    distinct objects were copied, as a store that stops answering in the middle of a swap."""
    copies: set[str] = set()

    def fail(method, path, headers):
        if method == "PUT" and any(k.lower() == "x-amz-copy-source" for k in headers):
            copies.add(path)
            return len(copies) > n
        return False

    return fail


def test_a_swap_cut_short_is_finished_by_the_next_run(s3, work, set_b):
    target, before = _replaced_set(s3, "replaced-swap", work)
    s3.proxy.fail = copies_failing_after(3)
    try:
        with pytest.raises(Exception, match="rerun the command"):
            convert(spec_b(target), overwrite=True, progress=False)
    finally:
        s3.proxy.fail = None
    names = rfs.list_objects(target)
    assert "manifest.json" not in names  # readers find no set, never a mix of the two
    assert "notes.txt" in names and ".defm-staging/swap.json" in names and ".defm-staging/manifest.json" in names
    with pytest.raises(Exception, match="manifest"):
        list(iter_samples(target))

    # any writer to the prefix finishes the swap first; the same command then has nothing left to convert
    summary = convert(spec_b(target), overwrite=True, progress=False)
    assert summary.finished and summary.units_run == 0
    after = object_hashes(target)
    assert after.pop("notes.txt") == before["notes.txt"]
    assert comparable(after) == comparable(object_hashes(set_b))


def test_overwrite_refuses_to_replace_an_object_that_is_not_the_old_sets(s3, work):
    target, before = _replaced_set(s3, "replaced-clash", work)
    rfs.put_bytes(f"{target}/synthetic-000006-0000.tar", b"someone else's file, named like a shard of set B")
    with pytest.raises(Exception, match="not an object of the old set"):
        convert(spec_b(target), overwrite=True, progress=False)
    now = {k: v for k, v in object_hashes(target).items() if not k.startswith(".defm-staging/")}
    assert now.pop("synthetic-000006-0000.tar") and now == before
    assert runner.invoke(app, ["verify", target]).exit_code == 0


def test_shard_overwrite_whose_swap_is_cut_short_is_finished_by_the_next_shard(sets, s3):
    local, url = sets
    out = s3.url("reshard-swap")
    assert runner.invoke(app, ["shard", url, "--out", out, "--samples-per-shard", "16"]).exit_code == 0
    s3.proxy.fail = copies_failing_after(2)
    try:
        r = runner.invoke(app, ["shard", url, "--out", out, "--samples-per-shard", "8", "--overwrite"])
    finally:
        s3.proxy.fail = None
    assert r.exit_code != 0 and "copy failed" in r.output, r.output
    assert "manifest.json" not in rfs.list_objects(out)
    r = runner.invoke(app, ["shard", url, "--out", out, "--samples-per-shard", "8", "--overwrite"])
    assert r.exit_code == 0, r.output
    names = rfs.list_objects(out)
    assert not any(k.startswith(".defm-staging/") for k in names)
    assert len([k for k in names if k.endswith(".tar")]) == 5
    assert runner.invoke(app, ["verify", out]).exit_code == 0


def test_owned_objects_are_what_the_sets_own_records_name(s3):
    from defm_data.format.remote_outdir import owned_objects, set_listing

    url = s3.url("owned")
    plan = {"spec": {"source": "synthetic"}, "num_units": 3}
    objects = {
        ".plan/plan.json": json.dumps(plan).encode(),
        "units/unit-000000.json": json.dumps({"shards": [{"path": "synthetic-000000-0000.tar"}]}).encode(),
        "units/unit-000000.parquet": b"rows",
        "synthetic-000000-0000.tar": b"a committed shard",
        "synthetic-000002-0001.tar": b"a shard of a unit that crashed before its record",
        "synthetic-000003-0000.tar": b"not a unit of this plan",
        "other-000000-0000.tar": b"another source's name",
        "units/notes.json": b"{}",
        "notes.txt": b"the user's",
        ".defm-staging/manifest.json": b"{}",
    }
    for rel, data in objects.items():
        rfs.put_bytes(f"{url}/{rel}", data)
    assert owned_objects(url, set_listing(url)) == [
        ".plan/plan.json", "synthetic-000000-0000.tar", "synthetic-000002-0001.tar", "units/unit-000000.json",
        "units/unit-000000.parquet"]


def test_a_swap_record_this_tool_did_not_write_is_refused_and_nothing_is_touched(s3, work):
    target, before = _replaced_set(s3, "replaced-forged", work)
    rfs.put_bytes(f"{target}/.defm-staging/swap.json", json.dumps({"old": ["../other/x"], "new": []}).encode())
    with pytest.raises(Exception, match="not a swap record this tool wrote"):
        convert(spec_b(target), overwrite=True, progress=False)
    now = {k: v for k, v in object_hashes(target).items() if not k.startswith(".defm-staging/")}
    assert now == before


def test_overwrite_with_part_is_refused_on_object_storage(s3, work):
    target, before = _replaced_set(s3, "replaced-part", work)
    with pytest.raises(Exception, match="cannot be combined with --part"):
        convert(spec_b(target), overwrite=True, part="0/2", progress=False)
    assert object_hashes(target) == before


def test_mixture_yaml_with_s3_paths_and_storage_options(sets, s3, tmp_path):
    local, url = sets
    mix = tmp_path / "mix.yaml"
    mix.write_text(f"sources:\n  - {{name: a, path: {url}, weight: 1, storage_options: {{endpoint_url: "
                   f"'{s3.endpoint}'}}}}\n")
    got = [s["key"] for s in MixtureStream(str(mix), seed=5, index_cache=False)]
    assert got == [k for k, _ in _stream_pairs(str(local))[0]]
    r = runner.invoke(app, ["stream", str(mix), "--show", "2"])
    assert r.exit_code == 0 and "40 samples/epoch" in r.output, r.output


def test_http_sets_are_read_only_and_stream_like_local(sets, tmp_path):
    local, _ = sets
    srv = RangeHTTPServer(local.parent).start()
    try:
        url = f"{srv.url}/{local.name}"
        assert [s["key"] for s in iter_samples(url)] == [s["key"] for s in iter_samples(local)]
        got, _ = _stream_pairs(url)
        assert got == _stream_pairs(str(local))[0]
        r = runner.invoke(app, ["verify", url])
        assert r.exit_code == 0, r.output
        with pytest.raises(Exception, match="read-only"):
            convert(spec(f"{srv.url}/new"), progress=False)
    finally:
        srv.stop()


def test_no_credentials_in_any_file_the_runs_wrote(sets, s3, work, tmp_path):
    local, url = sets
    needles = [TEST_SECRET, TEST_KEY_ID]
    assert files_containing(work, needles) == []
    for bucket_url in (s3.url(""),):
        for rel in rfs.list_objects(bucket_url.rstrip("/")):
            data = rfs.read_bytes(f"{bucket_url.rstrip('/')}/{rel}")
            assert not any(n.encode() in data for n in needles), rel
    st = MixtureStream(url, seed=5, index_cache=False)
    assert not any(n in json.dumps(st.state_dict()) or n in repr(st) for n in needles)
    assert not any(n in " ".join(st.summary_lines()) for n in needles)


def test_storage_option_flag_replaces_the_environment(sets, s3, monkeypatch):
    local, url = sets
    from defm_data.storage import options

    monkeypatch.delenv("AWS_ENDPOINT_URL")
    monkeypatch.setattr(options, "_cli", {})
    monkeypatch.setenv(options.ENV_VAR, "")  # restored (removed) after the test
    r = runner.invoke(app, ["--storage-option", f"endpoint_url={s3.endpoint}", "inspect", url])
    assert r.exit_code == 0 and "40 in 5 shards" in r.output, r.output
    r = runner.invoke(app, ["--storage-option", "novalue", "inspect", url])
    assert r.exit_code != 0
