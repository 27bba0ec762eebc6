"""``sensor_msgs/PointCloud2`` → :class:`~.cloud.Cloud`, for any field layout.

A cloud is ``height`` rows of ``width`` points; a point is ``point_step`` bytes holding its ``fields`` (name, byte
offset, datatype 1-8 = int8, uint8, int16, uint16, int32, uint32, float32, float64, count); a row is ``row_step``
bytes; ``is_bigendian`` gives the byte order (sensor_msgs/PointCloud2.msg, PointField.msg). What is read: ``x``,
``y``, ``z`` (float32 or float64) and, where present, an integer ``ring`` (Velodyne, Hesai, Ouster drivers; Livox
calls it ``line``). Padding between fields, a ``point_step`` larger than the fields and rows padded beyond
``width · point_step`` are honoured by viewing the bytes through explicit strides (no copy of the message).

Every size is checked before anything is allocated or read, so a damaged or hostile message is a
:class:`~.cloud.CloudError` (a counted skip), never an overread or a huge allocation: a point count above the
limit, a field that does not fit in ``point_step``, a ``row_step`` shorter than a row, and data shorter than the
cloud claims. ``is_dense`` is not trusted: NaN, ±inf and (0, 0, 0) points are found by value.
"""
from __future__ import annotations

from typing import Any, Iterable

import numpy as np

from .cloud import Cloud, CloudError, check_point_count

#: PointField datatypes → numpy kinds (PointField.msg constants 1-8)
DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
#: the per-point beam index, by the names drivers give it
RING_FIELDS = ("ring", "line", "channel")


def _field_tuple(f: Any) -> tuple[str, int, int, int]:
    """(name, offset, datatype, count) of a PointField message object or a plain mapping."""
    get = f.get if isinstance(f, dict) else (lambda k: getattr(f, k))
    return str(get("name")), int(get("offset")), int(get("datatype")), int(get("count"))


def decode_pointcloud2(height: int, width: int, fields: Iterable[Any], is_bigendian: bool, point_step: int,
                       row_step: int, data: Any, *, where: str = "PointCloud2") -> Cloud:
    """The points (and ring) of one PointCloud2, in the message's own float precision."""
    if height < 0 or width < 0:
        raise CloudError("bad_cloud_size", f"{where}: {width}x{height} points")
    n = int(height) * int(width)
    check_point_count(n, where)  # before anything is sized from the claim
    if n == 0:
        raise CloudError("empty_cloud", f"{where}: {width}x{height} points")
    if point_step <= 0:
        raise CloudError("bad_point_step", f"{where}: point_step {point_step}")
    order = ">" if is_bigendian else "<"
    layout: dict[str, tuple[int, np.dtype]] = {}
    names: list[str] = []
    for f in fields:
        name, offset, datatype, count = _field_tuple(f)
        names.append(name)
        needed = name in ("x", "y", "z") or name in RING_FIELDS
        # a repeated name, an unknown datatype or an array field is unusable: fatal only for a field we read
        problem = ("appears twice" if name in layout else f"has datatype {datatype}" if datatype not in DATATYPES
                   else f"has count {count}" if count != 1 else "")
        if not problem:
            dt = np.dtype(order + DATATYPES[datatype])
            if offset < 0 or offset + dt.itemsize > point_step:
                problem = f"at offset {offset} ({dt.itemsize} bytes) does not fit in point_step {point_step}"
        if problem:
            if needed:
                raise CloudError("bad_fields", f"{where}: field {name!r} {problem}")
            continue
        layout[name] = (offset, dt)
    missing = [c for c in ("x", "y", "z") if c not in layout]
    if missing:
        raise CloudError("no_xyz", f"{where}: no {'/'.join(missing)} field (fields: {', '.join(names) or 'none'})")
    for c in ("x", "y", "z"):
        if layout[c][1].kind != "f":
            raise CloudError("bad_fields", f"{where}: field {c!r} is {layout[c][1]}, expected float32 or float64")
    row = int(width) * int(point_step)
    if height > 1 and row_step < row:
        raise CloudError("bad_row_step", f"{where}: row_step {row_step} < width {width} x point_step {point_step}")
    stride = int(row_step) if height > 1 else row
    buf = np.frombuffer(data, np.uint8) if not isinstance(data, np.ndarray) else data.reshape(-1).view(np.uint8)
    need = stride * (int(height) - 1) + row
    if buf.size < need:
        raise CloudError("truncated_cloud", f"{where}: {buf.size} data bytes, {width}x{height} points of "
                                            f"{point_step} bytes (row_step {row_step}) need {need}")

    def column(name: str) -> np.ndarray:
        offset, dt = layout[name]
        view = np.ndarray((int(height), int(width)), dtype=dt, buffer=buf, offset=offset,
                          strides=(stride, int(point_step)))
        return view.reshape(-1) if view.flags.c_contiguous else view.ravel()

    dtype = np.float64 if any(layout[c][1].itemsize == 8 for c in ("x", "y", "z")) else np.float32
    points = np.empty((n, 3), dtype)
    for i, c in enumerate(("x", "y", "z")):
        points[:, i] = column(c)  # casts to native order and the common precision
    ring = None
    for name in RING_FIELDS:
        if name in layout and layout[name][1].kind in "iu":
            ring = column(name).astype(np.int64)
            break
    return Cloud(points, ring)


def decode_message(msg: Any, *, where: str = "PointCloud2") -> Cloud:
    """:func:`decode_pointcloud2` of a deserialised message (rosbags or mcap_ros2 objects)."""
    return decode_pointcloud2(int(msg.height), int(msg.width), list(msg.fields), bool(msg.is_bigendian),
                              int(msg.point_step), int(msg.row_step), msg.data, where=where)


def encode_pointcloud2(points: np.ndarray, *, ring: np.ndarray | None = None, dtype: str = "f4",
                       bigendian: bool = False, pad: int = 0, height: int = 1, row_pad: int = 0,
                       leading: int = 0) -> dict[str, Any]:
    """The fields of a PointCloud2 holding ``points`` (for tests and benchmarks): x, y, z of ``dtype`` after
    ``leading`` padding bytes, an optional uint16 ring, ``pad`` junk bytes after each point and ``row_pad`` after
    each of ``height`` rows."""
    n = points.shape[0]
    if n % height:
        raise ValueError(f"{n} points do not make {height} rows")
    width = n // height
    order = ">" if bigendian else "<"
    names, formats, offsets = ["x", "y", "z"], [order + dtype] * 3, [leading + i * np.dtype(dtype).itemsize
                                                                     for i in range(3)]
    end = offsets[-1] + np.dtype(dtype).itemsize
    fields = [{"name": c, "offset": o, "datatype": {"f4": 7, "f8": 8}[dtype], "count": 1}
              for c, o in zip(names, offsets)]
    if ring is not None:
        names.append("ring")
        formats.append(order + "u2")
        offsets.append(end)
        fields.append({"name": "ring", "offset": end, "datatype": 4, "count": 1})
        end += 2
    step = end + pad
    st = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    arr = np.zeros(n, st)
    raw = arr.view(np.uint8).reshape(n, step)
    raw[:] = 0xAB  # junk in the padding: a decoder that reads it gives wrong points
    for i, c in enumerate("xyz"):
        arr[c] = points[:, i]
    if ring is not None:
        arr["ring"] = ring
    rows = raw.reshape(height, width * step)
    if row_pad:
        rows = np.concatenate([rows, np.full((height, row_pad), 0xCD, np.uint8)], axis=1)
    return {"height": height, "width": width, "fields": fields, "is_bigendian": bigendian, "point_step": step,
            "row_step": width * step + row_pad, "is_dense": False, "data": rows.tobytes()}
