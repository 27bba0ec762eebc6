"""Size limits a reader enforces before it allocates anything for a member (see FORMAT.md, "Limits").

A shard is untrusted input: a 64 KiB zstd frame can expand to gigabytes, a record can claim any shape, a tar
header any member size. Every size is checked against these limits first, so a hostile or damaged sample costs
at most what an honest sample of the largest allowed size would.

``DEFM_MAX_DECODED_BYTES`` raises the decoded-array limit for sets with larger frames; the member limits follow
from it.

The files around the shards are bounded too, before they are parsed (:mod:`.bounded` applies these): a manifest
(one entry per shard, ~350 bytes each, so 64 MiB holds ~190 000 shards; ``DEFM_MAX_MANIFEST_BYTES`` raises it),
a mixture, config or model JSON, and how deeply any of them nests and (YAML) how far its aliases expand. Numbers
read from a file are range-checked where they size something (a mixture's ``epoch_samples``, a model's input
size).
"""
from __future__ import annotations

import os

#: default bound on one decoded array (depth or seg): 256 MiB, e.g. an 8192×8192 float32 map
DEFAULT_MAX_DECODED_BYTES = 1 << 28
#: bound on a sample's JSON record
MAX_JSON_BYTES = 1 << 24
_ENV = "DEFM_MAX_DECODED_BYTES"
#: default bound on a manifest.json
DEFAULT_MAX_MANIFEST_BYTES = 1 << 26
_MANIFEST_ENV = "DEFM_MAX_MANIFEST_BYTES"
#: bound on a mixture, a training config, a model export's JSON and the other small files a command reads
MAX_CONFIG_BYTES = 1 << 22
#: how deeply the lists and mappings of any JSON or YAML file may nest (the package's own files: under 10)
MAX_NESTING = 64
#: values a YAML file may hold once its aliases are expanded (a 10 000-source mixture: ~60 000)
MAX_YAML_NODES = 1_000_000
#: the most samples a mixture's epoch may hold (its ``epoch_samples``, or the sum of its quotas): 10^11, 1600× the
#: paper's 60 M, and small enough that the stream's schedule stays exact in int64 arithmetic
MAX_EPOCH_SAMPLES = 10**11


def _env_bytes(name: str, default: int) -> int:
    raw = os.environ.get(name)
    if not raw:
        return default
    try:
        value = int(raw)
    except ValueError:
        raise ValueError(f"{name}={raw!r}: expected a number of bytes") from None
    if value < 1:
        raise ValueError(f"{name}={raw!r}: must be positive")
    return value


def max_decoded_bytes() -> int:
    """The decoded-array limit in bytes (the environment may raise or lower it)."""
    return _env_bytes(_ENV, DEFAULT_MAX_DECODED_BYTES)


def max_manifest_bytes() -> int:
    """The manifest size limit in bytes (``DEFM_MAX_MANIFEST_BYTES`` may raise or lower it)."""
    return _env_bytes(_MANIFEST_ENV, DEFAULT_MAX_MANIFEST_BYTES)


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
