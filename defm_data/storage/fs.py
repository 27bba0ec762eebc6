"""Remote objects through fsspec: whole and ranged reads, sizes and ETags, listings, uploads, deletes.

Every call goes through :func:`defm_data.storage.retry.call` (the SDKs' own retries are switched off so each
retry is seen and counted) and fails with a redacted :class:`StorageError` / :class:`ObjectNotFound` naming the
URL. Every call ends by its deadline (retry.py): an SDK call gets the time left as fsspec's ``timeout`` (its
coroutine is cancelled then), a direct GET has its socket shut by :class:`_Watchdog`. Filesystem instances are cached per (protocol, options) by fsspec itself and re-created after a fork.
``https://`` locations are read-only: writes, deletes and listings are refused.
"""
from __future__ import annotations

import hashlib
import http.client
import io
import os
import heapq
import re
import socket
import ssl
import threading
import time
from pathlib import Path
from urllib.parse import urlsplit
from typing import Any, Callable, TypeVar

from . import retry
from .errors import ObjectChanged, ObjectNotFound, ReadOnlyLocation, StorageError
from .options import CONNECT_TIMEOUT_S, READ_TIMEOUT_S, merge, options_for
from .urls import READ_ONLY, display, protocol_of, scheme_of

T = TypeVar("T")

#: fetched bytes, per process (read amplification = fetched / needed in the benchmark)
COUNTERS = {"requests": 0, "bytes": 0}


def _protocol_defaults(protocol: str) -> dict[str, Any]:
    """Timeouts on, SDK retries off (ours count and back off; see retry.py), no listings cache (other processes
    and machines write the same prefix: a cached listing would hide their objects)."""
    if protocol == "s3":
        return {"use_listings_cache": False, "config_kwargs": {"connect_timeout": CONNECT_TIMEOUT_S, "read_timeout": READ_TIMEOUT_S,
                                                "retries": {"total_max_attempts": 1},
                                                "max_pool_connections": 64}}
    if protocol == "http":
        import aiohttp

        return {"client_kwargs": {"timeout": aiohttp.ClientTimeout(total=None, sock_connect=CONNECT_TIMEOUT_S,
                                                                   sock_read=READ_TIMEOUT_S)}}
    if protocol == "gcs":
        return {"timeout": READ_TIMEOUT_S, "use_listings_cache": False}
    if protocol == "az":
        return {"use_listings_cache": False}
    return {}


def filesystem(url: str):
    """The fsspec filesystem serving ``url`` with its merged options (see options.py)."""
    import fsspec

    proto = protocol_of(url)
    opts = merge(_protocol_defaults(proto), options_for(url))
    try:
        f = fsspec.filesystem(proto, **opts)
    except ImportError as e:
        pkg = {"s3": "s3fs", "gcs": "gcsfs", "az": "adlfs"}.get(proto, proto)
        raise StorageError(f"{display(url)}: reading {scheme_of(url)}:// needs {pkg} "
                           f"(pip install 'defm-data[remote]')") from e
    except TypeError as e:
        raise StorageError(f"{display(url)}: storage options not accepted by the {proto} filesystem ({e})") from e
    if hasattr(f, "retries"):  # s3fs and gcsfs retry some errors on their own (a class attribute, not an option)
        f.retries = 1
    return f


def _path(fs, url: str) -> str:
    return url if protocol_of(url) == "http" else type(fs)._strip_protocol(url)


def _run(url: str, what: str, fn: Callable[[], T], nbytes: int = 0) -> T:
    t0 = time.monotonic()
    try:
        return retry.call(fn, nbytes=nbytes)
    except StorageError:
        raise
    except FileNotFoundError as e:
        raise ObjectNotFound(f"{display(url)}: no such object") from e
    except PermissionError as e:
        raise StorageError(f"{display(url)}: {what} refused (permission denied: {e})") from e
    except retry.DeadlineExceeded as e:
        limit = retry.DEFAULT_POLICY.deadline_for(nbytes)
        raise StorageError(f"{display(url)}: {what} stopped after {time.monotonic() - t0:.1f} s, past its "
                           f"{limit:g} s deadline (DEFM_STORAGE_DEADLINE, DEFM_STORAGE_MIN_RATE; "
                           f"{type(e.__cause__ or e).__name__})") from e
    except Exception as e:  # noqa: BLE001 - every SDK error becomes one message that names the URL
        kind = retry.transient_kind(e)
        tail = f" after {retry.DEFAULT_POLICY.attempts} tries" if kind else ""
        raise StorageError(f"{display(url)}: {what} failed{tail} ({type(e).__name__}: {e})") from e


def _sdk(fs, method: str, *args: Any, **kwargs: Any) -> Any:
    """``fs.<method>(*args, **kwargs)`` within the running call's deadline: an async filesystem (s3fs, gcsfs,
    adlfs, HTTP) runs the coroutine under fsspec's ``timeout``, which cancels it when the time is up."""
    left = retry.remaining()
    if left is not None and getattr(fs, "async_impl", False):
        if left <= 0:
            raise retry.DeadlineExceeded("no time left for another try")
        kwargs["timeout"] = left
    return getattr(fs, method)(*args, **kwargs)


def _writable(url: str) -> None:
    if scheme_of(url) in READ_ONLY:
        raise ReadOnlyLocation(f"{display(url)}: {scheme_of(url)}:// locations are read-only")


def read_bytes(url: str) -> bytes:
    fs = filesystem(url)
    data = _run(url, "read", lambda: _sdk(fs, "cat_file", _path(fs, url)))
    COUNTERS["requests"] += 1
    COUNTERS["bytes"] += len(data)
    return data


def read_range(url: str, offset: int, size: int) -> bytes:
    """``size`` bytes at ``offset`` in one ranged GET; a short answer (the object is shorter) is returned short.

    The GET goes out on a pooled plain HTTP connection, to the URL itself (``https://``) or to a signed URL of the
    object (fsspec's ``sign``, re-signed well before it expires), which costs a fraction of the SDK's CPU per
    request; stores or options that cannot sign (anonymous access) use the SDK's ranged read."""
    if size <= 0:
        return b""
    what = f"read of {size} bytes at {offset}"
    fast = _direct_url(url)
    if fast is not None:
        data = _run(url, what, lambda: _direct_get(url, offset, size), nbytes=size)
    else:
        fs = filesystem(url)
        data = _run(url, what, lambda: _sdk(fs, "cat_file", _path(fs, url), start=offset, end=offset + size),
                    nbytes=size)
    COUNTERS["requests"] += 1
    COUNTERS["bytes"] += len(data)
    if len(data) > size:  # a server that ignored the Range header sent the whole object
        data = data[offset:offset + size]
    return data


def info(url: str) -> dict[str, Any]:
    """``{"size": int, "etag": str | None}`` of an object (a one-byte ranged GET where the URL can be fetched
    directly: no SDK call, which keeps forked DataLoader workers off the SDK's event loop)."""
    if _direct_url(url) is not None:
        return _run(url, "stat", lambda: _direct_info(url))
    fs = filesystem(url)
    d = _run(url, "stat", lambda: _sdk(fs, "info", _path(fs, url)))
    if d.get("type") == "directory":
        raise ObjectNotFound(f"{display(url)}: a folder, not an object")
    etag = d.get("ETag") or d.get("etag") or d.get("md5Hash") or d.get("Last-Modified")
    size = d.get("size")
    return {"size": int(size) if size is not None else None, "etag": str(etag).strip('"') if etag else None}


def exists(url: str) -> bool:
    try:
        info(url)
        return True
    except ObjectNotFound:
        return False


def list_objects(url: str) -> dict[str, int]:
    """Every object under the folder ``url`` (recursively): relative name → size."""
    if scheme_of(url) in READ_ONLY:
        raise ReadOnlyLocation(f"{display(url)}: {scheme_of(url)}:// locations cannot be listed")
    fs = filesystem(url)
    base = _path(fs, url).rstrip("/")
    found = _run(url, "listing", lambda: _sdk(fs, "find", base, detail=True))
    out = {}
    for p, d in found.items():
        rel = p[len(base):].lstrip("/") if p.startswith(base) else p
        if rel and d.get("type", "file") != "directory":
            out[rel] = int(d.get("size") or 0)
    return out


def put_file(local: str | os.PathLike, url: str) -> None:
    """Upload a local file to ``url``; the object appears under its name only when complete (single PUT or a
    completed multipart upload), so no reader ever sees it partial."""
    _writable(url)
    fs = filesystem(url)
    size = Path(local).stat().st_size
    _run(url, "upload", lambda: _sdk(fs, "put_file", os.fspath(local), _path(fs, url)), nbytes=size)
    got = info(url)["size"]
    if got is not None and got != size:
        raise StorageError(f"{display(url)}: uploaded {size} bytes, the store reports {got}")


def put_bytes(url: str, data: bytes) -> None:
    _writable(url)
    fs = filesystem(url)
    _run(url, "upload", lambda: _sdk(fs, "pipe_file", _path(fs, url), data), nbytes=len(data))


def copy_object(src: str, dst: str) -> None:
    """Copy an object to another name in the same store, server-side (no bytes pass through this machine); the
    copy appears under its name only when complete."""
    _writable(dst)
    fs = filesystem(dst)
    _run(dst, "copy", lambda: _sdk(fs, "copy", _path(fs, src), _path(fs, dst)))
    want, got = info(src)["size"], info(dst)["size"]
    if want is not None and got != want:
        raise StorageError(f"{display(dst)}: copied {want} bytes from {display(src)}, the store reports {got}")


def remove(url: str) -> None:
    _writable(url)
    fs = filesystem(url)
    try:
        _run(url, "delete", lambda: _sdk(fs, "rm_file", _path(fs, url)))
    except ObjectNotFound:
        pass


def sha256_of(url: str, size: int | None = None, *, block: int = 8 << 20) -> str:
    """sha256 of an object, streamed in ranged blocks (bounded memory, each block retried on its own)."""
    h = hashlib.sha256()
    for chunk in RangeStream(url, size).chunks(block):
        h.update(chunk)
    return h.hexdigest()


class RangeStream(io.RawIOBase):
    """A read-only, sequential file over an object, fetched in ranged blocks (each retried on its own).

    ``tarfile`` in stream mode (``r|``) and hashing read it front to back; memory stays at one block.
    """

    def __init__(self, url: str, size: int | None = None, *, block: int = 8 << 20):
        super().__init__()
        self.url = url
        self.size = info(url)["size"] if size is None else int(size)
        self.block = int(block)
        self._pos = 0
        self._buf = b""
        self._buf_start = 0

    def readable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._pos

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        # a seek is free: the next read fetches the block it lands in (the current block if it lands inside)
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self._pos, io.SEEK_END: self.size}.get(whence)
        if base is None:
            raise ValueError(f"invalid whence {whence}")
        if base + offset < 0:
            raise ValueError(f"negative seek position {base + offset}")
        self._pos = base + offset
        return self._pos

    def _fill(self) -> None:
        n = min(self.block, self.size - self._pos) if self.size is not None else self.block
        self._buf = read_range(self.url, self._pos, n) if n > 0 else b""
        self._buf_start = self._pos

    def readinto(self, b) -> int:
        if self.size is not None and self._pos >= self.size:
            return 0
        off = self._pos - self._buf_start
        if off < 0 or off >= len(self._buf):
            self._fill()
            off = 0
            if not self._buf:
                return 0
        n = min(len(b), len(self._buf) - off)
        b[:n] = self._buf[off:off + n]
        self._pos += n
        return n

    def chunks(self, block: int):
        while True:
            data = self.read(block)
            if not data:
                return
            yield data


def download(url: str, dest: Path, *, size: int | None = None, block: int = 8 << 20,
             sha256: str | None = None) -> int:
    """Copy an object to ``dest`` (written in place; the caller renames it). Returns the bytes written. With
    ``sha256``, the bytes are hashed as they arrive and an object with other content is refused
    (:class:`ObjectChanged`): it is not the version the caller's manifest describes."""
    n = 0
    h = hashlib.sha256() if sha256 is not None else None
    with open(dest, "wb") as f:
        for chunk in RangeStream(url, size, block=block).chunks(block):
            f.write(chunk)
            if h is not None:
                h.update(chunk)
            n += len(chunk)
        f.flush()
        os.fsync(f.fileno())
    if h is not None and h.hexdigest() != sha256:
        raise ObjectChanged(f"{display(url)}: its sha256 is {h.hexdigest()[:16]}…, the set's manifest says "
                            f"{sha256[:16]}…: the object was replaced or changed after the manifest was read")
    return n


# ------------------------------------------------------------------------------------------------- direct GETs

SIGN_TTL_S = 3600  # signed URLs live an hour and are renewed after half of it
_signed: dict[tuple[str, str], tuple[float, str]] = {}
_signed_lock = threading.Lock()
_local = threading.local()
_no_sign: set[str] = set()


class HTTPStatusError(OSError):
    """A non-success HTTP answer; ``status`` tells :mod:`.retry` whether it is transient."""

    def __init__(self, status: int, reason: str, code: str = ""):
        super().__init__(f"HTTP {status} {reason}" + (f" ({code})" if code else ""))
        self.status = status
        self.code = code


def _direct_url(url: str) -> str | None:
    """The URL a plain GET can fetch ``url`` from: itself for http(s), a signed URL for object stores, or None."""
    proto = protocol_of(url)
    if proto == "http":
        return url
    if os.environ.get("DEFM_SIGNED_READS", "1") == "0":
        return None
    key = (url, repr(sorted(options_for(url).items())))  # another endpoint or credential: another signature
    if key[1] in _no_sign:
        return None
    now = time.monotonic()
    with _signed_lock:
        hit = _signed.get(key)
    if hit is not None and now - hit[0] < SIGN_TTL_S / 2:
        return hit[1]
    fs = filesystem(url)
    if getattr(fs, "anon", False):
        return None
    try:
        signed = str(fs.sign(_path(fs, url), expiration=SIGN_TTL_S))
    except Exception:  # noqa: BLE001 - a store or option set that cannot sign: the SDK path serves it
        with _signed_lock:
            _no_sign.add(key[1])
        return None
    with _signed_lock:
        _signed[key] = (now, signed)
    return signed


def _connection(scheme: str, netloc: str) -> http.client.HTTPConnection:
    conns = getattr(_local, "conns", None)
    if conns is None or getattr(_local, "pid", None) != os.getpid():
        conns = _local.conns = {}
        _local.pid = os.getpid()
    c = conns.get((scheme, netloc))
    if c is None:
        if scheme == "https":
            c = http.client.HTTPSConnection(netloc, timeout=READ_TIMEOUT_S, context=ssl.create_default_context())
        else:
            c = http.client.HTTPConnection(netloc, timeout=READ_TIMEOUT_S)
        conns[(scheme, netloc)] = c
    return c


def _direct_get(url: str, offset: int, size: int) -> bytes:
    return _direct_request(url, offset, size)[0]


def _direct_info(url: str) -> dict[str, Any]:
    _, headers, status = _direct_request(url, 0, 1)
    total = None
    cr = headers.get("content-range", "")
    if "/" in cr and cr.rsplit("/", 1)[1].isdigit():
        total = int(cr.rsplit("/", 1)[1])
    elif status == 200:
        total = int(headers.get("content-length", 0))
    etag = headers.get("etag")
    return {"size": total, "etag": etag.strip('"') if etag else None}


def _direct_request(url: str, offset: int, size: int) -> tuple[bytes, dict[str, str], int]:
    try:
        return _direct_get_once(url, offset, size)
    except _Resign:  # an expired signature: once more with a fresh one
        return _direct_get_once(url, offset, size)


class _Resign(Exception):
    pass


class _Watchdog:
    """One thread per process that shuts the socket of a direct GET down when its call's deadline passes, so a
    server that trickles its answer (or stalls after the headers) ends the request then, whatever the per-socket
    timeout lets through. Watching costs a heap push; the thread sleeps until the earliest deadline."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._heap: list[list[Any]] = []  # [deadline, seq, connection or None (cancelled), fired]
        self._seq = 0
        self._pid = -1

    def watch(self, deadline: float, conn: http.client.HTTPConnection) -> list[Any]:
        with self._cv:
            if self._pid != os.getpid():  # a forked child has no thread: start its own
                self._pid, self._heap = os.getpid(), []
                threading.Thread(target=self._run, name="defm-storage-deadline", daemon=True).start()
            self._seq += 1
            entry = [deadline, self._seq, conn, False]
            heapq.heappush(self._heap, entry)
            self._cv.notify()
            return entry

    def cancel(self, entry: list[Any]) -> bool:
        """Stop watching; True when the deadline had already fired (the connection is then shut)."""
        with self._cv:
            entry[2] = None
            return bool(entry[3])

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._heap and self._heap[0][2] is None:
                    heapq.heappop(self._heap)
                if not self._heap:
                    self._cv.wait()
                    continue
                wait = self._heap[0][0] - time.monotonic()
                if wait > 0:
                    self._cv.wait(wait)
                    continue
                entry = heapq.heappop(self._heap)
                conn, entry[3] = entry[2], True
            sock = getattr(conn, "sock", None)
            if sock is not None:
                try:
                    sock.shutdown(socket.SHUT_RDWR)  # the blocked recv returns; the request fails at once
                except OSError:
                    pass


_WATCHDOG = _Watchdog()


def _direct_get_once(url: str, offset: int, size: int) -> tuple[bytes, dict[str, str], int]:
    target = _direct_url(url)
    assert target is not None
    parts = urlsplit(target)
    path = parts.path + (f"?{parts.query}" if parts.query else "")
    conn = _connection(parts.scheme, parts.netloc)
    left = retry.remaining()
    if left is not None and left <= 0:
        raise retry.DeadlineExceeded("no time left for another try")
    watched = _WATCHDOG.watch(time.monotonic() + left, conn) if left is not None else None
    try:
        conn.request("GET", path, headers={"Range": f"bytes={offset}-{offset + size - 1}"})
        resp = conn.getresponse()
        body = resp.read()
    except (http.client.HTTPException, OSError) as e:
        conn.close()  # a dropped keep-alive connection: the retry opens a new one
        if watched is not None and _WATCHDOG.cancel(watched):
            raise retry.DeadlineExceeded(f"the connection was closed at the deadline ({type(e).__name__})") from e
        raise
    if watched is not None and _WATCHDOG.cancel(watched):
        conn.close()  # answered just as the deadline fired: the answer is whole, the socket is shut
    headers = {k.lower(): v for k, v in resp.getheaders()}
    if resp.status in (200, 206):
        if resp.status == 200 and len(body) > size:  # the server ignored the Range header
            body = body[offset:offset + size]
        return body, headers, resp.status
    if resp.status == 416:  # the range starts at or past the end: the object is shorter
        return b"", headers, resp.status
    if resp.status == 404:
        raise FileNotFoundError(display(url))
    if resp.status == 403 and target != url:
        with _signed_lock:
            stale = [k for k in _signed if k[0] == url]
            for k in stale:
                del _signed[k]
            fresh = bool(stale)
        if fresh:
            raise _Resign()
        raise PermissionError(f"HTTP 403 {resp.reason}")
    if resp.status == 403:
        raise PermissionError(f"HTTP 403 {resp.reason}")
    m = re.search(rb"<Code>([^<]{1,64})</Code>", body[:2048])  # S3/GCS/Azure error documents name the cause
    raise HTTPStatusError(resp.status, resp.reason, m.group(1).decode("ascii", "replace") if m else "")
