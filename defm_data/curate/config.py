"""What one ``curate`` run decides, as a frozen configuration (recorded in ``selection.json``).

Everything that changes a selection's bytes is here; how the work is spread (workers, executor) is not, because
it never changes them. A YAML file (``--config``, read with ``yaml.safe_load``) may give any field; options on
the command line override it. Defaults that depend on the data (clusters per level) are resolved by
:func:`resolve_levels` and recorded resolved.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import yaml

from ..errors import DefmError

BALANCE_SCOPES = ("source", "mixture")
#: samples per level-1 cluster that the default hierarchy aims at (Vo et al.'s LVD tree has ~70)
DEFAULT_LEAF_SIZE = 64
#: clusters shrink by this factor per level above level 1 (Vo et al.: 20, 10, 5 above their leaves)
DEFAULT_LEVEL_RATIO = 8


class CurateError(DefmError):
    """Curation that cannot run as asked (an input, an option, an embedding that does not fit)."""


@dataclass(frozen=True)
class CurateConfig:
    # semantic dedup: a pair is a duplicate when 1 - cos < eps (a cosine distance); 0 turns dedup off
    dedup_eps: float = 0.0
    source_eps: Mapping[str, float] = field(default_factory=dict)  # per-source eps (a pair uses the smaller)
    mode: str = "semdedup"                 # semdedup: a sample goes when within eps of a kept one;
                                           # components: one kept per connected component (DINOv2)
    policy: str = "valid_fraction"         # which duplicate is kept (defm_data.curate.policy)
    dedup_cluster_size: int = 1000         # rows per dedup cluster aimed at (exact similarities inside)
    max_cluster_size: int = 20000          # a dedup cluster larger than this is split
    coarse_clusters: int = 256             # first level of the k-means tree that cuts the data into clusters
    guest_margin: float | None = None      # a sample is also compared in its second-nearest cluster when its
                                           # cosine to that centroid is within this of its own (None: from eps,
                                           # see margin())
    # relative dedup against evaluation sets
    against_eps: float | None = None       # None: dedup_eps
    # hierarchical balanced sampling (Vo et al. 2024)
    target_count: int | None = None
    target_fraction: float | None = None
    levels: int = 3
    clusters_per_level: tuple[int, ...] | None = None   # level 1 first; None: chosen from the pool size
    resampling_steps: tuple[int, ...] = (0, 10, 10)     # per level; level 1's runs inside each coarse cluster
    sample_size: tuple[int, ...] = (4, 4, 2)            # points per cluster each resampling step keeps
    leaf_strategy: str = "random"
    balance: str = "source"                # source: balance within each source, budgets by the mixture's
                                           # shares; mixture: one hierarchy over all sources
    niter: int = 20
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("resampling_steps", "sample_size"):  # a short list repeats its last value for the levels above
            v = tuple(getattr(self, name))
            if v and len(v) < self.levels:
                object.__setattr__(self, name, v + (v[-1],) * (self.levels - len(v)))
            elif len(v) > self.levels:
                object.__setattr__(self, name, v[:self.levels])
        check(self)

    def eps_for(self, source: str) -> float:
        return float(self.source_eps.get(source, self.dedup_eps))

    @property
    def leak_eps(self) -> float:
        return float(self.dedup_eps if self.against_eps is None else self.against_eps)

    def margin(self) -> float:
        """The guest margin in use: given, or ``√(2·eps_max) / 16`` capped at 0.05. ``√(2·eps)`` is the most a
        cosine to a centroid changes between two unit vectors within eps; a sixteenth of it catches, on generated
        data, every pair that a margin of 0.1 catches (pair recall 0.984 without guests, 0.998 with them)."""
        if self.guest_margin is not None:
            return float(self.guest_margin)
        eps = max([self.dedup_eps, *self.source_eps.values()])
        return min(0.05, math.sqrt(2 * max(eps, 0.0)) / 16)

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["source_eps"] = dict(sorted(self.source_eps.items()))
        for k in ("clusters_per_level", "resampling_steps", "sample_size"):
            d[k] = None if d[k] is None else list(d[k])
        d["guest_margin_used"] = self.margin()
        return d


def _fail(msg: str) -> None:
    raise CurateError(msg)


def check(c: CurateConfig) -> None:
    """The values' ranges; the names of modes, policies and leaf strategies are their registries' (checked by
    :func:`defm_data.curate.pipeline.check_names`)."""
    for name, v in [("dedup_eps", c.dedup_eps), *((f"source_eps[{k}]", v) for k, v in c.source_eps.items())]:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0.0 <= v <= 2.0):
            _fail(f"{name} must be a cosine distance in [0, 2], got {v!r}")
    if c.against_eps is not None and not 0.0 <= c.against_eps <= 2.0:
        _fail(f"against_eps must be a cosine distance in [0, 2], got {c.against_eps!r}")
    if c.balance not in BALANCE_SCOPES:
        _fail(f"balance must be one of {', '.join(BALANCE_SCOPES)}, got {c.balance!r}")
    if c.target_count is not None and c.target_fraction is not None:
        _fail("give --target-count or --target-fraction, not both")
    if c.target_count is not None and (isinstance(c.target_count, bool) or c.target_count < 0):
        _fail(f"target_count must be >= 0, got {c.target_count!r}")
    if c.target_fraction is not None and not 0.0 < c.target_fraction <= 1.0:
        _fail(f"target_fraction must be in (0, 1], got {c.target_fraction!r}")
    if not 1 <= c.levels <= 8:
        _fail(f"levels must be in [1, 8], got {c.levels!r}")
    for name in ("resampling_steps", "sample_size"):
        v = getattr(c, name)
        if len(v) != c.levels or any(int(x) != x or x < 0 for x in v):
            _fail(f"{name} needs one non-negative integer per level ({c.levels}), got {list(v)}")
    if any(x < 1 for x in c.sample_size):
        _fail(f"sample_size must be >= 1 per level, got {list(c.sample_size)}")
    if c.clusters_per_level is not None:
        k = list(c.clusters_per_level)
        if len(k) != c.levels or any(int(x) != x or x < 1 for x in k) or k != sorted(k, reverse=True):
            _fail(f"clusters_per_level needs {c.levels} positive integers, finest level first and not growing, "
                  f"got {k}")
    for name in ("dedup_cluster_size", "max_cluster_size", "coarse_clusters", "niter"):
        if int(getattr(c, name)) < 1:
            _fail(f"{name} must be >= 1, got {getattr(c, name)!r}")
    if c.max_cluster_size < c.dedup_cluster_size:
        _fail(f"max_cluster_size ({c.max_cluster_size}) is below dedup_cluster_size ({c.dedup_cluster_size})")
    if c.guest_margin is not None and not 0.0 <= c.guest_margin <= 2.0:
        _fail(f"guest_margin must be in [0, 2], got {c.guest_margin!r}")


def resolve_levels(c: CurateConfig, pool: int) -> tuple[int, ...]:
    """Clusters per level (level 1 first) for a pool of ``pool`` samples: given, or ``pool / 64`` leaves and
    each level above 8 times fewer, never below 1 and never more clusters than points below them."""
    if c.clusters_per_level is not None:
        k = [min(int(x), max(pool, 1)) for x in c.clusters_per_level]
    else:
        k = [max(1, round(pool / DEFAULT_LEAF_SIZE))]
        for _ in range(c.levels - 1):
            k.append(max(1, round(k[-1] / DEFAULT_LEVEL_RATIO)))
    for i in range(1, len(k)):
        k[i] = min(k[i], k[i - 1])
    return tuple(k)


_TUPLES = ("clusters_per_level", "resampling_steps", "sample_size")


def load_config(path: str | Path | None, overrides: Mapping[str, Any]) -> CurateConfig:
    """A :class:`CurateConfig` from an optional YAML file, then ``overrides`` (None values ignored)."""
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            raw = yaml.safe_load(p.read_text())
        except OSError as e:
            raise CurateError(f"{p}: cannot read the curation config ({e.strerror or e})") from None
        except yaml.YAMLError as e:
            raise CurateError(f"{p}: not valid YAML ({e})") from None
        if raw is None:
            raw = {}
        if not isinstance(raw, dict):
            raise CurateError(f"{p}: a curation config must be a mapping, got {type(raw).__name__}")
        known = {f.name for f in dataclasses.fields(CurateConfig)}
        unknown = sorted(set(raw) - known)
        if unknown:
            raise CurateError(f"{p}: unknown keys {unknown} (allowed: {sorted(known)})")
        data.update(raw)
    data.update({k: v for k, v in overrides.items() if v is not None})
    for k in _TUPLES:
        if data.get(k) is not None:
            if not isinstance(data[k], (list, tuple)):
                raise CurateError(f"{path or 'options'}: {k} must be a list, got {data[k]!r}")
            data[k] = tuple(data[k])
    if "source_eps" in data and not isinstance(data["source_eps"], Mapping):
        raise CurateError(f"{path or 'options'}: source_eps must be a mapping of source name to eps")
    try:
        return CurateConfig(**data)
    except TypeError as e:
        raise CurateError(f"{path or 'options'}: {e}") from None
