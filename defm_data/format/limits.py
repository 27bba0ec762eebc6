"""Size limits a reader enforces before it allocates anything for a member (see FORMAT.md, "Limits").

A shard is untrusted input: a 64 KiB zstd frame can expand to gigabytes, a record can claim any shape, a tar
header any member size. Every size is checked against these limits first, so a hostile or damaged sample costs
at most what an honest sample of the largest allowed size would.

``DEFM_MAX_DECODED_BYTES`` raises the decoded-array limit for sets with larger frames; the member limits follow
from it.
"""
from __future__ import annotations

import os

#: default bound on one decoded array (depth or seg): 256 MiB, e.g. an 8192×8192 float32 map
DEFAULT_MAX_DECODED_BYTES = 1 << 28
#: bound on a sample's JSON record
MAX_JSON_BYTES = 1 << 24
_ENV = "DEFM_MAX_DECODED_BYTES"


def max_decoded_bytes() -> int:
    """The decoded-array limit in bytes (the environment may raise or lower it)."""
    raw = os.environ.get(_ENV)
    if raw == _parsed[0]:  # every sample read asks: the value is parsed once per setting
        return _parsed[1]
    if not raw:
        value = DEFAULT_MAX_DECODED_BYTES
    else:
        try:
            value = int(raw)
        except ValueError:
            raise ValueError(f"{_ENV}={raw!r}: expected a number of bytes") from None
        if value < 1:
            raise ValueError(f"{_ENV}={raw!r}: must be positive")
    _parsed[:] = [raw, value]
    return value


_parsed: list = [None, DEFAULT_MAX_DECODED_BYTES]


def max_compressed_bytes() -> int:
    """Largest zstd member a reader accepts: zstd's worst-case bound for the largest decoded array."""
    n = max_decoded_bytes()
    return n + (n >> 8) + (1 << 17)


def max_member_bytes(ext: str) -> int:
    """Largest member of extension ``ext`` a reader reads into memory."""
    return MAX_JSON_BYTES if ext == "json" else max_compressed_bytes()


def max_sample_bytes() -> int:
    """Largest byte range (headers, record, depth and seg members) one sample may occupy in a shard."""
    return MAX_JSON_BYTES + 2 * max_compressed_bytes() + 64 * 512
