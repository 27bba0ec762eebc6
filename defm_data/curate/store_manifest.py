"""The embedding store on disk: what ``defm-data embed`` writes and what :mod:`.store` reads (FORMAT.md,
"An embedding store").

A store is a folder::

    STORE/plan.json                      what the store is of: written first, checked by every run and part
    STORE/parts/part-000000.parquet      one per input shard: source, key, embedding fixed_size_list<f16|f32>[D]
    STORE/parts/part-000000.json         that part's record (rows, bytes, sha256, skips): its commit marker
    STORE/manifest.json                  written once every part has its record: the store is complete
    STORE/.defm-lock                     the fcntl lock of the runs writing into it

``plan.json`` and ``manifest.json`` share the description of what was embedded: the ``embedder`` (its digest —
the sha256 of the encoder's weights, or of the descriptor's definition — preset, input size, input order, resize
mode, resampling, dim), the ``dtype``, the ``compute`` settings that could change a bit of the result (batch size,
device type), and the ``inputs``: the mixture's sources in order, each with its sets in order and each set's
shards (path in the set, samples, sha256) — the contents, so a set that changed makes the store stale while a set
that only moved does not. ``parts`` lists, in input order, which part holds which shard.

The manifest adds ``dim``, ``num_rows``, ``skipped`` (samples that could not be read, by reason) and each part's
``rows``, ``bytes`` and ``sha256``; its ``digest`` (over all of that, locations excluded) names the store's
embeddings. Nothing in either file depends on the time or on how the work was spread, so the same inputs give the
same bytes whatever the workers, parts or executor.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path
from typing import Any, Mapping, Sequence

import pyarrow as pa

from .. import __version__, storage
from ..errors import DefmError
from ..format.manifest import INDEX_NAME, load_manifest

STORE_FORMAT = "defm-embedding-store"
PLAN_FORMAT = "defm-embedding-store-plan"
STORE_VERSION = 1
PLAN_NAME = "plan.json"
MANIFEST_NAME = "manifest.json"
PARTS_DIR = "parts"
DTYPES = ("float16", "float32")
#: the widest embedding a store or an import may hold (DINOv2's ViT-g has 1536; a thumbnail at most 16384)
MAX_DIM = 1 << 16
#: the largest manifest or plan read (a 60 M-sample mixture's plan is a few tens of MB)
MAX_JSON_BYTES = 1 << 28
PART_NAME = re.compile(r"part-(\d{6})\.(parquet|json)")
PART_METADATA_KEY = b"defm_embedding_part"


class StoreError(DefmError, ValueError):
    """An embedding store (or imported embeddings) that cannot be used as asked; the message names the file."""


def part_names(i: int) -> tuple[str, str]:
    """(Parquet file, record) of part ``i``, relative to the store."""
    return f"{PARTS_DIR}/part-{i:06d}.parquet", f"{PARTS_DIR}/part-{i:06d}.json"


def part_schema(dim: int, dtype: str, metadata: Mapping[str, Any] | None = None) -> pa.Schema:
    value = {"float16": pa.float16(), "float32": pa.float32()}[dtype]
    schema = pa.schema([("source", pa.string()), ("key", pa.string()),
                        ("embedding", pa.list_(pa.field("element", value, nullable=False), int(dim)))])
    if metadata is not None:
        schema = schema.with_metadata({PART_METADATA_KEY: json.dumps(dict(metadata), sort_keys=True)})
    return schema


def canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()


def sha256_json(obj: Any) -> str:
    return hashlib.sha256(canonical(obj)).hexdigest()


# ---------------------------------------------------------------------------------------------------------
# what was embedded

def describe_inputs(mixture: Any) -> dict[str, Any]:
    """The ``inputs`` entry of a plan for a loaded :class:`~defm_data.stream.mixture.MixtureConfig`: sources in
    order, their sets in order (location, index file, samples) and each set's shards (path, samples, sha256)."""
    sources = []
    for src in mixture.sources:
        sets = []
        for loc in src.paths:
            m = load_manifest(loc)
            sets.append({"path": storage.display(loc), "index": m.get("index", INDEX_NAME),
                         "num_samples": int(m["num_samples"]),
                         "shards": [{"path": s["path"], "num_samples": int(s["num_samples"]), "sha256": s["sha256"]}
                                    for s in m["shards"]]})
        sources.append({"name": src.name, "sets": sets})
    return {"origin": storage.display(mixture.origin), "sources": sources}


def contents(inputs: Mapping[str, Any]) -> list[Any]:
    """The part of ``inputs`` that staleness is judged on: names and shard lists, not where the sets are."""
    return [[s["name"], [[st["shards"]] for st in s["sets"]]] for s in inputs["sources"]]


def set_contents(entry: Mapping[str, Any]) -> str:
    """An identity of one set's contents (its shard list), for matching a set of a mixture with a store's."""
    return sha256_json(entry["shards"])


def plan_parts(inputs: Mapping[str, Any]) -> list[dict[str, Any]]:
    """One part per shard, in input order: which source, set and shard it holds."""
    parts = []
    for si, src in enumerate(inputs["sources"]):
        for ti, st in enumerate(src["sets"]):
            for sh in st["shards"]:
                parts.append({"file": part_names(len(parts))[0], "source": si, "set": ti, "shard": sh["path"],
                              "num_samples": sh["num_samples"], "sha256": sh["sha256"]})
    return parts


def new_plan(embedder: Mapping[str, Any], dtype: str, compute: Mapping[str, Any],
             inputs: Mapping[str, Any]) -> dict[str, Any]:
    if dtype not in DTYPES:
        raise StoreError(f"dtype must be one of {DTYPES}, got {dtype!r}")
    return {"format": PLAN_FORMAT, "version": STORE_VERSION, "embedder": dict(embedder), "dtype": dtype,
            "compute": dict(compute), "inputs": dict(inputs), "parts": plan_parts(inputs)}


def identity(plan: Mapping[str, Any]) -> str:
    """The sha256 of what a plan makes (embedder, dtype, compute, input contents): equal plans, equal parts."""
    emb = {k: v for k, v in plan["embedder"].items() if k != "source"}
    return sha256_json({"version": plan["version"], "embedder": emb, "dtype": plan["dtype"],
                        "compute": plan["compute"], "inputs": contents(plan["inputs"])})


def differences(old: Mapping[str, Any], new: Mapping[str, Any], limit: int = 6) -> list[str]:
    """What differs between the plan a store was made with and the one asked for now, in words."""
    out: list[str] = []
    oe, ne = old.get("embedder", {}), new["embedder"]
    for k in sorted(set(oe) | set(ne), key=lambda k: (k == "digest", k)):  # the readable settings first
        if k != "source" and oe.get(k) != ne.get(k):
            out.append(f"encoder {k}: store {oe.get(k)!r}, now {ne.get(k)!r}")
    for k in ("dtype", "compute"):
        if old.get(k) != new[k]:
            out.append(f"{k}: store {old.get(k)!r}, now {new[k]!r}")
    os_, ns = old.get("inputs", {}).get("sources", []), new["inputs"]["sources"]
    if [s.get("name") for s in os_] != [s["name"] for s in ns]:
        out.append(f"sources: store {[s.get('name') for s in os_]}, now {[s['name'] for s in ns]}")
    else:
        for a, b in zip(os_, ns):
            if len(a["sets"]) != len(b["sets"]):
                out.append(f"source {b['name']!r}: store has {len(a['sets'])} sets, now {len(b['sets'])}")
                continue
            for ta, tb in zip(a["sets"], b["sets"]):
                if ta["shards"] != tb["shards"]:
                    old_sh = {s["path"]: s for s in ta["shards"]}
                    changed = [s["path"] for s in tb["shards"] if old_sh.get(s["path"]) != s]
                    gone = [p for p in old_sh if p not in {s["path"] for s in tb["shards"]}]
                    what = (f"{len(changed)} shard(s) new or changed (e.g. {changed[0]})" if changed else
                            f"{len(gone)} shard(s) gone (e.g. {gone[0]})")
                    out.append(f"source {b['name']!r} set {tb['path']}: {what}")
    return out[:limit] or ["the plan files differ"]


# ---------------------------------------------------------------------------------------------------------
# reading

def read_json_file(path: Path, what: str) -> dict[str, Any]:
    """A JSON object from a local regular file, bounded in size and nesting (a refusal names the file)."""
    try:
        st = os.stat(path)
    except OSError as e:
        raise StoreError(f"{path}: cannot read the {what} ({e.strerror or e})") from None
    if not path.is_file():
        raise StoreError(f"{path}: the {what} is not a regular file")
    if st.st_size > MAX_JSON_BYTES:
        raise StoreError(f"{path}: the {what} is {st.st_size} bytes, more than the {MAX_JSON_BYTES} this tool reads")
    try:
        data = json.loads(path.read_bytes())
    except (ValueError, RecursionError) as e:
        raise StoreError(f"{path}: the {what} is not valid JSON ({str(e)[:200]})") from None
    except OSError as e:
        raise StoreError(f"{path}: cannot read the {what} ({e.strerror or e})") from None
    if not isinstance(data, dict):
        raise StoreError(f"{path}: the {what} is not a JSON object")
    return data


def _check_description(d: Mapping[str, Any], where: Path) -> None:
    """Field types of a plan or manifest, before anything is sized from them."""
    def bad(what: str) -> StoreError:
        return StoreError(f"{where}: {what}")

    if d.get("version") != STORE_VERSION:
        raise bad(f"version {d.get('version')!r}; this tool reads version {STORE_VERSION}")
    if d.get("dtype") not in DTYPES:
        raise bad(f"dtype {d.get('dtype')!r} is not one of {DTYPES}")
    if not isinstance(d.get("embedder"), dict) or not isinstance(d.get("compute"), dict):
        raise bad("embedder and compute must be objects")
    inputs = d.get("inputs")
    if not isinstance(inputs, dict) or not isinstance(inputs.get("sources"), list):
        raise bad("inputs.sources must be a list")
    for s in inputs["sources"]:
        if not isinstance(s, dict) or not isinstance(s.get("name"), str) or not isinstance(s.get("sets"), list):
            raise bad("every input source needs a name and a list of sets")
        for st in s["sets"]:
            if not isinstance(st, dict) or not isinstance(st.get("shards"), list):
                raise bad(f"source {s['name']!r}: every set needs a list of shards")
            for sh in st["shards"]:
                if not (isinstance(sh, dict) and isinstance(sh.get("path"), str) and _count(sh.get("num_samples"))
                        and isinstance(sh.get("sha256"), str)):
                    raise bad(f"source {s['name']!r}: a shard entry needs path, num_samples and sha256")
    parts = d.get("parts")
    if not isinstance(parts, list) or len(parts) != sum(len(st["shards"]) for s in inputs["sources"]
                                                        for st in s["sets"]):
        raise bad("parts must list one part per input shard")
    for i, p in enumerate(parts):
        if not isinstance(p, dict) or p.get("file") != part_names(i)[0]:
            raise bad(f"parts[{i}] must be the part file {part_names(i)[0]}")


def _count(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def read_plan(store: Path) -> dict[str, Any] | None:
    """The store's plan, checked; None when the folder has none."""
    p = store / PLAN_NAME
    if not p.exists():
        return None
    plan = read_json_file(p, "store plan")
    if plan.get("format") != PLAN_FORMAT:
        raise StoreError(f"{p}: format {plan.get('format')!r}, expected {PLAN_FORMAT!r} (not an embedding store)")
    _check_description(plan, p)
    return plan


def read_manifest(store: Path) -> dict[str, Any]:
    """The manifest of a complete store, checked (format, version, field types, one part per shard)."""
    p = store / MANIFEST_NAME
    if not p.exists():
        plan = store / PLAN_NAME
        if plan.exists():
            done = sum(1 for _ in (store / PARTS_DIR).glob("part-*.json")) if (store / PARTS_DIR).is_dir() else 0
            total = len(read_plan(store)["parts"])  # type: ignore[index]
            raise StoreError(f"{store}: an unfinished embedding store ({done} of {total} parts have their record); "
                             "rerun the same `defm-data embed` command (or its remaining --part runs) to finish it")
        raise StoreError(f"{store}: not an embedding store (no {MANIFEST_NAME})")
    m = read_json_file(p, "store manifest")
    if m.get("format") != STORE_FORMAT:
        raise StoreError(f"{p}: format {m.get('format')!r}, expected {STORE_FORMAT!r}")
    _check_description(m, p)
    dim = m.get("dim")
    if not _count(dim) or not 1 <= dim <= MAX_DIM:
        raise StoreError(f"{p}: dim {dim!r} is not in [1, {MAX_DIM}]")
    expected = plan_parts(m["inputs"])
    for i, part in enumerate(m["parts"]):
        if any(part.get(k) != v for k, v in expected[i].items()):
            raise StoreError(f"{p}: parts[{i}] does not name input shard {i} ({expected[i]['shard']})")
        sha = part.get("part_sha256")
        if not (isinstance(sha, str) and len(sha) == 64 and all(c in "0123456789abcdef" for c in sha)):
            raise StoreError(f"{p}: parts[{i}].part_sha256 = {sha!r} is not a sha256 hex digest")
        for f in ("rows", "bytes"):
            if not _count(part.get(f)):
                raise StoreError(f"{p}: parts[{i}].{f} = {part.get(f)!r} is not a count")
        if part["rows"] > part.get("num_samples", -1):
            raise StoreError(f"{p}: parts[{i}] claims {part['rows']} rows for a shard of {part.get('num_samples')} "
                             "samples")
    return m


def new_manifest(plan: Mapping[str, Any], records: Sequence[Mapping[str, Any]], dim: int) -> dict[str, Any]:
    """The manifest of a complete store: the plan, the part records' counts and hashes, and the store's digest."""
    parts = []
    skipped: dict[str, int] = {}
    for p, rec in zip(plan["parts"], records):
        parts.append({**p, "rows": int(rec["rows"]), "bytes": int(rec["bytes"]), "part_sha256": rec["sha256"]})
        for reason, n in sorted(rec.get("skipped", {}).items()):
            skipped[reason] = skipped.get(reason, 0) + int(n)
    body = {"format": STORE_FORMAT, "version": STORE_VERSION, "tool_version": __version__,
            "embedder": plan["embedder"], "dtype": plan["dtype"], "compute": plan["compute"], "dim": int(dim),
            "inputs": plan["inputs"], "num_rows": sum(p["rows"] for p in parts), "skipped": skipped, "parts": parts}
    body["digest"] = store_digest(body)
    return body


def store_digest(manifest: Mapping[str, Any]) -> str:
    """What names a store's embeddings: the plan's identity, the dim and every part's sha256."""
    return sha256_json({"identity": identity(manifest), "dim": manifest["dim"],
                        "parts": [p.get("part_sha256") for p in manifest["parts"]]})


def owned_files(store: Path) -> list[str]:
    """What this tool wrote into ``store`` (relative names): its manifest and plan if they are a store's, its part
    files and records and temporary files, its lock. Nothing else is ever removed by ``--overwrite``."""
    from ..format.outdir import LOCK_NAME

    out: list[str] = []
    for name in (MANIFEST_NAME, PLAN_NAME):
        p = store / name
        if p.is_file():
            try:
                fmt = json.loads(p.read_bytes()).get("format")
            except (OSError, ValueError, RecursionError, AttributeError):
                fmt = None
            if fmt in (STORE_FORMAT, PLAN_FORMAT):
                out.append(name)
    parts = store / PARTS_DIR
    if parts.is_dir() and not parts.is_symlink():
        for name in sorted(os.listdir(parts)):
            if PART_NAME.fullmatch(name) or re.fullmatch(r"\.part-\d{6}\.(parquet|json)\.[0-9]+\.tmp", name):
                if (parts / name).is_file() and not (parts / name).is_symlink():
                    out.append(f"{PARTS_DIR}/{name}")
    for name in os.listdir(store):
        if re.fullmatch(r"\.(plan|manifest)\.json\.[0-9]+\.tmp", name) or name == LOCK_NAME:
            out.append(name)
    return out


__all__ = ["DTYPES", "MANIFEST_NAME", "MAX_DIM", "PARTS_DIR", "PLAN_NAME", "STORE_FORMAT", "StoreError",
           "describe_inputs", "differences", "identity", "new_manifest", "new_plan", "owned_files", "part_names",
           "part_schema", "read_manifest", "read_plan", "set_contents", "store_digest"]
