"""Sample keys that are safe for webdataset, tar extraction and file systems.

webdataset splits a member name at the *first* dot, so a key must hold no dot; a key must never hold ``/`` or
``..`` either, or extracting a shard could write outside its folder. Keys are derived from the sample's origin
(readable) plus a short hash of the exact origin (unique even where sanitising made two origins look alike).
"""
from __future__ import annotations

import hashlib
import json
import re
from typing import Any

_UNSAFE = re.compile(r"[^A-Za-z0-9_-]+")
MAX_READABLE = 96


def sanitize_component(text: str) -> str:
    """Letters, digits, ``_`` and ``-`` only; every other run of characters becomes one ``_``."""
    return _UNSAFE.sub("_", text).strip("_") or "x"


def origin_string(origin: dict[str, Any]) -> str:
    return json.dumps(origin, sort_keys=True, separators=(",", ":"), default=str)


def make_key(source: str, origin: dict[str, Any]) -> str:
    """``<source>_<readable origin>_<8 hex of sha1(origin)>``, deterministic and collision-resistant."""
    if "path" in origin:
        readable = str(origin["path"]).rsplit(".", 1)[0] if "." in str(origin["path"]).rsplit("/", 1)[-1] else str(origin["path"])
    else:
        readable = "_".join(str(origin[k]) for k in sorted(origin) if k in ("bag", "topic", "stamp", "index", "frame"))
    readable = sanitize_component(readable)
    if len(readable) > MAX_READABLE:
        readable = readable[-MAX_READABLE:].lstrip("_-")
    digest = hashlib.sha1(origin_string(origin).encode()).hexdigest()[:8]
    return f"{sanitize_component(source)}_{readable}_{digest}"


def check_key(key: str) -> str:
    """Raise ValueError unless ``key`` is already safe (used when reading or re-packing foreign shards)."""
    if not key or _UNSAFE.search(key) or key.startswith("-"):
        raise ValueError(f"unsafe sample key {key!r}: only letters, digits, '_' and '-' are allowed")
    return key
