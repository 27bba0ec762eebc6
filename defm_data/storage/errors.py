"""Storage failures a user can act on. Every message is redacted (no credentials, no signed query strings)."""
from __future__ import annotations

from ..errors import DefmError


class StorageError(DefmError, OSError):
    """A remote operation that failed for good (after the retries) or was refused; the message names the URL."""

    def __init__(self, message: str):
        from .redact import redact

        super().__init__(redact(message))

    def __str__(self) -> str:  # OSError's own str() would prefix errno fields
        return self.args[0] if self.args else ""


class ObjectNotFound(StorageError, FileNotFoundError):
    """The object (shard, manifest, index) does not exist."""


class ReadOnlyLocation(StorageError):
    """A write to a location that is served read-only (``https://``)."""


class ObjectChanged(StorageError):
    """An object whose content is not the version a set's manifest describes (the set was replaced or edited)."""
