"""The JSON documents the tools write beside their data (a set's manifest, stats.json, a curation selection's
selection.json), read back with their ``format`` checked; every failure names the file and the reason."""
from __future__ import annotations

import json
import os
from typing import Any

from .. import storage
from ..errors import DefmError


def read_json_document(location: str | os.PathLike, format_name: str, error: type[DefmError], *,
                       hint: str = "") -> dict[str, Any]:
    """The JSON object at ``location`` (a path or URL) whose ``format`` is ``format_name``, else ``error``;
    ``hint`` follows the message of a wrong format (what file was expected)."""
    where = storage.display(location)
    try:
        data = storage.local_copy(location).read_bytes()
    except (OSError, storage.StorageError) as e:
        raise error(f"{where}: unreadable ({e})") from e
    try:
        doc = json.loads(data)
    except (ValueError, RecursionError) as e:
        raise error(f"{where}: not valid JSON ({e})") from e
    if not isinstance(doc, dict) or doc.get("format") != format_name:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise error(f"{where}: format is {got!r}, expected {format_name!r}{hint}")
    return doc
