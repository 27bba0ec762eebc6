"""The one base class of the failures a user causes and can fix: a missing or malformed input, a refused
option, an output that may not be written. The CLI catches it once and prints ``error: <message>`` (exit 2)
without a traceback; anything else is a bug and keeps its traceback."""
from __future__ import annotations


class DefmError(Exception):
    """A user-facing failure; its message names the file (or option) and the reason."""
