"""The JSON documents the tools write beside their data (a set's manifest, stats.json, a curation selection's
selection.json), read back with their ``format`` checked; every failure names the file and the reason.

Read within the bounds of :mod:`.bounded`: the size before a byte is read (a URL's asked for first), the nesting
before anything trusts the object, and a wrong ``format`` quoted short."""
from __future__ import annotations

import os
from typing import Any

from .. import storage
from ..errors import DefmError
from .bounded import parse_json, read_location, short_repr
from .limits import max_manifest_bytes


def read_json_document(location: str | os.PathLike, format_name: str, error: type[DefmError], *,
                       hint: str = "", max_bytes: int | None = None) -> dict[str, Any]:
    """The JSON object at ``location`` (a path or URL) whose ``format`` is ``format_name``, else ``error``;
    ``hint`` follows the message of a wrong format (what file was expected). ``max_bytes``: the size limit
    (default: the manifest limit, ``DEFM_MAX_MANIFEST_BYTES``)."""
    where = storage.display(location)
    limit = max_manifest_bytes() if max_bytes is None else max_bytes
    what = f"{format_name} document (DEFM_MAX_MANIFEST_BYTES raises the limit)"
    doc = parse_json(read_location(location, limit, what=what, error=error), where, max_bytes=limit, what=what,
                     error=error)
    if not isinstance(doc, dict) or doc.get("format") != format_name:
        got = short_repr(doc.get("format")) if isinstance(doc, dict) else type(doc).__name__
        raise error(f"{where}: format is {got}, expected {format_name!r}{hint}")
    return doc
