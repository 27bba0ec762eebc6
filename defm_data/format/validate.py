"""The record validator: every rule a sample's JSON record must satisfy before anything trusts it.

Readers call :func:`check_record` (through :func:`defm_data.format.record.decode_members`) on every sample, so a
record of the wrong type, range or shape is a counted ``corrupt_sample`` and never an AttributeError, a
TypeError or silently wrong depth in a training job. The rules are part of the format (FORMAT.md, "Record
rules"); unknown keys are allowed, so a newer writer may add fields.
"""
from __future__ import annotations

import math
from typing import Any

from . import codec
from .projection import ProjectionError, check_projection

#: the record layout this tool writes and the newest it reads
RECORD_VERSION = 1
#: dtypes of the two stored arrays
DEPTH_DTYPES = codec.ARRAY_DTYPES
SEG_DTYPES = ("|u1", "<u2")
DEPTH_TYPES = ("planar", "ray", "range")


class RecordError(ValueError):
    """A record that breaks a rule; the message names the field and what is wrong with it."""


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return (isinstance(v, (int, float)) and not isinstance(v, bool)) and math.isfinite(v)


def _need(cond: bool, field: str, value: Any, rule: str) -> None:
    if not cond:
        text = repr(value)
        raise RecordError(f"{field}: {text[:60] + '…' if len(text) > 60 else text} {rule}")


def _check_str(meta: dict, field: str, *, nullable: bool = False) -> None:
    v = meta.get(field)
    _need(isinstance(v, str) or (nullable and v is None), field, v, "is not a string")


def _check_array_storage(st: Any, field: str, member: str, dtypes: tuple[str, ...], hw: list[int]) -> None:
    _need(isinstance(st, dict), field, st, "is not an object")
    _need(st.get("member", member) == member, f"{field}.member", st.get("member"), f"is not {member!r}")
    try:
        codec.array_layout(st, dtypes=dtypes)
    except codec.CodecError as e:
        raise RecordError(f"{field}: {e}") from None
    _need(list(st["shape"]) == hw, f"{field}.shape", st["shape"], f"disagrees with [height, width] = {hw}")


def check_record(meta: Any, key: str) -> dict[str, Any]:
    """Return ``meta`` if it is a valid record of sample ``key``; raise :class:`RecordError` otherwise."""
    _need(isinstance(meta, dict), "record", meta, "is not a JSON object")
    v = meta.get("record_version")
    _need(_is_int(v) and 1 <= v <= RECORD_VERSION, "record_version", v,
          f"is not an integer in [1, {RECORD_VERSION}]")
    _need(meta.get("key") == key, "key", meta.get("key"), f"is not the member key {key!r}")
    for f in ("source", "split", "source_encoding"):
        _check_str(meta, f)
    _check_str(meta, "sensor", nullable=True)
    _need(isinstance(meta.get("origin"), dict), "origin", meta.get("origin"), "is not an object")
    for f in ("width", "height"):
        _need(_is_int(meta.get(f)) and meta[f] >= 1, f, meta.get(f), "is not a positive integer")
    _need(meta.get("depth_type") in DEPTH_TYPES, "depth_type", meta.get("depth_type"), f"is not one of {DEPTH_TYPES}")
    intr = meta.get("intrinsics")
    if intr is not None:
        _need(isinstance(intr, dict), "intrinsics", intr, "is neither null nor an object")
        for f in ("fx", "fy", "cx", "cy"):
            _need(_is_number(intr.get(f)), f"intrinsics.{f}", intr.get(f), "is not a finite number")
        for f in ("fx", "fy"):
            _need(intr[f] > 0, f"intrinsics.{f}", intr[f], "is not positive")
    if "projection" in meta:  # a range image: spherical pixels, range values, no pinhole intrinsics
        try:
            check_projection(meta["projection"], meta["height"], meta["width"])
        except ProjectionError as e:
            raise RecordError(str(e)) from None
        _need(meta["depth_type"] == "range", "depth_type", meta["depth_type"], "is not 'range' (the record has a "
              "spherical projection)")
        _need(intr is None, "intrinsics", intr, "is set on a spherical projection (a range image has none)")
    else:
        _need(meta["depth_type"] != "range", "depth_type", meta["depth_type"], "is 'range' without a projection")
    hw = [meta["height"], meta["width"]]
    st = meta.get("storage")
    _check_array_storage(st, "storage", codec.DEPTH_MEMBER, DEPTH_DTYPES, hw)
    if st["dtype"][1] == "u":
        try:
            codec.check_divisor(st.get("divisor"))
        except codec.CodecError as e:
            raise RecordError(f"storage.divisor: {e}") from None
    else:
        _need(st.get("divisor") is None, "storage.divisor", st.get("divisor"), "is set on float storage")
    _need(st.get("invalid", 0) == 0 and not isinstance(st.get("invalid", 0), bool), "storage.invalid",
          st.get("invalid"), "is not 0")
    _need(st.get("unit", "m") == "m", "storage.unit", st.get("unit"), "is not 'm'")
    vf = meta.get("valid_fraction")
    _need(_is_number(vf) and 0 <= vf <= 1, "valid_fraction", vf, "is not a number in [0, 1]")
    for f in ("depth_min", "depth_median", "depth_max"):
        _need(_is_number(meta.get(f)) and meta[f] >= 0, f, meta.get(f), "is not a finite number >= 0")
    _need(meta["depth_min"] <= meta["depth_median"] <= meta["depth_max"], "depth_min/median/max",
          [meta["depth_min"], meta["depth_median"], meta["depth_max"]], "are not in increasing order")
    labels = meta.get("labels", {})
    _need(isinstance(labels, dict), "labels", labels, "is not an object")
    if "class" in labels:
        _need(labels["class"] is None or _is_int(labels["class"]), "labels.class", labels["class"],
              "is neither null nor an integer")
    if "seg" in meta:
        seg = meta["seg"]
        _check_array_storage(seg, "seg", codec.SEG_MEMBER, SEG_DTYPES, hw)
        classes = seg.get("classes")
        _need(classes is None or (isinstance(classes, list) and all(isinstance(c, str) for c in classes)),
              "seg.classes", classes, "is neither null nor a list of strings")
        ign = seg.get("ignore")
        _need(ign is None or _is_int(ign), "seg.ignore", ign, "is neither null nor an integer")
    if "extra" in meta:
        _need(isinstance(meta["extra"], dict), "extra", meta["extra"], "is not an object")
    return meta

