"""Parsing a file a user handed us, within bounds: its size before it is read, its nesting and (YAML) alias
expansion before anything is built from it, and values quoted into error messages cut short.

Every JSON and YAML document the package reads from data or from a user's file (manifests, mixtures, configs,
model exports, safetensors headers, converters' metadata) goes through :func:`parse_json` / :func:`parse_yaml`
or the file readers :func:`load_json` / :func:`load_yaml`; the limits are in :mod:`.limits` (FORMAT.md,
"Reading safely"). A refused document raises the caller's error class (default :class:`ParseError`) with one line
that names the file and the reason, never ``RecursionError`` or ``MemoryError``.
"""
from __future__ import annotations

import json
import os
import reprlib
import stat
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DefmError
from .. import storage
from .limits import MAX_CONFIG_BYTES, MAX_NESTING, MAX_YAML_NODES


class ParseError(DefmError, ValueError):
    """A file or document refused before or while it was parsed; the message names it and says why."""


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxtuple, _REPR.maxdict, _REPR.maxset = 2, 4, 4, 4, 4
_REPR.maxstring, _REPR.maxother, _REPR.maxlong = 40, 40, 40


def short_repr(value: Any, limit: int = 80) -> str:
    """``repr(value)`` for an error message: bounded in work and length whatever the value holds (an alias bomb,
    a 10 000-digit number, a megabyte string), on one line."""
    try:
        text = _REPR.repr(value)
    except Exception:  # noqa: BLE001 - a value whose own __repr__ fails still gets a message
        text = f"<{type(value).__name__}>"
    return one_line(text, limit)


def one_line(text: str, limit: int = 160) -> str:
    """``text`` on one line, cut to ``limit`` characters."""
    text = " ".join(text.split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


def read_bounded(path: str | os.PathLike, limit: int, *, what: str = "file",
                 error: type[Exception] = ParseError) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes; larger files, FIFOs and devices are refused
    before anything is read (a file that grows while it is read is refused at ``limit + 1`` bytes)."""
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise error(f"{p}: no such {what}") from None
    except OSError as e:
        raise error(f"{p}: cannot read ({e.strerror or e})") from None
    if not stat.S_ISREG(st.st_mode):
        raise error(f"{p}: not a regular file")
    if st.st_size > limit:
        raise error(f"{p}: {st.st_size} bytes, over the {limit}-byte limit for a {what}")
    try:
        with open(p, "rb") as f:
            data = f.read(st.st_size + 1)  # (not limit + 1: read(n) allocates n bytes first)
    except OSError as e:
        raise error(f"{p}: cannot read ({e.strerror or e})") from None
    if len(data) > st.st_size:  # it grew while being read: read no more than the limit allows
        with open(p, "rb") as f:
            data = f.read(limit + 1)
        if len(data) > limit:
            raise error(f"{p}: over the {limit}-byte limit for a {what}")
    return data


def read_location(location: str | os.PathLike, limit: int, *, what: str = "file",
                  error: type[Exception] = ParseError, cached: bool = True) -> bytes:
    """:func:`read_bounded` for a path or a URL: a remote object's size is asked for before it is fetched, into
    the node's metadata cache (:func:`defm_data.storage.local_copy`) or, ``cached=False``, straight into memory."""
    if not storage.is_remote(location):
        return read_bounded(storage.local_path(location), limit, what=what, error=error)
    where = storage.display(location)
    try:
        size = storage.size_of(location)
        if size > limit:
            raise error(f"{where}: {size} bytes, over the {limit}-byte limit for a {what}")
        if not cached:
            from ..storage import fs

            return fs.read_bytes(str(location))
        local = storage.local_copy(location)
    except storage.ObjectNotFound:
        raise error(f"{where}: no such {what}") from None
    except storage.StorageError as e:
        raise error(str(e)) from None
    return read_bounded(local, limit, what=what, error=error)


def check_size(data: bytes | str, where: str, limit: int, what: str = "document",
               error: type[Exception] = ParseError) -> None:
    if len(data) > limit:
        raise error(f"{where}: {len(data)} bytes, over the {limit}-byte limit for a {what}")


def nesting_depth(obj: Any, limit: int) -> int:
    """How deeply lists and dicts nest in ``obj`` (a scalar: 0), counted without recursion; stops once past
    ``limit`` (returns ``limit + 1``). Shared containers are visited once per path, which the callers' documents
    (parsed JSON, YAML with its aliases already bounded) keep small."""
    deepest = 0
    stack: list[tuple[Any, int]] = [(obj, 1)]
    while stack:
        node, depth = stack.pop()
        if isinstance(node, dict):
            children = node.values()
        elif isinstance(node, list):
            children = node
        else:
            continue
        if depth > limit:
            return limit + 1
        deepest = max(deepest, depth)
        stack.extend((c, depth + 1) for c in children if isinstance(c, (dict, list)))
    return deepest


def parse_json(data: bytes | str, where: str, *, max_bytes: int = MAX_CONFIG_BYTES, max_depth: int = MAX_NESTING,
               what: str = "JSON document", error: type[Exception] = ParseError) -> Any:
    """A JSON document of at most ``max_bytes`` whose containers nest at most ``max_depth`` deep."""
    check_size(data, where, max_bytes, what, error)
    try:
        obj = json.loads(data)
    except RecursionError:
        raise error(f"{where}: not valid JSON (nested deeper than {max_depth} levels)") from None
    except ValueError as e:  # bad UTF-8, bad JSON, an integer of more than 4300 digits
        raise error(f"{where}: not valid JSON ({type(e).__name__}: {one_line(str(e))})") from None
    opener = (b"[", b"{") if isinstance(data, bytes) else ("[", "{")
    if data.count(opener[0]) + data.count(opener[1]) > max_depth and nesting_depth(obj, max_depth) > max_depth:
        raise error(f"{where}: nested deeper than {max_depth} levels")
    return obj


def load_json(path: str | os.PathLike, *, max_bytes: int = MAX_CONFIG_BYTES, max_depth: int = MAX_NESTING,
              what: str = "JSON file", error: type[Exception] = ParseError) -> Any:
    """:func:`parse_json` of a file, its size checked before it is read."""
    data = read_bounded(path, max_bytes, what=what, error=error)
    return parse_json(data, str(path), max_bytes=max_bytes, max_depth=max_depth, what=what, error=error)


def _node_shape(root: Any, max_nodes: int, max_depth: int) -> str | None:
    """Why a composed YAML node graph is refused (None: it is not): more than ``max_nodes`` values once every
    alias is expanded, containers nested deeper than ``max_depth``, or an alias inside itself. Each node is
    visited once (aliases share their node), so this costs the document's size, not its expansion."""
    import yaml

    done: dict[int, tuple[int, int]] = {}  # id(node) -> (expanded values, depth)
    active: set[int] = set()
    stack: list[tuple[Any, bool]] = [(root, False)]
    while stack:
        node, children_done = stack.pop()
        key = id(node)
        if isinstance(node, yaml.ScalarNode):
            done[key] = (1, 0)
            continue
        kids = ([c for pair in node.value for c in pair] if isinstance(node, yaml.MappingNode) else list(node.value))
        if not children_done:
            if key in done:
                continue
            active.add(key)
            stack.append((node, True))
            for c in kids:
                if id(c) in active:
                    return "an alias refers to the collection that contains it"
                if id(c) not in done:
                    stack.append((c, False))
            continue
        active.discard(key)
        count = 1 + sum(done[id(c)][0] for c in kids)
        depth = 1 + max((done[id(c)][1] for c in kids), default=0)
        if count > max_nodes:
            return f"more than {max_nodes} values once its aliases are expanded"
        if depth > max_depth:
            return f"nested deeper than {max_depth} levels"
        done[key] = (count, depth)
    return None


_FLOW_STEP = np.zeros(256, np.int32)
_FLOW_STEP[[ord("["), ord("{")]] = 1
_FLOW_STEP[[ord("]"), ord("}")]] = -1


def _flow_nesting(text: bytes | str) -> int:
    """The deepest run of unclosed ``[``/``{`` in ``text``, brackets inside quoted strings included (so an upper
    bound of a YAML document's flow nesting), in one vectorised pass."""
    opened = text.count(b"[" if isinstance(text, bytes) else "[") + text.count(b"{" if isinstance(text, bytes) else "{")
    if opened == 0:
        return 0
    raw = np.frombuffer(text if isinstance(text, bytes) else text.encode("utf-8", "surrogatepass"), np.uint8)
    return int(np.cumsum(_FLOW_STEP[raw]).max())


def parse_yaml(text: bytes | str, where: str, *, max_bytes: int = MAX_CONFIG_BYTES, max_depth: int = MAX_NESTING,
               max_nodes: int = MAX_YAML_NODES, what: str = "YAML document",
               error: type[Exception] = ParseError) -> Any:
    """``yaml.safe_load`` of a document of at most ``max_bytes``, refused before anything is built when it nests
    deeper than ``max_depth`` or its aliases expand to more than ``max_nodes`` values (a "billion laughs")."""
    import yaml

    check_size(text, where, max_bytes, what, error)
    if _flow_nesting(text) > max_depth:  # PyYAML's scanner slows down with every open bracket: refuse first
        raise error(f"{where}: refused, nested deeper than {max_depth} levels")
    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)(text)  # libyaml's parser: ~10x the pure-Python one
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        why = _node_shape(node, max_nodes, max_depth)
        if why is not None:
            raise error(f"{where}: refused, {why}")
        return loader.construct_document(node)
    except error:
        raise
    except RecursionError:
        raise error(f"{where}: not valid YAML (nested deeper than {max_depth} levels)") from None
    except (yaml.YAMLError, ValueError) as e:  # ValueError: an integer past Python's 4300-digit conversion limit
        raise error(f"{where}: not valid YAML ({one_line(str(e), 300)})") from None
    finally:
        loader.dispose()


def load_yaml(path: str | os.PathLike, *, max_bytes: int = MAX_CONFIG_BYTES, max_depth: int = MAX_NESTING,
              max_nodes: int = MAX_YAML_NODES, what: str = "YAML file", error: type[Exception] = ParseError) -> Any:
    """:func:`parse_yaml` of a file, its size checked before it is read."""
    data = read_bounded(path, max_bytes, what=what, error=error)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{path}: not valid YAML (not UTF-8 at byte {e.start})") from None
    return parse_yaml(text, str(path), max_bytes=max_bytes, max_depth=max_depth, max_nodes=max_nodes, what=what,
                      error=error)
