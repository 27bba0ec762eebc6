"""Storage options (the keyword arguments of an fsspec filesystem) for a URL.

Precedence, lowest first: what the standard environment says (below), then the process-wide options of the
command line (``--storage-option KEY=VALUE``), then options registered for a URL prefix (a mixture source's
``storage_options:``, or ``storage_options=`` of the Python API); nested keys are merged.

From the environment, with no flags: ``s3://`` takes ``AWS_ENDPOINT_URL_S3`` / ``AWS_ENDPOINT_URL`` as the
endpoint and ``AWS_PROFILE`` as the profile; keys, session tokens, regions and instance roles are left to
botocore's own provider chain (``AWS_ACCESS_KEY_ID``/``AWS_SECRET_ACCESS_KEY``, ``~/.aws``, IMDS). ``gs://`` takes
``GOOGLE_CLOUD_PROJECT``; credentials come from google-auth's default chain (``GOOGLE_APPLICATION_CREDENTIALS``,
gcloud, metadata server) and ``STORAGE_EMULATOR_HOST`` is honoured by gcsfs. ``az://`` takes
``AZURE_STORAGE_ACCOUNT_NAME``, ``AZURE_STORAGE_ACCOUNT_KEY``, ``AZURE_STORAGE_SAS_TOKEN`` or
``AZURE_STORAGE_CONNECTION_STRING``; without them adlfs uses its default credential chain.
"""
from __future__ import annotations

import json
import os
import threading
from typing import Any, Iterable, Mapping

from .errors import StorageError
from .redact import add_secrets_from
from .urls import protocol_of

#: timeouts so that nothing hangs: a dead connection fails and is retried (see retry.py)
CONNECT_TIMEOUT_S = 10.0
READ_TIMEOUT_S = 60.0

#: the most values (and the deepest nesting) one set of storage options may hold: fsspec's options are a few
#: dozen; the bound keeps every walk over them (secret redaction, merging, publishing) small, whatever a mixture
#: or a caller hands in (a YAML alias bomb expands to billions of nodes)
MAX_OPTION_VALUES = 10_000
MAX_OPTION_DEPTH = 16

#: how the options reach child processes (spawned DataLoader workers, stats and conversion workers): the
#: environment, exactly as the credentials variables themselves do; never a file
ENV_VAR = "DEFM_STORAGE_OPTIONS"

_lock = threading.Lock()
_cli: dict[str, Any] = {}
_prefixes: dict[str, dict[str, Any]] = {}
_loaded_env: str | None = None


def check_shape(options: Any, where: str) -> None:
    """Refuse options holding more than ``MAX_OPTION_VALUES`` values or nested deeper than ``MAX_OPTION_DEPTH``,
    counted without recursion and stopping at the bound (a container shared many times counts each time)."""
    seen = 0
    stack: list[tuple[Any, int]] = [(options, 1)]
    while stack:
        node, depth = stack.pop()
        if isinstance(node, Mapping):
            children: Iterable[Any] = node.values()
        elif isinstance(node, (list, tuple)):
            children = node
        else:
            continue
        if depth > MAX_OPTION_DEPTH:
            raise StorageError(f"{where}: nested deeper than {MAX_OPTION_DEPTH} levels")
        for c in children:
            seen += 1
            if seen > MAX_OPTION_VALUES:
                raise StorageError(f"{where}: more than {MAX_OPTION_VALUES} values")
            stack.append((c, depth + 1))


def env_options(protocol: str) -> dict[str, Any]:
    """Options the standard environment implies for ``protocol`` (see the module docstring)."""
    env = os.environ
    out: dict[str, Any] = {}
    if protocol == "s3":
        endpoint = env.get("AWS_ENDPOINT_URL_S3") or env.get("AWS_ENDPOINT_URL")
        if endpoint:
            out["endpoint_url"] = endpoint
        if env.get("AWS_PROFILE"):
            out["profile"] = env["AWS_PROFILE"]
    elif protocol == "gcs":
        if env.get("GOOGLE_CLOUD_PROJECT"):
            out["project"] = env["GOOGLE_CLOUD_PROJECT"]
    elif protocol == "az":
        for var, opt in (("AZURE_STORAGE_ACCOUNT_NAME", "account_name"), ("AZURE_STORAGE_ACCOUNT_KEY", "account_key"),
                         ("AZURE_STORAGE_SAS_TOKEN", "sas_token"),
                         ("AZURE_STORAGE_CONNECTION_STRING", "connection_string")):
            if env.get(var):
                out[opt] = env[var]
    return out


def parse_value(text: str) -> Any:
    low = text.strip().lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def parse_option_args(args: Iterable[str]) -> dict[str, Any]:
    """``["endpoint_url=http://h:9000", "config_kwargs.read_timeout=30"]`` → a nested options dict."""
    out: dict[str, Any] = {}
    for a in args:
        key, eq, value = a.partition("=")
        key = key.strip()
        if not eq or not key:
            raise StorageError(f"--storage-option {key or a!r}: expected KEY=VALUE")
        node = out
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise StorageError(f"--storage-option {key}: {p} is both a value and a group")
        node[leaf] = parse_value(value)
    return out


def merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
    return out


def _publish() -> None:
    """Mirror the registrations into the environment, for child processes (caller holds the lock)."""
    global _loaded_env
    text = json.dumps({"cli": _cli, "prefixes": _prefixes}, sort_keys=True)
    os.environ[ENV_VAR] = _loaded_env = text


def _load_env() -> None:
    """Adopt what a parent process published (caller holds the lock)."""
    global _loaded_env
    text = os.environ.get(ENV_VAR)
    if not text or text == _loaded_env:
        return
    _loaded_env = text
    try:
        d = json.loads(text)
        check_shape(d, ENV_VAR)
    except (ValueError, RecursionError, StorageError):  # not what a parent process of ours published
        return
    if isinstance(d, dict):
        add_secrets_from(d)
        _cli.clear()
        _cli.update(d.get("cli") or {})
        _prefixes.clear()
        _prefixes.update(d.get("prefixes") or {})


def set_cli_options(options: Mapping[str, Any]) -> None:
    """The process-wide options of the command line (they apply to every URL)."""
    check_shape(options, "--storage-option")
    add_secrets_from(options)
    with _lock:
        _load_env()
        _cli.clear()
        _cli.update(options)
        _publish()


def register(prefix: str, options: Mapping[str, Any] | None) -> None:
    """Options for every URL under ``prefix`` (a set or bucket URL)."""
    if not options:
        return
    if not isinstance(options, Mapping):
        raise StorageError(f"{prefix}: storage_options must be a mapping, got {type(options).__name__}")
    check_shape(options, f"{prefix}: storage_options")
    add_secrets_from(options)
    with _lock:
        _load_env()
        key = prefix.rstrip("/")
        _prefixes[key] = merge(_prefixes.get(key, {}), options)
        _publish()


def options_for(url: str) -> dict[str, Any]:
    """The merged options for ``url`` (environment < command line < longest matching prefix)."""
    proto = protocol_of(url)
    out = env_options(proto)
    with _lock:
        _load_env()
        out = merge(out, _cli)
        hits = sorted((p for p in _prefixes if url == p or url.startswith(p + "/")), key=len)
        for p in hits:
            out = merge(out, _prefixes[p])
    return out
