"""Planning a conversion: the spec, the frozen input list and its cut into work units.

The converter's inputs are enumerated once, sorted, and frozen in ``.plan/`` (so a resume, a worker, a Ray task
or another ``--part`` sees exactly the same list). Unit ``u`` is ``items[u*K:(u+1)*K]``; it names its shards and
commits them together. For local workers a unit may be cut further into fragments (:func:`plan_tasks`), prepared
in parallel and assembled into the unit's shards in order (:mod:`.fragments`), so that two workers share even a
set of one and a bit units.
"""
from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from ..format import manifest as mf
from ..format.bounded import load_json, parse_json
from ..format.limits import max_manifest_bytes
from ..format.outdir import PLAN_DIR, shared_write, shared_write_json
from ..format.shards import DEFAULT_MAX_BYTES, DEFAULT_MAX_COUNT
from ..util import seeded_hash64
from .converter import ConversionError, Converter, NothingToConvert, get_converter
from .curation import CurationOptions, first_by_hash, sequence_offsets
from .inputs import InputPolicy, Tally, bad_name_reason, printable

INPUTS_FILE = "inputs.json"


@dataclass
class ConvertSpec:
    """Everything a worker needs to convert one unit; plain data, so it pickles to processes and Ray."""

    source: str
    root: str | None
    out: str
    options: dict[str, Any] = field(default_factory=dict)
    curation: dict[str, Any] = field(default_factory=dict)
    samples_per_shard: int = DEFAULT_MAX_COUNT
    max_shard_bytes: int = DEFAULT_MAX_BYTES
    float_storage: str = "f16"
    zstd_level: int = 12
    items_per_unit: int | None = None
    #: keep exactly this many inputs, chosen by a seeded hash of their names (before anything is decoded)
    target_count: int | None = None
    target_seed: int = 0
    #: images above this many pixels are refused before decoding (None: limits.DEFAULT_MAX_PIXELS)
    max_pixels: int | None = None
    #: read links that leave the input folder (by default they are skipped and counted)
    follow_external_links: bool = False

    def fingerprint(self) -> dict[str, Any]:
        """What must match for a rerun to continue an unfinished conversion."""
        d = dataclasses.asdict(self)
        d.pop("out")
        d["root"] = str(Path(self.root).resolve()) if self.root else None
        return d


def converter_for(spec: ConvertSpec) -> Converter:
    cls = get_converter(spec.source)
    opts = cls.Options.from_json(spec.options)
    conv = cls(Path(spec.root) if spec.root else None, opts)
    conv.input_policy = InputPolicy(follow_external_links=spec.follow_external_links)
    return conv


def curation_for(cls: type[Converter], overrides: dict[str, Any]) -> CurationOptions:
    return CurationOptions.from_json({**cls.curation_defaults, **overrides})


class ItemList(Sequence[str]):
    """A plan's inputs in one buffer: their UTF-8 names joined by newlines (the bytes of ``.plan/items.txt``) and
    where each one starts. About 9 bytes an input beyond its name, where a list of Python strings costs ~60 more;
    and one object, so forked workers share its pages instead of copying them as they touch each string."""

    def __init__(self, body: bytes, count: int):
        self.body = body
        breaks = np.flatnonzero(np.frombuffer(body, np.uint8) == 10) if count else np.zeros(0, np.int64)
        if count and len(breaks) != count - 1:
            raise ValueError(f"{count} names expected, the buffer holds {len(breaks) + 1}")
        self._starts = np.concatenate([[0], breaks + 1]).astype(np.int64) if count else breaks
        self._ends = np.concatenate([breaks, [len(body)]]).astype(np.int64) if count else breaks

    @classmethod
    def of(cls, items: Sequence[str]) -> "ItemList":
        """From names without line breaks (the plan drops those as ``bad_name``)."""
        return cls("\n".join(items).encode("utf-8", "surrogateescape"), len(items))

    def __len__(self) -> int:
        return len(self._starts)

    def _one(self, i: int) -> str:
        return self.body[self._starts[i]:self._ends[i]].decode("utf-8", "surrogateescape")

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self._one(j) for j in range(*i.indices(len(self)))]
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(i)
        return self._one(i)

    def __eq__(self, other: object) -> bool:
        if isinstance(other, ItemList):
            return self.body == other.body
        return isinstance(other, Sequence) and list(self) == list(other)


@dataclass
class Plan:
    spec: ConvertSpec
    items: ItemList
    items_per_unit: int
    dropped_by_target: int = 0
    #: per unit, frames of each sequence in earlier units (so --stride ignores unit boundaries)
    seq_offsets: list[dict[str, int]] = field(default_factory=list)
    #: what enumerating the inputs skipped (counts against --strict) and ignored (macOS metadata, duplicate links)
    skipped: dict[str, dict] = field(default_factory=dict)
    ignored: dict[str, dict] = field(default_factory=dict)

    def unit_offsets(self, u: int) -> dict[str, int]:
        return self.seq_offsets[u] if self.seq_offsets else {}

    @property
    def num_units(self) -> int:
        return max(1, -(-len(self.items) // self.items_per_unit)) if len(self.items) else 0

    def unit_items(self, u: int) -> list[str]:
        return self.items[u * self.items_per_unit:(u + 1) * self.items_per_unit]

    def unit_size(self, u: int) -> int:
        return max(0, min(len(self.items), (u + 1) * self.items_per_unit) - u * self.items_per_unit)


def make_plan(spec: ConvertSpec, conv: Converter) -> Plan:
    """The sorted, checked and subsampled inputs, frozen as an :class:`ItemList`; the converter's own list of
    names is the only per-input Python object, and it is dropped once the plan is made."""
    items = list(conv.items())
    skipped, ignored = conv.input_report()
    bad = Tally()
    for it in items:  # names a converter found by its own means (bags, archives) pass the same check
        why = bad_name_reason(it)
        if why is not None:
            bad.add(printable(it), "bad_name", f"the name {why}")
    if len(bad):
        items = [it for it in items if bad_name_reason(it) is None]
        mf.merge_skips(skipped, bad.as_counts())
    if not items:
        raise NothingToConvert(nothing_found_message(spec, conv, skipped, ignored))
    ordered = getattr(conv, "ordered_items", False)
    if not ordered:
        items.sort()
    if _has_repeats(items, ordered):
        raise ConversionError(f"{spec.source}: duplicate inputs in enumeration")
    dropped = 0
    if spec.target_count is not None and spec.target_count < len(items):
        if spec.target_count < 0:
            raise ConversionError("--target-count must be >= 0")
        dropped = len(items) - spec.target_count
        items = _first_by_hash(items, spec.target_count, spec.target_seed)
    k = max(1, int(spec.items_per_unit or conv.items_per_unit or spec.samples_per_shard))
    plan = Plan(spec, ItemList.of(items), k, dropped_by_target=dropped, skipped=skipped, ignored=ignored)
    del items
    plan.seq_offsets = sequence_offsets((plan.unit_items(u) for u in range(plan.num_units)), conv.sequence_of)
    return plan


def _first_by_hash(items: list[str], n: int, seed: int) -> list[str]:
    """The ``n`` inputs first by ``(seeded hash, name)``, in their plan order."""
    hashes = np.fromiter((_hash_item(it, seed) for it in items), np.uint64, len(items))
    keep = first_by_hash(hashes, np.ones(len(items), bool), n, lambda rows: [items[int(r)] for r in rows])
    return [it for it, k in zip(items, keep) if k]


def _has_repeats(items: list[str], ordered: bool) -> bool:
    if not ordered:  # sorted: a repeat is its neighbour
        return any(a == b for a, b in zip(items, items[1:]))
    return len(set(items)) != len(items)


def nothing_found_message(spec: ConvertSpec, conv: Converter, skipped: dict, ignored: dict) -> str:
    """What was expected and what is there, for a conversion whose enumeration found no input."""
    where = spec.root or "(no input)"
    text = f"{where}: nothing to convert: {spec.source} expects {conv.expected_inputs()}"
    found = conv.describe_found()
    if found:
        text += f"; {found}"
    passed = {**skipped, **ignored}
    if passed:
        text += "; passed over: " + ", ".join(f"{v['count']} {r} (e.g. {v['examples'][0]})" if v["examples"] else
                                              f"{v['count']} {r}" for r, v in sorted(passed.items()))
    return text


def _hash_item(item: str, seed: int) -> int:
    return seeded_hash64(seed, item)


def _plan_paths(out: Path) -> tuple[Path, Path]:
    return out / PLAN_DIR / "plan.json", out / PLAN_DIR / "items.txt"


def _plan_record(plan: Plan) -> tuple[bytes, dict[str, Any]]:
    body = plan.items.body
    digest = hashlib.sha256(body).hexdigest()
    return body, {"spec": plan.spec.fingerprint(), "num_items": len(plan.items), "items_sha256": digest,
                  "items_per_unit": plan.items_per_unit, "num_units": plan.num_units}


def saved_plan_matches(out: Path, plan: Plan) -> bool:
    """True when ``out`` holds no plan yet or the same plan (a rerun continues it)."""
    pj, _ = _plan_paths(out)
    if not pj.exists():
        return True
    try:
        return plan_record_matches(pj.read_bytes(), plan)
    except OSError:
        return False


def plan_record_matches(raw: bytes, plan: Plan) -> bool:
    """True when ``raw`` (a saved ``plan.json``, local or remote) records this plan."""
    try:
        return parse_json(raw, "plan.json", max_bytes=max_manifest_bytes()) == _plan_record(plan)[1]
    except ValueError:
        return False


def save_or_check_plan(out: Path, plan: Plan) -> None:
    pj, pi = _plan_paths(out)
    body, record = _plan_record(plan)
    if pj.exists():
        try:
            old = load_json(pj, max_bytes=max_manifest_bytes(), what="plan")
        except ValueError:
            old = {}
        if old != record:
            diff = sorted(k for k in set(old) | set(record) if old.get(k) != record.get(k))
            raise ConversionError(
                f"{out} holds an unfinished conversion with different inputs or options ({', '.join(diff)} differ); "
                "rerun with the same arguments to finish it, or pass --overwrite to start again")
        return
    pj.parent.mkdir(parents=True, exist_ok=True)
    # --part processes may all make the plan at once: identical content, each through its own temporary file
    shared_write(pi, body)
    shared_write_json(out / PLAN_DIR / INPUTS_FILE, {"skipped": plan.skipped, "ignored": plan.ignored})
    shared_write_json(pj, record)  # last: the plan exists once all of it is on disk


def load_input_report(out: Path) -> tuple[dict[str, dict], dict[str, dict]]:
    """(skipped, ignored) recorded when the plan was made (the frozen enumeration's, for every part alike)."""
    try:
        data = load_json(out / PLAN_DIR / INPUTS_FILE, max_bytes=max_manifest_bytes(), what="input report")
        return dict(data.get("skipped") or {}), dict(data.get("ignored") or {})
    except (OSError, ValueError, AttributeError):
        return {}, {}


def parse_part(part: str | None) -> tuple[int, int] | None:
    if part is None:
        return None
    try:
        i, n = (int(x) for x in part.split("/"))
    except ValueError:
        raise ConversionError(f"--part must look like i/N (e.g. 0/4), got {part!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise ConversionError(f"--part {part}: need 0 <= i < N")
    return i, n



def iter_plan_items(out: Path) -> Iterable[str]:
    _, pi = _plan_paths(out)
    return pi.read_text().split("\n") if pi.exists() else []


#: a fragment holds at least this many inputs (below that, its fixed costs start to show)
MIN_FRAGMENT_ITEMS = 16
#: aim for this many tasks per process, so the last one to finish is short
TASKS_PER_PROCESS = 8


@dataclass(frozen=True)
class UnitTask:
    """A whole unit, run and committed by one process."""

    unit: int


@dataclass(frozen=True)
class FragmentTask:
    """Inputs ``[start, stop)`` of a unit's items, fragment ``index`` of ``count``."""

    unit: int
    index: int
    count: int
    start: int
    stop: int


def plan_tasks(plan: Plan, todo: list[int], processes: int, *, splittable: bool) -> list[UnitTask | FragmentTask]:
    """The tasks that run ``todo`` on ``processes`` processes, in plan order.

    Units are cut into near-equal fragments of at least :data:`MIN_FRAGMENT_ITEMS` inputs when that gives each
    process about :data:`TASKS_PER_PROCESS` tasks; ``splittable=False`` (a converter that reads across the inputs
    of a unit, e.g. batched model inference) keeps units whole, as does a unit of a single input.
    """
    total = sum(plan.unit_size(u) for u in todo)
    size = max(MIN_FRAGMENT_ITEMS, -(-total // max(1, processes * TASKS_PER_PROCESS)))
    tasks: list[UnitTask | FragmentTask] = []
    for u in todo:
        n = plan.unit_size(u)
        count = -(-n // size) if splittable else 1
        if count <= 1:
            tasks.append(UnitTask(u))
            continue
        bounds = [n * f // count for f in range(count + 1)]
        tasks += [FragmentTask(u, f, count, bounds[f], bounds[f + 1]) for f in range(count)]
    return tasks
