"""Keeping credentials out of everything the tool prints or writes.

Secrets are the values of storage options whose names say they are secret (``secret``, ``token``, ``key``,
``password``, ``sas``, ``connection_string``, ``credential``...) and of the standard credential variables of the
environment. :func:`redact` replaces each known secret with ``***`` and strips userinfo and query strings from
URLs; every :class:`~defm_data.storage.errors.StorageError` message and every storage log record goes through it.
"""
from __future__ import annotations

import logging
import os
import re
import threading
from typing import Any, Iterable, Mapping

#: environment variables whose values are credentials (the AWS, Google and Azure provider chains read them)
SECRET_ENV = ("AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN", "AWS_SECURITY_TOKEN", "AWS_ACCESS_KEY_ID",
              "AZURE_STORAGE_KEY", "AZURE_STORAGE_ACCOUNT_KEY", "AZURE_STORAGE_SAS_TOKEN",
              "AZURE_STORAGE_CONNECTION_STRING", "AZURE_CLIENT_SECRET", "GOOGLE_OAUTH_ACCESS_TOKEN")
_SECRET_NAME = re.compile(r"secret|token|password|passwd|credential|sas|signature|connection_string|(^|_)key$"
                          r"|account_key|^key$|session", re.I)
_MIN_LEN = 4  # shorter values would redact ordinary words

_lock = threading.Lock()
_secrets: set[str] = set()


def is_secret_name(name: str) -> bool:
    return bool(_SECRET_NAME.search(name))


def add_secret(value: Any) -> None:
    if isinstance(value, str) and len(value) >= _MIN_LEN:
        with _lock:
            _secrets.add(value)


#: the most mappings one walk over options visits (options.py refuses larger ones before they get here)
_MAX_WALK = 10_000


def _secret_items(options: Any) -> Iterable[tuple[str, Any]]:
    """(name, value) of every non-mapping value in a nested options mapping, without recursion; each mapping is
    visited once, and at most ``_MAX_WALK`` of them (shared sub-mappings of an alias bomb cost nothing more)."""
    seen: set[int] = set()
    stack = [options]
    while stack and len(seen) < _MAX_WALK:
        node = stack.pop()
        if not isinstance(node, Mapping) or id(node) in seen:
            continue
        seen.add(id(node))
        for k, v in node.items():
            if isinstance(v, Mapping):
                stack.append(v)
            else:
                yield str(k), v


def add_secrets_from(options: Mapping[str, Any]) -> None:
    """Register every secret-named value of a (possibly nested) options mapping."""
    for k, v in _secret_items(options):
        if is_secret_name(k):
            add_secret(str(v))


def _secret_values(options: Any) -> Iterable[str]:
    for k, v in _secret_items(options):
        if is_secret_name(k) and isinstance(v, str):
            yield v


def _env_secrets() -> Iterable[str]:
    for name in SECRET_ENV:
        v = os.environ.get(name)
        if v:
            yield v
    published = os.environ.get("DEFM_STORAGE_OPTIONS")  # options a parent process handed down (options.py)
    if published:
        import json

        try:
            yield from _secret_values(json.loads(published))
        except (ValueError, RecursionError):
            pass


def redact(text: str) -> str:
    """``text`` with every known secret replaced by ``***`` and URLs stripped of userinfo and queries."""
    with _lock:
        secrets = sorted(_secrets.union(_env_secrets()), key=len, reverse=True)
    for s in secrets:
        if len(s) >= _MIN_LEN and s in text:
            text = text.replace(s, "***")
    return display(text)


def redact_options(options: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of storage options fit to print: secret-named values become ``***``."""
    out: dict[str, Any] = {}
    for k, v in options.items():
        if isinstance(v, Mapping):
            out[k] = redact_options(v)
        else:
            out[k] = "***" if is_secret_name(str(k)) else v
    return out


class RedactingFilter(logging.Filter):
    """Rewrites a record's message through :func:`redact` (attached to the storage and fsspec loggers)."""

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            msg = record.getMessage()
        except Exception:  # a malformed record: leave it to logging's own error handling
            return True
        clean = redact(msg)
        if clean != msg:
            record.msg, record.args = clean, None
        return True


_FILTER = RedactingFilter()
for _name in ("defm_data", "defm_data.storage", "defm_data.stream", "defm_data.sets.stats", "fsspec", "s3fs",
              "gcsfs", "adlfs", "botocore", "aiobotocore"):
    logging.getLogger(_name).addFilter(_FILTER)


_USERINFO = re.compile(r"(?P<scheme>[A-Za-z][A-Za-z0-9+.-]*://)[^/@\s]*@")
_QUERY = re.compile(r"(?P<url>[A-Za-z][A-Za-z0-9+.-]*://[^\s?#'\"]*)[?#][^\s'\"]*")


def display(location: str | os.PathLike) -> str:
    """A location safe to print: no ``user:password@``, no query string (pre-signed URLs, SAS tokens)."""
    s = os.fspath(location)
    s = _USERINFO.sub(lambda m: m.group("scheme") + "***@", s)
    return _QUERY.sub(lambda m: m.group("url") + "?***", s)
