"""Every remote request ends by its deadline, not only by a per-socket timeout (storage/retry.py, storage/fs.py).

Real HTTP servers on 127.0.0.1, started here: one sends its headers and then one byte every 0.4 s (each byte well
inside any socket timeout, so only a deadline on the whole request stops it), one sends its headers and stalls.
The deadline is set to 1.5 s so the tests are quick; before it existed, the first server held a 1000-byte read for
400 s and the second cost the per-socket timeout (60 s) on each of 6 tries.
"""
from __future__ import annotations

import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from _remote_servers import s3_fixture
from defm_data.storage import StorageError, fs, retry

DEADLINE_S = 1.5
#: room for a loaded 2-core machine; the requests the deadline stops would otherwise take 60-400 s
MARGIN_S = 6.0


class SlowServer:
    """An HTTP/1.1 server whose every GET answers 200/206 headers for 1000 bytes, then ``drip`` (one byte every
    0.4 s) or ``stall`` (nothing); counts the requests it received."""

    def __init__(self, mode: str):
        self.requests = 0
        self._stop = threading.Event()
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *a):
                pass

            def do_GET(self):
                server.requests += 1
                self.send_response(206 if "Range" in self.headers else 200)
                self.send_header("Content-Length", "1000")
                self.send_header("Content-Range", "bytes 0-999/1000")
                self.end_headers()
                self.wfile.flush()
                try:
                    for _ in range(1000):
                        if server._stop.wait(0.4 if mode == "drip" else 3600):
                            return
                        self.wfile.write(b"x")
                        self.wfile.flush()
                except OSError:  # the client shut its socket at the deadline
                    pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/set/shard.tar"
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()

    def close(self) -> None:
        self._stop.set()
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture(params=["drip", "stall"])
def slow(request, monkeypatch):
    monkeypatch.setattr(retry, "DEFAULT_POLICY", retry.RetryPolicy(attempts=6, base_s=0.01, cap_s=0.05,
                                                                  deadline_s=DEADLINE_S, min_rate=1e9))
    server = SlowServer(request.param)
    yield server
    server.close()


def _timed(fn):
    t0 = time.monotonic()
    with pytest.raises(StorageError) as e:
        fn()
    return time.monotonic() - t0, str(e.value)


def test_a_direct_ranged_get_stops_at_the_deadline(slow):
    took, msg = _timed(lambda: fs.read_range(slow.url, 0, 1000))
    assert DEADLINE_S - 0.1 <= took < DEADLINE_S + MARGIN_S
    assert "past its 1.5 s deadline" in msg and "DEFM_STORAGE_DEADLINE" in msg and slow.url in msg
    assert slow.requests == 1  # the deadline covers the tries too: none after it


def test_an_sdk_read_stops_at_the_deadline(slow):
    took, msg = _timed(lambda: fs.read_bytes(slow.url))  # fsspec's HTTP filesystem (aiohttp), not the direct path
    assert DEADLINE_S - 0.1 <= took < DEADLINE_S + MARGIN_S
    assert "deadline" in msg and "FSTimeoutError" in msg


def test_a_stream_over_a_slow_object_gives_up_within_the_deadline_per_block(slow):
    stream = fs.RangeStream(slow.url, size=1000, block=1000)
    took, msg = _timed(lambda: stream.read(1000))
    assert took < DEADLINE_S + MARGIN_S and "deadline" in msg


s3 = pytest.fixture(scope="module")(s3_fixture)


@pytest.mark.parametrize("signed", ["1", "0"])
def test_s3_requests_held_by_the_store_stop_at_the_deadline(s3, monkeypatch, signed):
    """moto behind a proxy that holds every request 30 s before answering: the signed-URL GET, the SDK's ranged
    read (aiobotocore) and a listing each stop at the deadline."""
    monkeypatch.setenv("DEFM_SIGNED_READS", signed)
    url = s3.url(f"slow/{signed}.bin")
    fs.put_bytes(url, b"z" * 1000)
    monkeypatch.setattr(retry, "DEFAULT_POLICY", retry.RetryPolicy(attempts=6, base_s=0.01, cap_s=0.05,
                                                                  deadline_s=DEADLINE_S, min_rate=1e9))
    s3.proxy.latency_s = 30.0
    try:
        for call in (lambda: fs.read_range(url, 0, 100), lambda: fs.list_objects(s3.url("slow"))):
            took, msg = _timed(call)
            assert took < DEADLINE_S + MARGIN_S and "deadline" in msg
    finally:
        s3.proxy.latency_s = 0.0


def test_the_deadline_grows_with_the_bytes_moved_and_comes_from_the_environment(monkeypatch):
    monkeypatch.setenv("DEFM_STORAGE_DEADLINE", "30")
    monkeypatch.setenv("DEFM_STORAGE_MIN_RATE", "1000")
    p = retry.RetryPolicy.from_env()
    assert p.deadline_for(0) == 30 and p.deadline_for(8000) == 38
    monkeypatch.setenv("DEFM_STORAGE_DEADLINE", "soon")
    with pytest.raises(ValueError, match="DEFM_STORAGE_DEADLINE='soon': expected a number"):
        retry.RetryPolicy.from_env()
    monkeypatch.setenv("DEFM_STORAGE_DEADLINE", "nan")
    with pytest.raises(ValueError, match="must be at least"):
        retry.RetryPolicy.from_env()


def test_retries_stop_at_the_deadline_even_when_each_try_fails_fast():
    tries = []

    def flaky():
        tries.append(time.monotonic())
        time.sleep(0.05)
        raise ConnectionResetError("reset by peer")

    policy = retry.RetryPolicy(attempts=1000, base_s=0.01, cap_s=0.02, deadline_s=0.5)
    t0 = time.monotonic()
    with pytest.raises(retry.DeadlineExceeded):
        retry.call(flaky, policy=policy, stats=retry.RetryStats())
    assert time.monotonic() - t0 < 0.5 + MARGIN_S and 2 <= len(tries) < 1000
    assert retry.remaining() is None  # the deadline belongs to the call, not to the thread afterwards
