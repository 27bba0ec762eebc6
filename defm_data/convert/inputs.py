"""Enumerating a converter's input files: one policy for links, metadata files and odd names.

Every converter finds its inputs through :meth:`Converter.rel_items` (a glob relative to the input root), which
walks the tree with :class:`InputTree`:

* **links inside the root** are followed, file links and linked sub-folders alike; two names for one file
  keep the first (sorted) and count the other as ``same_file`` (ignored);
* **links leaving the root** are skipped (``link_outside_root``) unless ``--follow-external-links`` is given;
* **dangling links** (``dangling_link``) and **link loops** (``link_loop``) are skipped and counted;
* **macOS metadata** (``._*`` AppleDouble files, ``.DS_Store``) is ignored and counted as ``macos_metadata``;
* **names** with a newline or bytes that are not UTF-8 are skipped (``bad_name``): they cannot be written to the
  plan or the manifest, and one such file must not refuse the conversion;
* a folder that cannot be listed is skipped (``unreadable_folder``), and so is a FIFO, socket or device named like
  an input (``not_a_file``): opening one would block.

Only entries the glob would have matched are counted, so a `._x.png` beside a ``*.npy`` pattern stays silent.
Skips count against ``--strict``; ignored entries do not. Both go into the manifest.
"""
from __future__ import annotations

import fnmatch
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from ..format.manifest import MAX_EXAMPLES

#: names macOS writes beside copied files: never depth, whatever their suffix says
MACOS_METADATA = (".DS_Store",)
APPLEDOUBLE_PREFIX = "._"
#: how many entries the "what was found" census looks at before it stops counting
CENSUS_LIMIT = 200_000


@dataclass(frozen=True)
class InputPolicy:
    """How links leaving the input root are treated (the rest of the policy is fixed)."""

    follow_external_links: bool = False


@dataclass
class Tally:
    """Counts by reason with a few example paths, in the manifest's ``skipped`` shape."""

    entries: dict[str, tuple[str, str]] = field(default_factory=dict)  # path -> (reason, detail)

    def add(self, path: str, reason: str, detail: str) -> None:
        self.entries.setdefault(path, (reason, detail))

    def as_counts(self) -> dict[str, dict]:
        out: dict[str, dict] = {}
        for path in sorted(self.entries):
            reason, detail = self.entries[path]
            slot = out.setdefault(reason, {"count": 0, "examples": []})
            slot["count"] += 1
            if len(slot["examples"]) < MAX_EXAMPLES:
                slot["examples"].append(f"{path}: {detail}" if detail else path)
        return out

    def __len__(self) -> int:
        return len(self.entries)


def printable(name: str) -> str:
    """A name as it can be shown and stored: undecodable bytes as ``\\xNN``, control characters escaped."""
    raw = os.fsencode(name)
    text = raw.decode("utf-8", errors="backslashreplace")
    return text.encode("unicode_escape").decode("ascii") if not text.isprintable() else text


def bad_name_reason(name: str) -> str | None:
    if "\n" in name or "\r" in name:
        return "contains a line break"
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        return "is not valid UTF-8"
    return None


def _is_metadata(name: str) -> bool:
    return name in MACOS_METADATA or name.startswith(APPLEDOUBLE_PREFIX)


def _components(pattern: str) -> list[str]:
    return [c for c in pattern.split("/") if c not in ("", ".")]


def _closure(states: frozenset[int], comps: list[str]) -> frozenset[int]:
    """Add the states reached by letting each ``**`` match zero folders."""
    out = set(states)
    todo = list(states)
    while todo:
        i = todo.pop()
        if i < len(comps) and comps[i] == "**" and i + 1 not in out:
            out.add(i + 1)
            todo.append(i + 1)
    return frozenset(out)


class InputTree:
    """The files of one input root, found by glob patterns under the documented link policy.

    Patterns are pathlib-style (``*``, ``?``, ``[...]`` within a name, ``**`` for any number of folders; case
    sensitive; hidden names match ``*``). The walk descends only into folders a pattern can still match.
    """

    def __init__(self, root: Path, policy: InputPolicy | None = None):
        self.root = Path(root)
        self.real_root = os.path.realpath(self.root)
        self.policy = policy or InputPolicy()
        self.skipped = Tally()
        self.ignored = Tally()

    # -- the policy --------------------------------------------------------------------------------------
    def _inside_root(self, real: str) -> bool:
        return real == self.real_root or real.startswith(self.real_root.rstrip(os.sep) + os.sep)

    def _follow(self, rel: str, entry: os.DirEntry, ancestors: frozenset[str]) -> tuple[str, str] | None:
        """(real path, "file" | "dir") of a link to follow, or None when it is skipped (and counted)."""
        target = os.path.realpath(entry.path)
        if not os.path.exists(target):
            where = printable(os.readlink(entry.path))
            self.skipped.add(rel, "dangling_link", f"link to {where}, which does not exist")
            return None
        if not self._inside_root(target) and not self.policy.follow_external_links:
            self.skipped.add(rel, "link_outside_root", f"link to {printable(target)}, outside the input folder "
                                                       "(pass --follow-external-links to read it)")
            return None
        if os.path.isdir(target):
            if target in ancestors:
                self.skipped.add(rel, "link_loop", f"link to {printable(target)}, a folder above it (a loop)")
                return None
            return target, "dir"
        return target, "file"

    # -- matching -------------------------------------------------------------------------------------------
    def glob(self, pattern: str, *, base: Path | None = None) -> list[str]:
        """Sorted paths, relative to the root, of the files under ``base`` (default the root) matching ``pattern``."""
        comps = _components(pattern)
        start = Path(base) if base is not None else self.root
        if not comps or not start.is_dir():
            return []
        prefix = os.path.relpath(start, self.root)
        prefix = "" if prefix == "." else prefix
        real_start = os.path.realpath(start)
        plain: list[str] = []
        linked: list[tuple[str, str]] = []  # (relative path, real path) of files reached through a link
        self._walk(str(start), real_start, prefix, comps, _closure(frozenset({0}), comps), frozenset({real_start}),
                   False, plain, linked)
        if not linked:
            return sorted(plain)
        # a file reached through a link may also be reachable under its own name: keep one name per file
        by_name = set(plain)
        first_of: dict[str, str] = {}
        kept = list(plain)
        for rel, real in sorted(linked):
            own = os.path.relpath(real, self.real_root) if self._inside_root(real) else None
            first = own if own in by_name else first_of.setdefault(real, rel)
            if first != rel:
                self.ignored.add(rel, "same_file", f"the same file as {first}")
                continue
            kept.append(rel)
        return sorted(kept)

    def _walk(self, folder: str, real_folder: str, rel_folder: str, comps: list[str], states: frozenset[int],
              ancestors: frozenset[str], via_link: bool, plain: list[str], linked: list[tuple[str, str]]) -> None:
        try:
            with os.scandir(folder) as it:
                entries = list(it)  # the result is sorted once at the end
        except OSError as e:
            self.skipped.add(printable(rel_folder or "."), "unreadable_folder", e.strerror or str(e))
            return
        n = len(comps)
        for entry in entries:
            name = entry.name
            as_file = any(i + 1 == n and comps[i] != "**" and fnmatch.fnmatchcase(name, comps[i]) for i in states)
            nxt = {i if comps[i] == "**" else i + 1 for i in states
                   if i < n and (comps[i] == "**" or (i + 1 < n and fnmatch.fnmatchcase(name, comps[i])))}
            if not (as_file or nxt):
                continue
            rel = f"{rel_folder}/{name}" if rel_folder else name
            why = bad_name_reason(name)
            if why is not None:
                self.skipped.add(printable(rel), "bad_name", f"the name {why}")
                continue
            if _is_metadata(name):
                self.ignored.add(rel, "macos_metadata", "")
                continue
            try:
                if entry.is_symlink():
                    followed = self._follow(rel, entry, ancestors)
                    if followed is None:
                        continue
                    real, kind, through_link = followed[0], followed[1], True
                else:
                    real = os.path.join(real_folder, name)
                    kind = "dir" if entry.is_dir(follow_symlinks=False) else "file" if entry.is_file() else "other"
                    through_link = via_link
            except OSError as e:
                self.skipped.add(rel, "unreadable", e.strerror or str(e))
                continue
            if kind == "other" and as_file:  # a FIFO or device would block or stream forever when opened
                self.skipped.add(rel, "not_a_file", "a FIFO, socket or device, not a regular file")
            elif kind == "file" and as_file:
                if through_link:
                    linked.append((rel, real))
                else:
                    plain.append(rel)
            elif kind == "dir" and nxt:
                self._walk(entry.path, real, rel, comps, _closure(frozenset(nxt), comps), ancestors | {real},
                           through_link, plain, linked)

    # -- reports -------------------------------------------------------------------------------------------
    def census(self, limit: int = CENSUS_LIMIT) -> str:
        """What the root holds, for a "nothing matched" message: file counts by suffix, with an example."""
        counts: Counter[str] = Counter()
        example: dict[str, str] = {}
        seen = 0
        for dirpath, dirnames, filenames in os.walk(self.root, followlinks=False):
            dirnames.sort()
            for name in sorted(filenames):
                seen += 1
                if seen > limit:
                    break
                if _is_metadata(name):
                    continue
                suffix = Path(name).suffix.lower() or "(no suffix)"
                counts[suffix] += 1
                example.setdefault(suffix, printable(os.path.relpath(os.path.join(dirpath, name), self.root)))
            if seen > limit:
                break
        if not counts:
            return "the folder holds no files"
        parts = [f"{n} {suf} file{'s' if n != 1 else ''} (e.g. {example[suf]})" for suf, n in counts.most_common(4)]
        more = len(counts) - 4
        text = "found " + ", ".join(parts) + (f" and {more} other kinds" if more > 0 else "")
        return text + (f" (counted the first {limit} files)" if seen > limit else "")

