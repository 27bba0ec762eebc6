"""Low-overhead asyncio versions of the benchmark's two servers (one thread each, no per-request thread or
header-object churn), so that on a small machine the emulated network costs the clients as little CPU as it can:

* :func:`serve_static` — a read-only S3 endpoint over ``root/<bucket>/<key>`` (GET with Range, HEAD, ETag);
* :func:`serve_proxy` — holds each request ``latency`` seconds, then forwards it to the endpoint over a
  persistent connection, and counts the body bytes it sends back (``GET /__proxy_stats``).

Run: ``python benchmarks/_aio_s3.py static ROOT`` or ``python benchmarks/_aio_s3.py proxy UPSTREAM_PORT MS``;
each prints its port on the first line.
"""
from __future__ import annotations

import asyncio
import hashlib
import json
import os
import re
import socket
import sys
from pathlib import Path

_RANGE = re.compile(rb"bytes=(\d+)-(\d*)")


async def _read_head(reader: asyncio.StreamReader) -> tuple[bytes, dict[bytes, bytes]] | None:
    try:
        raw = await reader.readuntil(b"\r\n\r\n")
    except (asyncio.IncompleteReadError, ConnectionError):
        return None
    lines = raw.split(b"\r\n")
    headers = {}
    for ln in lines[1:]:
        k, _, v = ln.partition(b":")
        if k:
            headers[k.strip().lower()] = v.strip()
    return lines[0], headers


def _nodelay(writer: asyncio.StreamWriter) -> None:
    sock = writer.get_extra_info("socket")
    if sock is not None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


async def serve_static(root: Path) -> None:
    root = root.resolve()

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        _nodelay(writer)
        while True:
            head = await _read_head(reader)
            if head is None:
                break
            line, headers = head
            method, target, _ = line.split(b" ", 2)
            n = int(headers.get(b"content-length", b"0"))
            if n:
                await reader.readexactly(n)
            path = target.split(b"?", 1)[0].decode()
            p = (root / path.lstrip("/")).resolve()
            if root not in p.parents or not p.is_file():
                body = b"<Error><Code>NoSuchKey</Code></Error>"
                writer.write(b"HTTP/1.1 404 Not Found\r\nContent-Length: %d\r\n\r\n" % len(body)
                             + (body if method != b"HEAD" else b""))
                await writer.drain()
                continue
            st = p.stat()
            etag = hashlib.md5(f"{st.st_size}-{st.st_mtime_ns}".encode()).hexdigest().encode()
            size = st.st_size
            start, end, status = 0, size - 1, b"200 OK"
            extra = b""
            m = _RANGE.match(headers.get(b"range", b""))
            if m:
                start = int(m.group(1))
                end = min(int(m.group(2)), size - 1) if m.group(2) else size - 1
                status = b"206 Partial Content"
                extra = b"Content-Range: bytes %d-%d/%d\r\n" % (start, end, size)
            length = max(0, end - start + 1) if method != b"HEAD" else size
            hdr = (b"HTTP/1.1 " + status + b"\r\nContent-Length: %d\r\nETag: \"" % length + etag
                   + b"\"\r\nAccept-Ranges: bytes\r\nLast-Modified: Thu, 01 Jan 2026 00:00:00 GMT\r\n" + extra + b"\r\n")
            if method == b"HEAD":
                writer.write(hdr)
            else:
                fd = os.open(p, os.O_RDONLY)
                try:
                    data = os.pread(fd, length, start)
                finally:
                    os.close(fd)
                writer.write(hdr + data)
            await writer.drain()
        writer.close()

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    print(server.sockets[0].getsockname()[1], flush=True)
    await server.serve_forever()


async def serve_proxy(upstream: int, latency_s: float) -> None:
    stats = {"requests": 0, "body_bytes": 0}

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        _nodelay(writer)
        up_r = up_w = None
        while True:
            head = await _read_head(reader)
            if head is None:
                break
            line, headers = head
            if line.startswith(b"GET /__proxy_stats "):
                body = json.dumps(stats).encode()
                writer.write(b"HTTP/1.1 200 OK\r\nContent-Length: %d\r\n\r\n" % len(body) + body)
                await writer.drain()
                continue
            n = int(headers.get(b"content-length", b"0"))
            req_body = await reader.readexactly(n) if n else b""
            stats["requests"] += 1
            if latency_s:
                await asyncio.sleep(latency_s)
            if up_w is None:
                up_r, up_w = await asyncio.open_connection("127.0.0.1", upstream)
                _nodelay(up_w)
            out = [line]
            out += [k + b": " + v for k, v in headers.items() if k not in (b"connection", b"keep-alive")]
            up_w.write(b"\r\n".join(out) + b"\r\n\r\n" + req_body)
            await up_w.drain()
            rhead = await _read_head(up_r)
            if rhead is None:
                break
            status, rh = rhead
            length = int(rh.get(b"content-length", b"0"))
            is_head = line.startswith(b"HEAD ")
            body = await up_r.readexactly(length) if length and not is_head else b""
            if not is_head:
                stats["body_bytes"] += len(body)
            resp = [status] + [k + b": " + v for k, v in rh.items()]
            writer.write(b"\r\n".join(resp) + b"\r\n\r\n" + body)
            await writer.drain()
        if up_w is not None:
            up_w.close()
        writer.close()

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    print(server.sockets[0].getsockname()[1], flush=True)
    await server.serve_forever()


if __name__ == "__main__":
    if sys.argv[1] == "static":
        asyncio.run(serve_static(Path(sys.argv[2])))
    else:
        asyncio.run(serve_proxy(int(sys.argv[2]), float(sys.argv[3]) / 1000.0))
