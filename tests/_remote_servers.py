"""Real servers for the remote-storage tests and benchmark, all on 127.0.0.1, all started and stopped by the caller.

* :func:`start_moto` — moto's S3 in server mode (``ThreadedMotoServer``, as s3fs's own tests use it), or in a
  child process (``subprocess=True``, so a benchmark's client does not share its interpreter).
* :class:`FaultProxy` — an HTTP/1.1 reverse proxy in front of it that can add a fixed latency to every request
  and answer chosen requests with ``503 SlowDown`` (what S3 says when throttling) instead of forwarding them.
* :class:`RangeHTTPServer` — a static file server with ``Range`` and ``ETag`` support, for read-only
  ``http(s)://`` sets.
* :class:`EmulatorProcess` — Google Cloud Storage's and Azure Blob Storage's emulators in child processes
  (``gcp-storage-emulator``, a Python package; Microsoft's Azurite, which ``make install`` puts in
  ``.venv/azurite`` with npm), for ``gs://`` and ``az://``.

Nothing here mocks defm-data: the code under test speaks real S3 and HTTP over sockets.
"""
from __future__ import annotations

import hashlib
import http.client
import os
import re
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Callable, Iterator

TEST_KEY_ID = "AKIDTESTKEY7Q2W9E4R"
TEST_SECRET = "s3cr3t-Do-Not-Leak-9f8e7d6c5b4a"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class MotoServer:
    def __init__(self, *, subprocess_mode: bool = False):
        self.subprocess_mode = subprocess_mode
        self._thread_server = None
        self._proc: subprocess.Popen | None = None
        self.port = 0

    def start(self) -> "MotoServer":
        if self.subprocess_mode:
            self.port = free_port()
            self._proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(self.port)],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            _wait_port(self.port)
        else:
            from moto.server import ThreadedMotoServer

            self._thread_server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
            self._thread_server.start()
            self.port = self._thread_server.get_host_and_port()[1]
        return self

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def stop(self) -> None:
        if self._thread_server is not None:
            self._thread_server.stop()
        if self._proc is not None:
            self._proc.terminate()
            self._proc.wait(10)


def start_moto(*, subprocess_mode: bool = False) -> MotoServer:
    return MotoServer(subprocess_mode=subprocess_mode).start()


def _wait_port(port: int, timeout: float = 30.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.05)
    raise RuntimeError(f"nothing listens on 127.0.0.1:{port} after {timeout} s")


SLOWDOWN = (b'<?xml version="1.0" encoding="UTF-8"?>\n<Error><Code>SlowDown</Code>'
            b'<Message>Please reduce your request rate.</Message></Error>')
_HOP = {"connection", "keep-alive", "proxy-connection", "transfer-encoding", "te", "trailer", "upgrade"}


class _LocalServer:
    """A threaded HTTP server on 127.0.0.1 (a free port), started and stopped by the caller."""

    def _serve(self, handler: type) -> None:
        self._server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
        self._server.daemon_threads = True
        self.port = self._server.server_address[1]
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self):
        self._thread.start()
        return self

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()


class FaultProxy(_LocalServer):
    """Forwards every request to ``upstream`` (host:port) after ``latency_s``; ``fail(req) -> bool`` answers a
    request with 503 SlowDown instead. Counts requests, failures injected, and body bytes sent back."""

    def __init__(self, upstream_port: int, *, latency_s: float = 0.0,
                 fail: Callable[[str, str, dict], bool] | None = None):
        self.upstream_port = upstream_port
        self.latency_s = latency_s
        self.fail = fail
        self.requests = 0
        self.injected = 0
        self.body_bytes = 0
        self.inflight = 0
        self.max_inflight = 0  # the most requests held at once (shows whether a client overlaps its requests)
        self._lock = threading.Lock()
        proxy = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"
            disable_nagle_algorithm = True  # else the tail of each body waits for a delayed ACK (40 ms)

            def log_message(self, *a):  # quiet
                pass

            def _upstream(self) -> http.client.HTTPConnection:
                c = getattr(self, "_conn", None)
                if c is None:
                    c = self._conn = http.client.HTTPConnection("127.0.0.1", proxy.upstream_port, timeout=60)
                return c

            def _handle(self) -> None:
                n = int(self.headers.get("Content-Length") or 0)
                body = self.rfile.read(n) if n else None
                headers = {k: v for k, v in self.headers.items() if k.lower() not in _HOP}
                with proxy._lock:
                    proxy.requests += 1
                    proxy.inflight += 1
                    proxy.max_inflight = max(proxy.max_inflight, proxy.inflight)
                try:
                    self._forward(body, headers)
                finally:
                    with proxy._lock:
                        proxy.inflight -= 1

            def _forward(self, body: bytes | None, headers: dict) -> None:
                if proxy.latency_s:
                    time.sleep(proxy.latency_s)
                if proxy.fail is not None and proxy.fail(self.command, self.path, headers):
                    with proxy._lock:
                        proxy.injected += 1
                    self.send_response(503, "Slow Down")
                    self.send_header("Content-Type", "application/xml")
                    self.send_header("Content-Length", str(len(SLOWDOWN)))
                    self.end_headers()
                    self.wfile.write(SLOWDOWN)
                    return
                for attempt in range(2):
                    conn = self._upstream()
                    try:
                        conn.request(self.command, self.path, body=body, headers=headers)
                        resp = conn.getresponse()
                        data = resp.read()
                        break
                    except (http.client.HTTPException, OSError):
                        conn.close()
                        self._conn = None
                        if attempt:
                            raise
                self.send_response(resp.status, resp.reason)
                for k, v in resp.getheaders():
                    if k.lower() not in _HOP and (k.lower() != "content-length" or self.command == "HEAD"):
                        self.send_header(k, v)
                if self.command != "HEAD":
                    self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                if self.command != "HEAD":
                    with proxy._lock:  # counted before the client can see the bytes
                        proxy.body_bytes += len(data)
                    self.wfile.write(data)

            do_GET = do_PUT = do_POST = do_DELETE = do_HEAD = _handle

        self._serve(Handler)


_RANGE = re.compile(r"bytes=(\d*)-(\d*)$")


class RangeHTTPServer(_LocalServer):
    """Serves ``root`` read-only over HTTP/1.1 with ``Range`` (206) and ``ETag``; counts GETs and body bytes."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.gets = 0
        self.body_bytes = 0
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"
            disable_nagle_algorithm = True  # else the tail of each body waits for a delayed ACK (40 ms)

            def log_message(self, *a):
                pass

            def _file(self) -> Path | None:
                rel = self.path.split("?", 1)[0].lstrip("/")
                p = (server.root / rel).resolve()
                if server.root.resolve() not in p.parents or not p.is_file():
                    return None
                return p

            def _headers(self, p: Path, status: int, length: int, extra: dict[str, str]) -> None:
                st = p.stat()
                self.send_response(status)
                self.send_header("Content-Length", str(length))
                self.send_header("Accept-Ranges", "bytes")
                self.send_header("ETag", '"' + hashlib.md5(f"{st.st_size}-{st.st_mtime_ns}".encode()).hexdigest() + '"')
                for k, v in extra.items():
                    self.send_header(k, v)
                self.end_headers()

            def do_HEAD(self) -> None:
                p = self._file()
                if p is None:
                    self.send_error(404)
                    return
                self._headers(p, 200, p.stat().st_size, {})

            def do_GET(self) -> None:
                p = self._file()
                if p is None:
                    self.send_error(404)
                    return
                size = p.stat().st_size
                m = _RANGE.match(self.headers.get("Range", "").strip())
                start, end = 0, size - 1
                status, extra = 200, {}
                if m and (m.group(1) or m.group(2)):
                    if m.group(1):
                        start = int(m.group(1))
                        end = min(int(m.group(2)), size - 1) if m.group(2) else size - 1
                    else:
                        start, end = max(0, size - int(m.group(2))), size - 1
                    status, extra = 206, {"Content-Range": f"bytes {start}-{end}/{size}"}
                with open(p, "rb") as f:
                    f.seek(start)
                    data = f.read(max(0, end - start + 1))
                server.gets += 1
                server.body_bytes += len(data)
                self._headers(p, status, len(data), extra)
                self.wfile.write(data)

        self._serve(Handler)


REPO = Path(__file__).resolve().parents[1]
AZURITE = REPO / ".venv" / "azurite" / "node_modules" / ".bin" / "azurite-blob"
#: Azurite's one development account (its documented, public well-known key)
AZURITE_ACCOUNT = "devstoreaccount1"
AZURITE_KEY = "Eby8vdM02xNOcqFlqUwJPLlmEtlCDXJ1OUzFT50uSRZ6IFsuFq2UVErCz4I6tq/K1SZFPTOtr/KBHBeksoGMGw=="


class EmulatorProcess:
    """An object-store emulator in a child process on a free port of 127.0.0.1; ``env`` points clients at it."""

    def __init__(self, kind: str):
        if kind not in ("gs", "az"):
            raise ValueError(kind)
        self.kind = kind
        self.port = 0
        self._proc: subprocess.Popen | None = None

    def command(self) -> list[str]:
        if self.kind == "gs":
            return [str(Path(sys.executable).with_name("gcp-storage-emulator")), "start", "--host", "127.0.0.1",
                    "--port", str(self.port), "--in-memory"]
        return [str(AZURITE), "--blobHost", "127.0.0.1", "--blobPort", str(self.port), "--inMemoryPersistence",
                "--skipApiVersionCheck", "--silent"]

    def start(self) -> "EmulatorProcess":
        self.port = free_port()
        self._proc = subprocess.Popen(self.command(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        _wait_port(self.port)
        return self

    @property
    def env(self) -> dict[str, str]:
        if self.kind == "gs":
            # the emulator has no control API to tell a bucket's namespace by: gcsfs's probe would wait 60 s
            return {"STORAGE_EMULATOR_HOST": f"http://127.0.0.1:{self.port}", "GOOGLE_CLOUD_PROJECT": "defm-test",
                    "GCSFS_EXPERIMENTAL_ZB_HNS_SUPPORT": "false"}
        return {"AZURE_STORAGE_CONNECTION_STRING": (
            f"DefaultEndpointsProtocol=http;AccountName={AZURITE_ACCOUNT};AccountKey={AZURITE_KEY};"
            f"BlobEndpoint=http://127.0.0.1:{self.port}/{AZURITE_ACCOUNT};")}

    def make_bucket(self, name: str) -> None:
        import fsspec

        opts = {"token": "anon", "project": "defm-test"} if self.kind == "gs" else \
            {"connection_string": self.env["AZURE_STORAGE_CONNECTION_STRING"]}
        fsspec.filesystem("gcs" if self.kind == "gs" else "az", skip_instance_cache=True, **opts).mkdir(name)

    def stop(self) -> None:
        if self._proc is not None:
            self._proc.terminate()
            try:
                self._proc.wait(10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()


def s3_env(endpoint: str) -> dict[str, str]:
    """The standard AWS environment pointing at a local endpoint, with test credentials to look for in files."""
    return {"AWS_ENDPOINT_URL": endpoint, "AWS_ACCESS_KEY_ID": TEST_KEY_ID, "AWS_SECRET_ACCESS_KEY": TEST_SECRET,
            "AWS_DEFAULT_REGION": "us-east-1", "AWS_EC2_METADATA_DISABLED": "true"}


def make_bucket(endpoint: str, name: str) -> None:
    import boto3

    boto3.client("s3", endpoint_url=endpoint, aws_access_key_id=TEST_KEY_ID, aws_secret_access_key=TEST_SECRET,
                 region_name="us-east-1").create_bucket(Bucket=name)


@contextmanager
def environment(env: dict[str, str]) -> Iterator[None]:
    """``env`` set in ``os.environ`` for the duration, then every variable back as it was (or unset)."""
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def copy_with_a_flipped_byte(url: str, dest: str, member: str, at: int = 1000) -> None:
    """Copy every object of ``url`` to ``dest``, one bit of ``member`` flipped at byte ``at``."""
    from defm_data.storage import fs as rfs

    for rel in rfs.list_objects(url):
        data = rfs.read_bytes(f"{url}/{rel}")
        if rel == member:
            data = data[:at] + bytes([data[at] ^ 1]) + data[at + 1:]
        rfs.put_bytes(f"{dest}/{rel}", data)


def files_containing(root: Path, needles: list[str]) -> list[str]:
    """Every file under ``root`` whose bytes contain one of ``needles``."""
    hits = []
    for dirpath, _, names in os.walk(root):
        for n in names:
            p = Path(dirpath) / n
            try:
                data = p.read_bytes()
            except OSError:
                continue
            if any(x.encode() in data for x in needles):
                hits.append(str(p))
    return hits


# ------------------------------------------------------------------------------------------------- pytest fixtures

def cache_environment(work: Path) -> dict[str, str]:
    """The staging and cache folders of a remote test's runs, all under ``work`` (set them with environment())."""
    return {"DEFM_STAGING": str(work / "staging"), "DEFM_REMOTE_CACHE": str(work / "remote-cache"),
            "DEFM_SHARD_CACHE": str(work / "shard-cache")}


def fast_retries(monkeypatch) -> None:
    """Retries that wait milliseconds, not seconds (the fault proxy's 503s cost nothing then)."""
    from defm_data.storage import retry

    monkeypatch.setattr(retry, "DEFAULT_POLICY", retry.RetryPolicy(attempts=5, base_s=0.01, cap_s=0.05))


class S3Fixture:
    def __init__(self, moto: MotoServer, proxy: FaultProxy, bucket: str):
        self.moto, self.proxy, self.bucket = moto, proxy, bucket
        self.endpoint = proxy.url

    def url(self, *parts: str) -> str:
        return "/".join([f"s3://{self.bucket}", *parts])

    def env(self) -> dict[str, str]:
        return s3_env(self.endpoint)


def s3_fixture():
    """A module-scoped generator: moto behind a FaultProxy, bucket ``sets``, the AWS environment set."""
    moto = start_moto()
    proxy = FaultProxy(moto.port).start()
    make_bucket(moto.url, "sets")
    try:
        with environment(s3_env(proxy.url)):
            yield S3Fixture(moto, proxy, "sets")
    finally:
        proxy.stop()
        moto.stop()
