"""Turn a :class:`DepthSample` into shard members and back.

Members of one sample (webdataset convention: ``<key>.<ext>``):

* ``<key>.depth.zst`` — the depth array (see :mod:`defm_data.format.codec`);
* ``<key>.json``      — the record (source, origin, intrinsics, storage, summary, labels);
* ``<key>.seg.zst``   — optional per-pixel label map (same codec, integer dtype).
"""
from __future__ import annotations

import json
from typing import Any

import numpy as np

from . import codec
from .keys import check_key
from .limits import MAX_JSON_BYTES
from .sample import DepthSample, codes_to_metres, count_values, depth_summary, sanitize_metres, summary_of_counts
from .validate import RECORD_VERSION, RecordError, check_record

__all__ = ["RECORD_VERSION", "SampleError", "encode_sample", "encode_sample_with_depth", "decode_members"]


class SampleError(ValueError):
    """A sample that cannot be decoded; the message says which member and why. ``reason`` is the counter a
    reader adds it to (``corrupt_sample`` unless a subclass says otherwise)."""

    def __init__(self, message: str, *, reason: str = "corrupt_sample"):
        super().__init__(message)
        self.reason = reason


def encode_sample(sample: DepthSample, *, source: str, key: str, **kw: Any) -> tuple[dict[str, bytes], dict[str, Any]]:
    """Returns ``(members, record)``; members are keyed by extension (``depth.zst``, ``json``, ``seg.zst``)."""
    members, record, _ = encode_sample_with_depth(sample, source=source, key=key, **kw)
    return members, record


def encode_sample_with_depth(
    sample: DepthSample, *, source: str, key: str, float_storage: str = "f16", filter: str = codec.DEFAULT_FILTER,
    level: int = codec.DEFAULT_LEVEL, with_metres: bool = True,
) -> tuple[dict[str, bytes], dict[str, Any], np.ndarray | None]:
    """Like :func:`encode_sample`, plus the float32 metres a reader will decode (for curation, without a decode);
    ``with_metres=False`` returns None instead, for callers that do not look at them.

    uint16 codes and float16 depth are summarised from a histogram of their stored values (the same numbers as
    :func:`depth_summary` of the metres, at a fraction of the cost of sorting for the median).
    """
    h, w = sample.shape
    if sample.codes is not None:
        codes = np.asarray(sample.codes)
        if codes.dtype != np.uint16:
            if codes.min(initial=0) < 0 or codes.max(initial=0) > 65535:
                raise ValueError(f"integer depth codes outside uint16 range [{codes.min()}, {codes.max()}]")
            codes = codes.astype(np.uint16)
        values, counts = count_values(codes)
        values_m = codes_to_metres(values, sample.divisor)
        # Codes that decode outside the valid range become 0 so reader and summary agree.
        if ((values_m > sample.max_depth) | (values_m < sample.min_depth)).any():
            metres = codes_to_metres(codes, sample.divisor)
            codes = codes.copy()
            codes[(metres > sample.max_depth) | (metres < sample.min_depth)] = 0
            values, counts = count_values(codes)
            values_m = codes_to_metres(values, sample.divisor)
        summary = summary_of_counts(values_m, counts)
        metres = codes_to_metres(codes, sample.divisor) if with_metres else None
        payload, storage = codec.encode_array(codes, filter=filter, level=level)
        storage["divisor"] = float(sample.divisor)
    else:
        metres = sanitize_metres(sample.depth, min_depth=sample.min_depth, max_depth=sample.max_depth)
        stored = metres.astype(codec.float_dtype_for(float_storage))
        payload, storage = codec.encode_array(stored, filter=filter, level=level)
        counted = count_values(stored)
        if counted is not None:  # float16: at most 65 536 values, all >= +0.0 after sanitising (ordered as bits)
            summary = summary_of_counts(counted[0].astype(np.float32), counted[1])
            metres = stored.astype(np.float32) if with_metres else None
        else:
            metres = stored.astype(np.float32)  # what a reader will see (summary must describe the stored data)
            summary = depth_summary(metres)
    storage.update({"member": codec.DEPTH_MEMBER, "invalid": 0, "unit": "m"})
    members: dict[str, bytes] = {codec.DEPTH_MEMBER: payload}
    record: dict[str, Any] = {
        "record_version": RECORD_VERSION,
        "key": key,
        "source": source,
        "split": sample.split,
        "origin": sample.origin,
        "sensor": sample.sensor,
        "width": w,
        "height": h,
        "intrinsics": sample.intrinsics.to_json() if sample.intrinsics else None,
        "depth_type": sample.depth_type,
        "source_encoding": sample.source_encoding,
        "storage": storage,
        **summary,
        "labels": sample.labels or {},
    }
    if sample.seg is not None:
        seg = np.asarray(sample.seg)
        seg_dtype = np.uint8 if seg.max(initial=0) < 256 else np.uint16
        seg_payload, seg_storage = codec.encode_array(seg.astype(seg_dtype), filter=filter, level=level)
        seg_storage.update({"member": codec.SEG_MEMBER, "classes": sample.seg_classes, "ignore": sample.seg_ignore})
        members[codec.SEG_MEMBER] = seg_payload
        record["seg"] = seg_storage
    if sample.projection is not None:  # only range images carry one: pinhole records are as before
        record["projection"] = sample.projection
    if sample.extra:
        record["extra"] = sample.extra
    members["json"] = json.dumps(record, sort_keys=True, separators=(",", ":")).encode()
    return members, record, metres


def decode_members(key: str, members: dict[str, bytes], *, with_seg: bool = True,
                   stored: bool = False) -> dict[str, Any]:
    """Decode one sample's members into ``{"key", "depth", "meta"}`` (+ ``"seg"``), or raise SampleError.

    The one place where shard bytes become a sample: the key is checked, the record must pass
    :func:`~defm_data.format.validate.check_record`, and the arrays are decoded within the size limits. Only
    ``json``, ``depth.zst`` and ``seg.zst`` are ever read. ``stored=True`` gives the stored array as ``"stored"``
    instead of metres as ``"depth"`` (same checks; convert with :func:`defm_data.format.codec.stored_to_metres`),
    for readers that work on the codes themselves.
    """
    try:
        check_key(key)
    except ValueError as e:
        raise SampleError(str(e)) from None
    raw = members.get("json")
    if raw is None:
        raise SampleError(f"{key}: the json member is missing")
    if len(raw) > MAX_JSON_BYTES:
        raise SampleError(f"{key}.json: {len(raw)} bytes, over the {MAX_JSON_BYTES}-byte limit")
    try:
        meta = json.loads(raw)
    except (ValueError, RecursionError) as e:  # bad UTF-8 or JSON, an over-long integer, absurd nesting
        raise SampleError(f"{key}.json: not valid JSON ({type(e).__name__}: {str(e)[:120]})") from None
    try:
        check_record(meta, key)
    except RecordError as e:
        raise SampleError(f"{key}.json: {e}") from None
    storage = meta["storage"]
    if codec.DEPTH_MEMBER not in members:
        raise SampleError(f"{key}: the {codec.DEPTH_MEMBER} member is missing")
    try:
        decode = codec.stored_depth if stored else codec.depth_from_storage
        depth = decode(members[codec.DEPTH_MEMBER], storage)
    except codec.CodecError as e:
        raise SampleError(f"{key}.{codec.DEPTH_MEMBER}: {e}") from None
    out: dict[str, Any] = {"key": key, "stored" if stored else "depth": depth, "meta": meta}
    if with_seg and "seg" in meta:
        if codec.SEG_MEMBER not in members:
            raise SampleError(f"{key}: the record has seg, but the {codec.SEG_MEMBER} member is missing")
        try:
            out["seg"] = codec.decode_array(members[codec.SEG_MEMBER], meta["seg"])
        except codec.CodecError as e:
            raise SampleError(f"{key}.{codec.SEG_MEMBER}: {e}") from None
    return out
