"""What a converter is: one class per source in ``converters/``, on the shared engine (:mod:`defm_data.convert.engine`).

A converter only knows its dataset: how to enumerate inputs (``items``) and how to read one input into depth
samples (``read``). Work units, workers, shards, manifests, curation, resume and progress are the engine's.

Adding a dataset = adding ``converters/<name>.py`` with::

    @dataclass
    class Options(ConverterOptions):
        scale: float = option(0.001, "metres per unit")

    @register
    class MySource(Converter):
        name = "mysource"
        kind = "real"                 # synthetic | real | mde | bag | generic
        summary = "one line for --list"
        layout = '''ROOT/scene/depth/000000.png ...'''   # the publisher's layout, shown by --list
        Options = Options

        def items(self) -> list[str]: ...          # sorted, stable ids (relative paths)
        def read(self, item: str) -> Iterator[DepthSample]: ...  # raise SkipInput(reason, detail) to skip
        # a multi-frame input may also *yield* Skipped(reason, detail) for one bad frame and go on
"""
from __future__ import annotations

import dataclasses
import errno
import importlib
import inspect
import pkgutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Iterator

from ..format.sample import DepthSample
from ..errors import DefmError
from ..util import path_problem
from .inputs import InputPolicy, InputTree


class SkipInput(Exception):
    """An input that cannot become a sample. ``reason`` is a short category counted in the manifest."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


#: errnos that mean our machine, not the input, is in trouble: they stop the run wherever they are raised
ENVIRONMENT_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.ENOMEM, errno.EMFILE, errno.ENFILE})


def as_skip(exc: BaseException) -> SkipInput | None:
    """The skip an exception raised while reading one input stands for, or None when it must stop the run.

    Any ``Exception`` is the input's failure (a library's ``cv2.error``, an ``AttributeError`` from a file that is
    not what its name says, ...) except: our own memory running out, a full disk or quota and descriptor
    exhaustion (the environment), and a :class:`~defm_data.errors.DefmError` (a problem of the whole conversion).
    ``KeyboardInterrupt`` and ``SystemExit`` are not ``Exception`` and always stop.
    """
    if isinstance(exc, SkipInput):
        return exc
    if not isinstance(exc, Exception) or isinstance(exc, (MemoryError, DefmError)):
        return None
    if isinstance(exc, OSError) and exc.errno in ENVIRONMENT_ERRNOS:
        return None
    name = type(exc).__name__
    if name == "error":  # cv2.error, zlib.error, struct.error: say whose
        name = f"{type(exc).__module__.split('.')[0]}_error"
    text = str(exc).strip() or name
    return SkipInput(f"error_{name}", text.splitlines()[-1] if "\n" in text else text)


@dataclass(frozen=True)
class Skipped:
    """Yielded (not raised) by ``read`` to record one skipped frame of a multi-frame input and carry on
    (a bag message that does not decode, a corrupt frame in a .sens stream)."""

    reason: str
    detail: str = ""


class ConversionError(DefmError):
    """A problem with the whole conversion (bad root, bad options), not with one input."""


class NothingToConvert(ConversionError):
    """The input holds nothing this converter reads. Exit status 1: a run that converts nothing is not a success,
    but the command itself was well-formed."""

    exit_code = 1


def option(default: Any, help: str, *, flag: str | None = None, choices: tuple[str, ...] | None = None,
           path: bool = False) -> Any:
    """A converter option: a dataclass field carrying its CLI help. ``path=True`` marks a file or folder the
    converter reads (an input, like the root: the output may not overlap it)."""
    meta = {"help": help, "flag": flag, "choices": choices, "path": path}
    if isinstance(default, (list, dict, set)):
        return field(default_factory=lambda d=default: type(d)(d), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class ConverterOptions:
    """Base for per-converter options. Everything here must be JSON-serialisable (it goes in the manifest)."""

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "ConverterOptions":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ConversionError(f"unknown option(s) for {cls.__qualname__}: {sorted(unknown)}")
        return cls(**data)


class Converter:
    name: ClassVar[str] = ""
    kind: ClassVar[str] = "generic"
    summary: ClassVar[str] = ""
    layout: ClassVar[str] = ""
    needs_input: ClassVar[bool] = True
    #: inputs per work unit; None = samples_per_shard (one input ≈ one sample). Sequence files set 1.
    items_per_unit: ClassVar[int | None] = None
    #: per-source curation defaults (see defm_data.convert.curation.CurationOptions)
    curation_defaults: ClassVar[dict[str, Any]] = {}
    Options: ClassVar[type[ConverterOptions]] = ConverterOptions
    #: how enumeration treats links leaving the root; the engine sets it from ``--follow-external-links``
    input_policy: InputPolicy = InputPolicy()

    def __init__(self, root: Path | None, options: ConverterOptions | None = None):
        self.root = Path(root) if root is not None else None
        self.options = options if options is not None else self.Options()
        if self.needs_input:
            if self.root is None:
                raise ConversionError(f"{self.name}: an input path is required")
            if not self.root.exists():
                raise ConversionError(f"{self.name}: input {self.root} {path_problem(self.root)}")
        self.validate()

    def validate(self) -> None:
        """Check options and root once, before any work (raise ConversionError with a clear message)."""

    def items(self) -> list[str]:
        raise NotImplementedError

    def read(self, item: str) -> Iterator[DepthSample | Skipped]:
        raise NotImplementedError

    def read_unit(self, items: list[str]) -> Iterator[tuple[str, Iterator[DepthSample | Skipped]]]:
        """``(item, samples)`` for each item of a work unit, in order. Override to work across items (e.g. batched
        model inference over many images); the default reads item by item."""
        for item in items:
            yield item, self.read(item)

    def sequence_of(self, item: str) -> str:
        """The sequence an item belongs to (near-duplicate removal and frame stride work within one)."""
        parent = str(Path(item).parent)
        return parent

    def sequence_of_sample(self, item: str, sample: DepthSample) -> str:
        """The sequence of one sample; multi-stream inputs (a bag with several cameras) override this."""
        return self.sequence_of(item)

    def info(self) -> list[str] | None:
        """Lines to print *instead of* converting (e.g. a bag's topic table for ``--list-topics``), or None."""
        return None

    # helpers for subclasses
    def path(self, item: str) -> Path:
        assert self.root is not None
        return self.root / item if self.root.is_dir() else self.root

    def input_paths(self) -> list[Path]:
        """Every file or folder this conversion reads: the root and the options marked ``path=True``."""
        paths = [self.root] if self.root is not None else []
        for f in dataclasses.fields(self.options):
            value = getattr(self.options, f.name, None)
            if f.metadata.get("path") and value:
                paths.append(Path(value))
        return [p for p in paths if p.exists()]

    def input_tree(self) -> InputTree:
        """The root's files under the shared enumeration policy (see :mod:`defm_data.convert.inputs`)."""
        assert self.root is not None
        tree = self.__dict__.get("_input_tree")
        if tree is None or tree.policy != self.input_policy:
            tree = self.__dict__["_input_tree"] = InputTree(self.root, self.input_policy)
        return tree

    def rel_items(self, pattern: str, *, base: Path | None = None) -> list[str]:
        """Sorted relative paths of files under the root (or ``base``) matching a glob pattern, enumerated by the
        shared policy for links, metadata files and odd names (skips are counted, see :meth:`input_report`)."""
        assert self.root is not None
        if ".." in pattern.split("/") or pattern.startswith("/"):
            raise ConversionError(f"{self.name}: --glob {pattern!r} must stay inside the input folder")
        tried = self.__dict__.setdefault("_patterns_tried", [])
        shown = pattern if base is None else f"{Path(base).relative_to(self.root).as_posix()}/{pattern}"
        if shown not in tried:
            tried.append(shown)
        if self.root.is_file():
            return [self.root.name]
        return self.input_tree().glob(pattern, base=base)

    def skip_at_enumeration(self, path: str, reason: str, detail: str) -> None:
        """Count an input found while enumerating that cannot even be listed (an archive that does not open, a
        broken frame list): one bad input never refuses the conversion."""
        self.input_tree().skipped.add(path, reason, detail)

    def input_report(self) -> tuple[dict[str, dict], dict[str, dict]]:
        """(skipped, ignored) by reason, from enumerating the inputs: skips count against ``--strict``."""
        tree = self.__dict__.get("_input_tree")
        if tree is None:
            return {}, {}
        return tree.skipped.as_counts(), tree.ignored.as_counts()

    def expected_inputs(self) -> str:
        """What this converter looks for, for the message when nothing matched: the patterns it globbed for, else
        the first line of its layout."""
        tried = self.__dict__.get("_patterns_tried") or []
        if tried:
            return "files matching " + " or ".join(f"`{p}`" for p in tried)
        first = inspect.cleandoc(self.layout).splitlines()[0] if self.layout else "its layout"
        return f"`{first}`"

    def describe_found(self) -> str:
        """What the root holds (file counts by suffix), for the same message."""
        if self.root is None:
            return ""
        if self.root.is_file():
            return f"the input is the single file {self.root.name}"
        return self.input_tree().census()


_REGISTRY: dict[str, type[Converter]] = {}


def register(cls: type[Converter]) -> type[Converter]:
    if not cls.name:
        raise TypeError(f"{cls.__qualname__} has no name")
    if cls.name in _REGISTRY and _REGISTRY[cls.name] is not cls:
        raise TypeError(f"two converters named {cls.name!r}")
    _REGISTRY[cls.name] = cls
    return cls


def _import_all() -> None:
    from .. import converters as pkg

    for mod in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda m: m.name):
        if not mod.name.startswith("_"):
            importlib.import_module(f"{pkg.__name__}.{mod.name}")


def get_converter(name: str) -> type[Converter]:
    if name not in _REGISTRY:
        try:
            importlib.import_module(f"defm_data.converters.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"defm_data.converters.{name}":
                raise
    if name not in _REGISTRY:
        _import_all()
    if name not in _REGISTRY:
        raise ConversionError(f"unknown source {name!r}; known: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name]


def all_converters() -> dict[str, type[Converter]]:
    _import_all()
    return dict(sorted(_REGISTRY.items()))
