"""Mixture configs: which converted sets a training job streams, and how many samples of each per epoch.

A mixture is YAML (read with ``yaml.safe_load``, at most 4 MiB, its nesting and aliases bounded: see
:mod:`defm_data.format.bounded`) or a dict::

    root: ..                 # optional: folder relative paths resolve against (itself relative to the file's folder)
    seed: 0                  # optional, default 0
    epoch_samples: 100000    # optional, default: one natural pass over every source (see below)
    sources:
      - name: tartanair               # required, unique; every streamed sample carries it as ``source``
        path: shards/tartanair        # a set directory, its manifest.json, or a list of them (one source)
        weight: 5.8                   # relative weight (any scale) ...
      - name: tum
        path: [sets/tum_fr1, sets/tum_fr2/manifest.json]
        repeat: 2                     # ... or a fixed quota of round(repeat × size) samples per epoch
        cap: 50000                    # optional upper bound on the source's samples per epoch
        transform: {preset: defm}     # optional per-source options handed to ``transform_factory``
      - name: scannet
        path: s3://bucket/sets/scannet   # a URL (s3:// gs:// az:// https://) works wherever a path does
        weight: 2
        storage_options: {endpoint_url: "https://minio.example:9000"}   # optional fsspec options for its URLs
        selection: curated/sel        # optional: stream only the samples a `defm-data curate` selection keeps

Relative paths: against ``root`` when given (a relative ``root`` is relative to the mixture file's folder), else
against the mixture file's folder; for a dict, against ``base_dir`` (default: the current directory). ``~`` and
``$VARS`` are expanded first.

Per-epoch quotas (:func:`compute_quotas`, exact integer arithmetic, documented in docs/loader.md):

1. a ``repeat`` source gets ``floor(repeat × N + 1/2)`` samples (N = its size), then ``min(·, cap)``;
2. the rest of the epoch, ``epoch_samples − Σ repeat quotas``, is split among the ``weight`` sources in
   proportion to weight with caps by water-filling (a source whose exact share exceeds its cap is fixed at the
   cap and the remainder is re-split among the others), then rounded by largest remainder (Hamilton): floors
   first, the leftover units to the largest fractional parts, ties to the source listed first;
3. ``epoch_samples`` defaults to ``Σ N`` over weight sources plus the repeat quotas, i.e. one natural pass.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, Mapping, Sequence

from ..format.bounded import load_yaml, parse_yaml, read_location, short_repr
from ..format.limits import MAX_CONFIG_BYTES, MAX_EPOCH_SAMPLES
from ..format.manifest import MANIFEST_NAME, load_manifest, resolve_set_dir
from ..format.selection import resolve_path as resolve_selection_path
from ..errors import DefmError
from ..util import path_problem
from .. import storage

TOP_KEYS = {"seed", "epoch_samples", "sources", "root", "name", "description"}
#: descriptive keys a mixture may carry per source (Table I's columns in manifests/defm-60m.yaml); not used
INFO_KEYS = {"type", "domain", "size_m", "converter", "notes"}
SOURCE_KEYS = {"name", "path", "weight", "repeat", "cap", "transform", "storage_options", "selection"} | INFO_KEYS


class MixtureError(DefmError, ValueError):
    """A mixture config that cannot be used; the message names the file (or ``<dict>``) and the reason."""


@dataclass(frozen=True)
class SourceConfig:
    name: str
    paths: tuple[Path | str, ...]  # set directories (a URL stays a string)
    weight: float | None = None
    repeat: float | None = None
    cap: int | None = None
    transform: dict[str, Any] | None = field(default=None, compare=False, hash=False)
    storage_options: dict[str, Any] | None = field(default=None, compare=False, hash=False, repr=False)
    selection: str | None = None  # a selection folder (or URL) whose kept samples are the source's samples


@dataclass(frozen=True)
class MixtureConfig:
    sources: tuple[SourceConfig, ...]
    seed: int = 0
    epoch_samples: int | None = None
    origin: str = "<dict>"  # where the config came from, for error messages

    def source(self, name: str) -> SourceConfig:
        for s in self.sources:
            if s.name == name:
                return s
        raise KeyError(f"{self.origin}: no source named {name!r}")

    def with_selection(self, selection: str | os.PathLike | None) -> "MixtureConfig":
        """Every source restricted to the samples ``selection`` keeps (a source's own ``selection:`` is replaced)."""
        if selection is None:
            return self
        srcs = tuple(dataclasses.replace(s, selection=os.fspath(selection)) for s in self.sources)
        return MixtureConfig(srcs, self.seed, self.epoch_samples, self.origin)

    def with_seed(self, seed: int | None) -> "MixtureConfig":
        if seed is None:
            return self
        return MixtureConfig(self.sources, int(seed), self.epoch_samples, self.origin)


def _resolve_remote(url: str, where: str, storage_options: Mapping[str, Any] | None) -> str:
    try:
        d = str(resolve_set_dir(url))
        storage.register(d, storage_options)
        found = storage.exists(storage.join(d, MANIFEST_NAME))
    except storage.StorageError as e:
        raise MixtureError(f"{where}: {e}") from e
    if not found:
        raise MixtureError(f"{where}: {storage.display(d)} has no {MANIFEST_NAME} (not a converted set, or "
                           "conversion unfinished)")
    return d


def _resolve_path(raw: Any, base: Path | str, where: str,
                  storage_options: Mapping[str, Any] | None = None, real_dirs: dict[str, str] | None = None) -> Path | str:
    """A source path as a resolved set directory (a URL stays a string). ``real_dirs`` remembers the resolved
    parent folders across one mixture's sources (thousands of sets side by side resolve their common parents
    once); plain ``os.path`` calls, as ``pathlib`` costs several times more per source."""
    if not isinstance(raw, (str, os.PathLike)) or not str(raw):
        raise MixtureError(f"{where}: path must be a non-empty string, got {short_repr(raw)}")
    text = os.path.expandvars(os.path.expanduser(str(raw)))
    if storage.is_remote(text):
        return _resolve_remote(text, where, storage_options)
    if storage.is_remote(base) and not os.path.isabs(text):
        return _resolve_remote(str(storage.join(base, text)), where, storage_options)
    p = os.fspath(storage.local_path(text)) if text.startswith("file:") else text
    if not os.path.isabs(p):
        p = os.path.join(base, p)
    if os.path.isdir(p):
        d = p
    elif p.endswith(".json") and os.path.isfile(p):
        d = os.path.dirname(p)
    else:
        raise MixtureError(f"{where}: {p} {path_problem(p)}; expected a set directory or its {MANIFEST_NAME}")
    d = _realpath(d, {} if real_dirs is None else real_dirs)
    if not os.path.exists(os.path.join(d, MANIFEST_NAME)):
        raise MixtureError(f"{where}: {d} has no {MANIFEST_NAME} (not a converted set, or conversion unfinished)")
    return Path(d)


def _realpath(d: str, memo: dict[str, str]) -> str:
    """``os.path.realpath(d)``, with the resolved parent folder taken from (and kept in) ``memo``."""
    head, tail = os.path.split(os.path.normpath(d))
    if not tail or tail in (".", "..") or os.path.islink(d):
        return os.path.realpath(d)
    if head not in memo:
        memo[head] = os.path.realpath(head)
    return os.path.join(memo[head], tail)


def _number(v: Any, where: str, what: str, *, integer: bool = False, positive: bool = False,
            at_most: int | float | None = None) -> float | int:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise MixtureError(f"{where}: {what} must be a finite number, got {short_repr(v)}")
    if integer and int(v) != v:
        raise MixtureError(f"{where}: {what} must be an integer, got {short_repr(v)}")
    if v < 0 or (positive and v == 0):
        raise MixtureError(f"{where}: {what} must be {'> 0' if positive else '>= 0'}, got {short_repr(v)}")
    if at_most is not None and v > at_most:
        raise MixtureError(f"{where}: {what} must be at most {at_most:.3g}, got {short_repr(v)}")
    return int(v) if integer else float(v)


def parse_mixture(data: Mapping[str, Any], *, base_dir: str | os.PathLike | None = None,
                  origin: str = "<dict>", storage_options: Mapping[str, Any] | None = None) -> MixtureConfig:
    """Validate a mixture dict; relative paths resolve against ``root`` or ``base_dir`` (default: cwd).

    ``storage_options``: fsspec options for every URL of the mixture, under each source's own."""
    if not isinstance(data, Mapping):
        raise MixtureError(f"{origin}: a mixture must be a mapping with a 'sources' list, got {type(data).__name__}")
    unknown = set(data) - TOP_KEYS
    if unknown:
        raise MixtureError(f"{origin}: unknown keys {sorted(unknown)} (allowed: {sorted(TOP_KEYS)})")
    base: Path | str = (base_dir if storage.is_remote(base_dir) else Path(base_dir)) if base_dir is not None \
        else Path.cwd()
    if data.get("root") is not None:
        raw_root = os.path.expandvars(os.path.expanduser(str(data["root"])))
        if storage.is_remote(raw_root) or storage.is_remote(base):
            base = raw_root if storage.is_remote(raw_root) else str(storage.join(base, raw_root))
        else:
            root = storage.local_path(raw_root)
            base = root if root.is_absolute() else base / root
    seed = _number(data.get("seed", 0), origin, "seed", integer=True, at_most=(1 << 64) - 1)
    epoch = data.get("epoch_samples")
    epoch = None if epoch is None else _number(epoch, origin, "epoch_samples", integer=True, at_most=MAX_EPOCH_SAMPLES)
    raw_sources = data.get("sources")
    if not isinstance(raw_sources, Sequence) or isinstance(raw_sources, (str, bytes)) or not raw_sources:
        raise MixtureError(f"{origin}: 'sources' must be a non-empty list")
    sources: list[SourceConfig] = []
    names: set[str] = set()
    real_dirs: dict[str, str] = {}
    for i, s in enumerate(raw_sources):
        where = f"{origin}: sources[{i}]"
        if not isinstance(s, Mapping):
            raise MixtureError(f"{where}: must be a mapping, got {type(s).__name__}")
        unknown = set(s) - SOURCE_KEYS
        if unknown:
            raise MixtureError(f"{where}: unknown keys {sorted(unknown)} (allowed: {sorted(SOURCE_KEYS)})")
        name = s.get("name")
        if not isinstance(name, str) or not name.strip():
            raise MixtureError(f"{where}: 'name' must be a non-empty string")
        where = f"{origin}: source {name!r}"
        if name in names:
            raise MixtureError(f"{where}: duplicate name")
        names.add(name)
        raw_paths = s.get("path")
        if raw_paths is None:
            raise MixtureError(f"{where}: 'path' is required")
        plist = raw_paths if isinstance(raw_paths, (list, tuple)) else [raw_paths]
        if not plist:
            raise MixtureError(f"{where}: 'path' list is empty")
        so = s.get("storage_options")
        if so is not None and not isinstance(so, Mapping):
            raise MixtureError(f"{where}: 'storage_options' must be a mapping, got {type(so).__name__}")
        try:
            storage.options.check_shape(so or {}, f"{where}: storage_options")
        except storage.StorageError as e:
            raise MixtureError(str(e)) from None
        so = storage.options.merge(storage_options or {}, so or {}) or None
        paths = tuple(_resolve_path(p, base, where, so, real_dirs) for p in plist)
        if len(set(paths)) != len(paths):
            raise MixtureError(f"{where}: the same set is listed twice")
        has_w, has_r = s.get("weight") is not None, s.get("repeat") is not None
        if has_w == has_r:
            raise MixtureError(f"{where}: give exactly one of 'weight' (relative share) or 'repeat' (fixed quota)")
        weight = _number(s["weight"], where, "weight") if has_w else None
        repeat = _number(s["repeat"], where, "repeat", at_most=MAX_EPOCH_SAMPLES) if has_r else None
        cap = s.get("cap")
        cap = None if cap is None else _number(cap, where, "cap", integer=True, at_most=MAX_EPOCH_SAMPLES)
        tr = s.get("transform")
        if tr is not None and not isinstance(tr, Mapping):
            raise MixtureError(f"{where}: 'transform' must be a mapping of options, got {type(tr).__name__}")
        sel = s.get("selection")
        if sel is not None and (not isinstance(sel, (str, os.PathLike)) or not str(sel)):
            raise MixtureError(f"{where}: 'selection' must be the path of a selection folder, got {short_repr(sel)}")
        sources.append(SourceConfig(name, paths, weight, repeat, cap, dict(tr) if tr is not None else None,
                                    dict(so) if so else None,
                                    None if sel is None else resolve_selection_path(str(sel), base)))
    return MixtureConfig(tuple(sources), int(seed), epoch, origin)


def load_mixture(mixture: "str | os.PathLike | Mapping[str, Any] | MixtureConfig", *,
                 base_dir: str | os.PathLike | None = None,
                 storage_options: Mapping[str, Any] | None = None) -> MixtureConfig:
    """A :class:`MixtureConfig` from a YAML/JSON file, a dict, or one already parsed.

    A path to a set directory (or its manifest.json) is accepted too: a one-source mixture named after the set's
    ``source``, weight 1, one natural pass per epoch.
    """
    if isinstance(mixture, MixtureConfig):
        return mixture
    if isinstance(mixture, Mapping):
        if storage_options:
            try:
                storage.options.check_shape(storage_options, "storage_options")
            except storage.StorageError as e:
                raise MixtureError(str(e)) from None
        return parse_mixture(mixture, base_dir=base_dir, storage_options=storage_options)
    if storage.is_remote(mixture):
        return _load_remote_mixture(str(mixture), storage_options)
    p = storage.local_path(mixture)
    if p.is_dir() or p.name == MANIFEST_NAME:
        d = _resolve_path(p, Path.cwd(), str(p))
        return MixtureConfig((SourceConfig(_set_name(d), (d,), weight=1.0),), 0, None, str(p))
    if not p.is_file() and not p.exists():
        raise MixtureError(f"{p}: no such mixture file ({p.name} {path_problem(p)})")
    data = load_yaml(p, max_bytes=MAX_CONFIG_BYTES, what="mixture", error=MixtureError)
    return parse_mixture(data, base_dir=p.resolve().parent, origin=str(p), storage_options=storage_options)


def _load_remote_mixture(url: str, storage_options: Mapping[str, Any] | None) -> MixtureConfig:
    """A mixture YAML at a URL (relative paths resolve against its folder), or a set / manifest URL."""
    if url.rstrip("/").endswith((".yaml", ".yml")):
        try:
            storage.register(str(storage.parent(url)), storage_options)
        except storage.StorageError as e:
            raise MixtureError(f"{e}") from e
        raw = read_location(url, MAX_CONFIG_BYTES, what="mixture", error=MixtureError)  # its size asked first
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as e:
            raise MixtureError(f"{storage.display(url)}: not valid YAML (not UTF-8 at byte {e.start})") from None
        data = parse_yaml(text, storage.display(url), what="mixture", error=MixtureError)
        return parse_mixture(data, base_dir=str(storage.parent(url)), origin=storage.display(url),
                             storage_options=storage_options)
    d = _resolve_remote(url, storage.display(url), storage_options)
    return MixtureConfig((SourceConfig(_set_name(d), (d,), weight=1.0),), 0, None, storage.display(url))


def _set_name(d: Path | str) -> str:
    """A one-set mixture's source name: the set's ``source``, else its folder's name (a bad manifest raises
    :class:`~defm_data.format.manifest.ManifestError`, as every reader of the set would)."""
    return str(load_manifest(d).get("source") or storage.basename(d))


# ---------------------------------------------------------------------------------------------------------
# quotas

def largest_remainder(total: int, weights: Sequence[Fraction]) -> list[int]:
    """Hamilton apportionment of ``total`` by exact rational weights; ties go to the earlier index."""
    wsum = sum(weights, Fraction(0))
    if total == 0:
        return [0] * len(weights)
    if wsum <= 0:
        raise ValueError("largest_remainder: weights sum to zero")
    shares = [Fraction(total) * w / wsum for w in weights]
    floors = [math.floor(x) for x in shares]
    left = total - sum(floors)
    order = sorted(range(len(weights)), key=lambda i: (-(shares[i] - floors[i]), i))
    for i in order[:left]:
        floors[i] += 1
    return floors


def compute_quotas(mixture: MixtureConfig, sizes: Sequence[int]) -> list[int]:
    """Samples per source per epoch (see the module docstring); raises MixtureError when impossible."""
    srcs = mixture.sources
    if len(sizes) != len(srcs):
        raise ValueError("compute_quotas: one size per source")
    quotas = [0] * len(srcs)
    weighted: list[int] = []
    for i, (s, n) in enumerate(zip(srcs, sizes)):
        if s.repeat is not None:
            q = math.floor(Fraction(s.repeat) * n + Fraction(1, 2))
            quotas[i] = q if s.cap is None else min(q, s.cap)
        elif s.weight and s.weight > 0:
            weighted.append(i)
    fixed = sum(quotas)
    total = mixture.epoch_samples
    if total is None:
        total = fixed + sum(sizes[i] for i in weighted)
    budget = total - fixed
    if budget < 0:
        raise MixtureError(f"{mixture.origin}: epoch_samples={total} is smaller than the repeat quotas ({fixed})")
    if max(total, fixed) > MAX_EPOCH_SAMPLES:
        raise MixtureError(f"{mixture.origin}: an epoch of {max(total, fixed)} samples is more than the "
                           f"{MAX_EPOCH_SAMPLES:.0e} the stream can schedule exactly (lower a repeat or epoch_samples)")
    active = list(weighted)
    while budget > 0 and active:
        wsum = sum(Fraction(srcs[i].weight) for i in active)  # type: ignore[arg-type]
        over = [i for i in active if srcs[i].cap is not None and Fraction(budget) * Fraction(srcs[i].weight) / wsum > srcs[i].cap]
        if not over:
            for i, q in zip(active, largest_remainder(budget, [Fraction(srcs[i].weight) for i in active])):
                quotas[i] = q
            budget = 0
            break
        for i in over:
            quotas[i] = srcs[i].cap  # type: ignore[assignment]
            budget -= srcs[i].cap  # type: ignore[operator]
            active.remove(i)
    if budget > 0 and not weighted:
        raise MixtureError(f"{mixture.origin}: cannot fill epoch_samples={total}: {budget} samples are left after "
                           "the repeat quotas and no source has a weight above 0 to take them (give a source a "
                           "weight, or lower epoch_samples)")
    if budget > 0:
        raise MixtureError(f"{mixture.origin}: cannot fill epoch_samples={total}: {budget} samples left over after "
                           "every weighted source reached its cap (raise a cap or lower epoch_samples)")
    for s, n, q in zip(srcs, sizes, quotas):
        if q > 0 and n == 0:
            raise MixtureError(f"{mixture.origin}: source {s.name!r} is empty but has a quota of {q} samples")
    return quotas


def fingerprint(mixture: MixtureConfig, sizes: Sequence[int], quotas: Sequence[int], extra: Mapping[str, Any]) -> str:
    """What a saved stream state must match to be resumed (names, sizes, quotas, seed, shuffle settings)."""
    body = {"seed": mixture.seed, "sources": [[s.name, int(n), int(q)] for s, n, q in zip(mixture.sources, sizes, quotas)],
            **extra}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()[:16]
