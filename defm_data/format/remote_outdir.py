"""Output prefixes of sets on object storage: what a command may delete there, and how a replacement goes in.

The counterpart of :mod:`.outdir` for ``s3://``, ``gs://`` and ``az://`` outputs, where there is no rename:

* :func:`inspect_output` classifies a prefix as :func:`defm_data.format.outdir.inspect_output` does a folder, so a
  remote ``--out`` follows the local rule exactly: a prefix holding objects that are neither a finished set of this
  tool nor an unfinished conversion is someone else's, and is refused with or without ``--overwrite``.
* :func:`owned_objects` are the only objects ever removed: those the set's own manifest, unit records and plan
  name, and the shards of its plan's units that a crash left before their record. Nothing else is ever listed.
* A replacement (``--overwrite`` of a finished set) is built complete under :func:`staging_url`, a hidden folder
  inside the set's own prefix (write access to the prefix is all it needs), while the old set stays untouched
  and readable. :func:`swap_in` then copies it over the old set server-side, manifest last. From the removal of
  the old manifest until the new one lands, readers find no set, never a mixed one.
* The swap first records what it replaces (``.defm-staging/swap.json``). A swap cut short (``kill -9``, a store
  that stops answering) is finished from that record by :func:`finish_interrupted_swap`, which every writer to
  the prefix calls first: at every moment one complete set exists, the old one or the staged new one.
"""
from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Iterable

from .. import storage
from ..storage import fs as rfs
from .bounded import ParseError, parse_json
from .limits import max_manifest_bytes
from .manifest import FORMAT_NAME, MANIFEST_NAME
from .outdir import (PLAN_DIR, PLAN_FILES, UNIT_FILE, UNITS_DIR, OutputError, OutputState, named_by, plain_name,
                     unit_shard_names)

#: the folder, inside the set's prefix, where a replacement is built
STAGING_PREFIX = ".defm-staging"
#: written into the staging folder before a swap touches the old set: what it removes and what it copies
SWAP_RECORD = "swap.json"
COPY_CONCURRENCY = 8


def staging_url(url: str) -> str:
    return str(storage.join(url, STAGING_PREFIX))


def set_listing(url: str) -> dict[str, int]:
    """The objects under ``url`` (relative name → size), its staging folder left out."""
    return {k: v for k, v in rfs.list_objects(url).items() if not k.startswith(f"{STAGING_PREFIX}/")}


def read_record(url: str, size: int | None = None) -> Any:
    """A JSON record this tool writes under a prefix (manifest, plan, unit or swap record), parsed within the
    manifest's size and nesting bounds; None when it is missing, too large or not JSON (``size``: its size from a
    listing, else asked for first). A store that fails for good still raises."""
    try:
        n = storage.size_of(url) if size is None else size
        if n > max_manifest_bytes():
            return None
        return parse_json(rfs.read_bytes(url), storage.display(url), max_bytes=max_manifest_bytes())
    except (ParseError, storage.ObjectNotFound):
        return None


def describe_objects(listing: dict[str, int], limit: int = 5) -> str:
    """``3 objects: a.jpg, notes/x.txt, old.tar`` — what a prefix holds, for a refusal."""
    names = sorted(listing)
    shown = ", ".join(names[:limit]) + (", ..." if len(names) > limit else "")
    return f"{len(names)} object{'' if len(names) == 1 else 's'}: {shown}"


def inspect_output(url: str, listing: dict[str, int]) -> OutputState:
    """What the prefix ``url`` holds (``listing``: :func:`set_listing`): ``empty`` (an object store has no empty
    folders, so a missing prefix is empty too), ``finished`` (this tool's manifest), ``unfinished`` (a conversion's
    plan or unit records) or ``foreign`` (anything else: the objects are someone else's)."""
    if not listing:
        return OutputState("empty")
    if MANIFEST_NAME in listing:
        m = read_record(str(storage.join(url, MANIFEST_NAME)))
        if isinstance(m, dict) and m.get("format") == FORMAT_NAME:
            return OutputState("finished")
    if any(n.startswith((f"{PLAN_DIR}/", f"{UNITS_DIR}/")) for n in listing):
        return OutputState("unfinished")
    return OutputState("foreign", describe_objects(listing))


def owned_objects(url: str, listing: dict[str, int]) -> list[str]:
    """Names (relative to ``url``) of the objects this tool wrote into the set at ``url``, as its own records name
    them, among ``listing``: the manifest, its index and shards; the plan; every unit record, its index rows and
    shards; the shards of the plan's units that have no record yet."""
    names: set[str] = set()
    if MANIFEST_NAME in listing:
        names.add(MANIFEST_NAME)
        names.update(named_by(read_record(str(storage.join(url, MANIFEST_NAME))), index=True))
    names.update(f"{PLAN_DIR}/{n}" for n in PLAN_FILES)
    is_unit_shard = unit_shard_names(read_record(str(storage.join(url, f"{PLAN_DIR}/plan.json")))
                                     if f"{PLAN_DIR}/plan.json" in listing else None)
    names.update(n for n in listing if is_unit_shard(n))
    for rel in listing:
        unit = rel[len(UNITS_DIR) + 1:] if rel.startswith(f"{UNITS_DIR}/") else ""
        if UNIT_FILE.fullmatch(unit):
            names.add(rel)
            if unit.endswith(".json"):
                names.update(named_by(read_record(str(storage.join(url, rel)))))
    return sorted(n for n in names if n in listing)


def _removal_order(names: Iterable[str]) -> list[str]:
    """The manifest first (readers stop trusting the set), the records and the plan last (until then they name
    what is still there, so a removal cut short can be finished)."""
    def rank(n: str) -> tuple[int, str]:
        if n == MANIFEST_NAME:
            return 0, n
        if n.startswith(f"{UNITS_DIR}/") and n.endswith(".json"):
            return 2, n
        if n.startswith(f"{PLAN_DIR}/"):
            return 3 + (n == f"{PLAN_DIR}/plan.json"), n
        return 1, n
    return sorted(set(names), key=rank)


def remove_owned_objects(url: str, listing: dict[str, int] | None = None) -> list[str]:
    """Remove the objects :func:`owned_objects` names (and nothing else); returns their names."""
    names = _removal_order(owned_objects(url, set_listing(url) if listing is None else listing))
    for n in names:
        rfs.remove(str(storage.join(url, n)))
    return names


def swap_in(staged: str, url: str) -> None:
    """Replace the set at ``url`` by the complete set built at ``staged`` (its :func:`staging_url`).

    Objects under ``url`` that are not the old set's stay; one that a new object would replace is refused before
    anything is touched."""
    staged_listing = rfs.list_objects(staged)
    new = owned_objects(staged, staged_listing)
    if MANIFEST_NAME not in new:
        raise OutputError(f"{storage.display(staged)}: the new set has no manifest; {storage.display(url)} was left "
                          "as it was")
    listing = set_listing(url)
    old = owned_objects(url, listing)
    clash = [n for n in new if n in listing and n not in old]
    if clash:
        raise OutputError(f"{storage.display(url)}/{clash[0]}: not an object of the old set, and the new set has "
                          f"one of that name; {storage.display(url)} was left as it was (the new set is in "
                          f"{storage.display(staged)})")
    rfs.put_bytes(str(storage.join(staged, SWAP_RECORD)),
                  json.dumps({"old": old, "new": new}, indent=1).encode())
    _swap(staged, url, old, new, staged_listing, listing)


def finish_interrupted_swap(url: str) -> bool:
    """Finish a :func:`swap_in` into ``url`` that was cut short; True when there was one."""
    staged = staging_url(url)
    record = read_record(str(storage.join(staged, SWAP_RECORD)))
    if record is None:
        return False
    old, new = (record.get(k) if isinstance(record, dict) else None for k in ("old", "new"))
    if not (isinstance(old, list) and isinstance(new, list) and all(plain_name(n) for n in old + new)):
        raise OutputError(f"{storage.display(staged)}/{SWAP_RECORD}: not a swap record this tool wrote; remove it "
                          "to go on")
    _swap(staged, url, old, new, rfs.list_objects(staged), set_listing(url))
    return True


def _swap(staged: str, url: str, old: list[str], new: list[str], staged_now: dict[str, int],
          present: dict[str, int]) -> None:
    """Remove the old set's objects that the new set does not replace, copy the new ones over, manifest last,
    then remove the staged set and the swap record (``staged_now``, ``present``: the two listings as the swap
    starts). Every step can be redone after a crash."""
    if MANIFEST_NAME in staged_now:  # else the new manifest was copied and the staged set already half removed
        for n in _removal_order([n for n in old if n not in new or n == MANIFEST_NAME]):
            if n in present:
                rfs.remove(str(storage.join(url, n)))
        copies = [n for n in new if n != MANIFEST_NAME]
        with ThreadPoolExecutor(max_workers=COPY_CONCURRENCY) as pool:
            for f in [pool.submit(rfs.copy_object, str(storage.join(staged, n)), str(storage.join(url, n)))
                      for n in copies]:
                f.result()
        rfs.copy_object(str(storage.join(staged, MANIFEST_NAME)), str(storage.join(url, MANIFEST_NAME)))
    elif MANIFEST_NAME not in present:
        raise OutputError(f"neither {storage.display(staged)} nor {storage.display(url)} has a manifest: the swap "
                          "record names a set that is no longer there; nothing was removed")
    for n in _removal_order(new):
        if n in staged_now:
            rfs.remove(str(storage.join(staged, n)))
    rfs.remove(str(storage.join(staged, SWAP_RECORD)))
