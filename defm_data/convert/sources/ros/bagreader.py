"""One reading interface over ROS 1 bags, ROS 2 bag directories and bare MCAP files, streaming and fault-tolerant.

Backends (chosen by :func:`open_bag`):

* ``ros1``: a ``.bag`` file, read chunk by chunk through its chunk-info index (only the chunks that hold the wanted
  topics in the time range); ``ros1-unindexed``: one without a usable index (a recording that crashed,
  ``*.bag.active``, a truncated copy), read by a linear scan of its records. Messages are deserialised by rosbags
  from the connection's own message definition.
* ``ros2-sqlite3``, ``ros2-mcap``: a rosbag2 directory (``metadata.yaml`` + ``.db3`` / ``.mcap`` storage) through
  ``rosbags.highlevel.AnyReader``.
* ``mcap``: a bare ``.mcap`` file through the ``mcap`` library; ``ros2msg``/``cdr`` channels are decoded with
  ``mcap_ros2``, ``ros1msg``/``ros1`` and ``ros2idl`` channels by rosbags from the schema text.

Damage is reported, not raised: :meth:`Bag.messages` yields :class:`ReadProblem` items for what it had to skip
(a chunk that does not decompress or fails its CRC, a truncated tail) and goes on with the next readable chunk.
When rosbags fails mid-way through a rosbag2 MCAP, the bag is re-read by the chunk-wise MCAP reader from the last
message already delivered. (An uncompressed chunk without a CRC cannot reveal damage to its payload bytes.)

Memory: messages are read one chunk at a time and yielded undecoded (:meth:`BagMessage.decode` deserialises on
demand), so frames that are not selected cost no deserialisation; what is kept per bag is one record per chunk
(ROS 1, MCAP), never one per message, so memory does not grow with the bag.
"""
from __future__ import annotations

import bz2
import io
import struct
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Collection, Iterator

from ....format.bounded import load_yaml

ROS1_SUFFIXES = (".bag", ".bag.active")
MCAP_MAGIC = b"\x89MCAP0\r\n"
ROS1_MAGIC = b"#ROSBAG V2.0\n"
#: the message types the depth converter reads (ROS 2 spelling; ROS 1 names are normalised to it)
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
TF_STATIC_TOPIC = "/tf_static"


class BagError(ValueError):
    """A bag that cannot be opened at all; the message names the file and the reason (a ValueError, so that the
    engine records it as a bad input wherever it surfaces)."""


@dataclass
class TopicSummary:
    topic: str
    msgtype: str  # ROS 2 style, e.g. sensor_msgs/msg/Image
    count: int


@dataclass
class BagMessage:
    topic: str
    msgtype: str
    log_ns: int
    raw: Any  # serialised bytes (bytes, memoryview or a uint8 array)
    decoder: Callable[[Any], Any] = field(repr=False)

    def decode(self) -> Any:
        return self.decoder(self.raw)

    @property
    def nbytes(self) -> int:
        return len(self.raw)


@dataclass
class ReadProblem:
    """Something in the bag that could not be read; ``reason`` is a short category for skip counts."""

    reason: str
    detail: str


Item = BagMessage | ReadProblem


def normalize_topic(name: str) -> str:
    """``//a//b/`` → ``/a/b`` (what rosbags does to ROS 1 topic names, so all backends agree)."""
    return ("/" if name.startswith("/") else "") + "/".join(x for x in name.split("/") if x)


def normalize_msgtype(name: str) -> str:
    from rosbags.typesys.msg import normalize_msgtype as norm

    return norm(name)


# ------------------------------------------------------------------------------------------------------------
# what is a bag

def bag_kind(path: Path) -> str | None:
    """``ros1`` / ``ros2`` (a rosbag2 directory) / ``mcap`` / None for anything else."""
    if path.is_dir():
        return "ros2" if (path / "metadata.yaml").is_file() else None
    name = path.name.lower()
    if name.endswith(ROS1_SUFFIXES):
        return "ros1"
    if name.endswith(".mcap"):
        return "mcap"
    return None


def find_bags(root: Path) -> list[Path]:
    """Every bag under ``root`` (itself, if it is one), sorted; a rosbag2 directory is one bag, never entered."""
    if bag_kind(root):
        return [root]
    found: list[Path] = []
    stack = [root]
    while stack:
        d = stack.pop()
        for p in sorted(d.iterdir()):
            k = bag_kind(p)
            if k:
                found.append(p)
            elif p.is_dir() and not p.is_symlink():
                stack.append(p)
    return sorted(found)


def _rosbag2_metadata(path: Path) -> dict[str, Any]:
    try:
        meta = load_yaml(path / "metadata.yaml", what="rosbag2 metadata.yaml", error=BagError)
        return dict(meta["rosbag2_bagfile_information"])
    except (KeyError, TypeError, ValueError) as e:
        if isinstance(e, BagError):
            raise
        raise BagError(f"{path}: unreadable metadata.yaml ({e})") from None


def _rosbag2_files(path: Path, meta: dict[str, Any]) -> list[Path]:
    names = meta.get("relative_file_paths") or []
    files = [path / Path(str(n)).name for n in names]
    return [f for f in files if f.is_file()] or sorted(path.glob(f"*.{meta.get('storage_identifier', 'mcap')}"))


# ------------------------------------------------------------------------------------------------------------
# the interface

class Bag:
    """An open bag. Use as a context manager; :meth:`messages` may be called several times."""

    kind: str = ""

    def __init__(self, path: Path):
        self.path = path
        #: what the linear readers had to skip while indexing the bag (for :meth:`topics`); [] when indexed
        self.problems: list[ReadProblem] = []

    def __enter__(self) -> "Bag":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        pass

    def _scan_topics(self) -> tuple[dict[str, TopicSummary], tuple[int, int]]:
        """Topics and time range, computed once (readers without an index override this, or the two below)."""
        raise NotImplementedError

    def topics(self) -> dict[str, TopicSummary]:
        return self._scan_topics()[0]

    def time_range(self) -> tuple[int, int]:
        """``(first, last)`` log time in ns of the bag's messages; ``(0, 0)`` if it has none."""
        return self._scan_topics()[1]

    def messages(self, topics: Collection[str], start_ns: int | None = None,
                 stop_ns: int | None = None) -> Iterator[Item]:
        """Messages of ``topics`` with ``start_ns <= log time < stop_ns``, in log-time order (chunk order for
        the linear readers), interleaved with :class:`ReadProblem` items for what had to be skipped."""
        raise NotImplementedError

    def first_message(self, topic: str) -> BagMessage | None:
        """The first readable message of a topic (cheap: stops there)."""
        for m in self.messages([topic]):
            if isinstance(m, BagMessage):
                return m
        return None


def open_bag(path: Path) -> Bag:
    """Open a bag of any supported kind; raises :class:`BagError` naming the file if it cannot be read at all."""
    kind = bag_kind(path)
    if kind == "mcap":
        return McapBag(path, [path], kind="mcap")
    if kind == "ros1":
        return Ros1Bag(path)
    if kind == "ros2":
        meta = _rosbag2_metadata(path)
        storage = str(meta.get("storage_identifier", ""))
        if storage not in ("sqlite3", "mcap"):
            raise BagError(f"{path}: rosbag2 storage {storage!r} is not supported (sqlite3 or mcap)")
        files = _rosbag2_files(path, meta)
        # Uncompressed storage files are opened directly: rosbags' directory reader pairs the topics of
        # metadata.yaml with the storage's by QoS too, and silently yields nothing where the two QoS records differ
        # (as in rosbag2's own test bags). Compressed bags need the directory reader to decompress.
        compressed = bool(meta.get("compression_mode")) and bool(meta.get("compression_format"))
        try:
            return RosbagsBag(path, f"ros2-{storage}", [path] if compressed or not files else files)
        except BagError:
            if storage != "mcap":
                raise
            if not files:
                raise
            return McapBag(path, files, kind="ros2-mcap")
    raise BagError(f"{path}: not a bag (expected a .bag or .mcap file or a rosbag2 directory with metadata.yaml)")


# ------------------------------------------------------------------------------------------------------------
# rosbags (rosbag2: sqlite3 / mcap storage)

class RosbagsBag(Bag):
    def __init__(self, path: Path, kind: str, sources: list[Path] | None = None):
        super().__init__(path)
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.kind = kind
        try:
            self._reader = AnyReader(sources or [path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            self._reader.open()
        except Exception as e:  # rosbags raises several types for damaged files; all mean "cannot open"
            raise BagError(f"{path}: {type(e).__name__}: {e}") from None
        self._conns = {c.topic: [] for c in self._reader.connections}
        for c in self._reader.connections:
            self._conns[c.topic].append(c)

    def close(self) -> None:
        self._reader.close()

    def topics(self) -> dict[str, TopicSummary]:
        return {t: TopicSummary(t, info.msgtype or "?", int(info.msgcount))
                for t, info in sorted(self._reader.topics.items())}

    def time_range(self) -> tuple[int, int]:
        r = self._reader
        if not r.message_count:
            return 0, 0
        return int(r.start_time), int(r.end_time) - 1  # rosbags' end_time is one past the last message

    def messages(self, topics: Collection[str], start_ns: int | None = None,
                 stop_ns: int | None = None) -> Iterator[Item]:
        conns = [c for t in topics for c in self._conns.get(t, [])]
        if not conns:
            return
        reader = self._reader
        it = reader.messages(connections=conns, start=start_ns, stop=stop_ns)
        last_ns: int | None = None
        at_last: Counter[str] = Counter()  # messages per topic delivered at last_ns (for an exact resume)
        while True:
            try:
                conn, t, raw = next(it)
            except StopIteration:
                return
            except Exception as e:  # damaged data deep inside rosbags: resume with a linear reader
                yield from self._resume(topics, start_ns, stop_ns, last_ns, at_last, e)
                return
            if t != last_ns:
                last_ns, at_last = t, Counter()
            at_last[conn.topic] += 1
            yield BagMessage(conn.topic, conn.msgtype, int(t), raw,
                             lambda b, _t=conn.msgtype: reader.deserialize(b, _t))

    def _resume(self, topics: Collection[str], start_ns: int | None, stop_ns: int | None, last_ns: int | None,
                at_last: Counter[str], err: Exception) -> Iterator[Item]:
        fallback: Bag | None = None
        try:
            if self.kind == "ros2-mcap":
                fallback = McapBag(self.path, _rosbag2_files(self.path, _rosbag2_metadata(self.path)), kind=self.kind)
        except (BagError, OSError):
            fallback = None  # e.g. compressed storage files: no linear reader for them
        if fallback is None:
            yield ReadProblem("corrupt_data", f"{self.path.name}: {type(err).__name__}: {err}; rest of bag unread")
            return
        start = start_ns if last_ns is None else max(start_ns or last_ns, last_ns)
        pending = Counter(at_last)
        problems = 0
        with fallback:
            for m in fallback.messages(topics, start, stop_ns):
                if isinstance(m, ReadProblem):
                    problems += 1
                    yield m
                    continue
                if last_ns is not None and (m.log_ns < last_ns or (m.log_ns == last_ns and pending[m.topic] > 0)):
                    if m.log_ns == last_ns:
                        pending[m.topic] -= 1  # already delivered before the failure
                    continue
                yield m
        if not problems:  # the linear reader found nothing wrong: say why the indexed reader stopped
            yield ReadProblem("corrupt_index", f"{self.path.name}: {type(err).__name__}: {err}")


# ------------------------------------------------------------------------------------------------------------
# MCAP, chunk by chunk

def _mcap_decoder(schema: Any, channel: Any) -> tuple[str, Callable[[Any], Any] | None, str]:
    """``(msgtype, decode, why_not)`` for one channel."""
    name = schema.name if schema is not None else ""
    enc = channel.message_encoding
    senc = schema.encoding if schema is not None else ""
    try:
        if enc == "cdr" and senc == "ros2msg":
            from mcap_ros2.decoder import DecoderFactory

            fn = DecoderFactory().decoder_for(enc, schema)
            return normalize_msgtype(name), fn, ""
        if enc in ("cdr", "ros1") and senc in ("ros2idl", "ros1msg"):
            from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

            msgtype = normalize_msgtype(name)
            text = schema.data.decode()
            store = get_typestore(Stores.EMPTY)
            store.register(get_types_from_idl(text) if senc == "ros2idl" else get_types_from_msg(text, msgtype))
            if enc == "ros1":
                return msgtype, lambda b: store.deserialize_ros1(bytes(b), msgtype), ""
            return msgtype, lambda b: store.deserialize_cdr(bytes(b), msgtype), ""
    except Exception as e:  # a schema that does not parse
        return normalize_msgtype(name) if name else "?", None, f"schema {name!r} does not parse: {e}"
    return normalize_msgtype(name) if name else "?", None, f"message encoding {enc!r} / schema encoding {senc!r}"


class _McapFile:
    """One MCAP file: its summary if the footer is intact, else a linear scan; records framed by us so that a
    truncated record is noticed (the mcap library's stream returns short reads silently)."""

    def __init__(self, path: Path):
        from mcap.reader import make_reader

        self.path = path
        self.size = path.stat().st_size
        self.summary = None
        try:
            with path.open("rb") as f:
                if f.read(8) != MCAP_MAGIC:
                    raise BagError(f"{path}: not an MCAP file (bad magic)")
                f.seek(0)
                self.summary = make_reader(f).get_summary()
        except BagError:
            raise
        except Exception:
            self.summary = None  # no footer or no summary (truncated, or written without one): scan linearly

    @staticmethod
    def read_record(f: io.BufferedReader, size: int) -> tuple[int, bytes, int] | None:
        """``(opcode, body, offset)`` at the current position; None at a clean end; raises EOFError if short."""
        off = f.tell()
        head = f.read(9)
        if not head:
            return None
        if len(head) < 9:
            raise EOFError(f"record header cut short at byte {off}")
        op, length = struct.unpack("<BQ", head)
        if length > size - off - 9:
            raise EOFError(f"record at byte {off} claims {length} bytes, the file ends {size - off - 9} bytes later")
        body = f.read(length)
        if len(body) < length:
            raise EOFError(f"record at byte {off} cut short")
        return op, body, off


class McapBag(Bag):
    def __init__(self, path: Path, files: list[Path], *, kind: str):
        super().__init__(path)
        self.kind = kind
        self._files = [_McapFile(p) for p in files]
        self._scan: tuple[dict[str, TopicSummary], tuple[int, int]] | None = None

    def _scan_topics(self) -> tuple[dict[str, TopicSummary], tuple[int, int]]:
        if self._scan is None:
            counts: Counter[str] = Counter()
            types: dict[str, str] = {}
            lo, hi = None, 0
            for mf in self._files:
                if mf.summary is not None and mf.summary.statistics is not None:
                    s = mf.summary
                    for cid, ch in s.channels.items():
                        sch = s.schemas.get(ch.schema_id)
                        types.setdefault(ch.topic, normalize_msgtype(sch.name) if sch else "?")
                        counts[ch.topic] += s.statistics.channel_message_counts.get(cid, 0)
                    if s.statistics.message_count:
                        lo = s.statistics.message_start_time if lo is None else min(lo, s.statistics.message_start_time)
                        hi = max(hi, s.statistics.message_end_time)
                    continue
                for m in self._iter_file(mf, None, None, None, decode=False):
                    if isinstance(m, ReadProblem):
                        self.problems.append(m)
                    elif isinstance(m, BagMessage):
                        counts[m.topic] += 1
                        types.setdefault(m.topic, m.msgtype)
                        lo = m.log_ns if lo is None else min(lo, m.log_ns)
                        hi = max(hi, m.log_ns)
                    elif isinstance(m, tuple):  # a channel seen in the stream
                        types.setdefault(m[0], m[1])
            topics = {t: TopicSummary(t, types[t], counts[t]) for t in sorted(types)}
            self._scan = (topics, (lo or 0, hi if lo is not None else 0))
        return self._scan

    def messages(self, topics: Collection[str], start_ns: int | None = None,
                 stop_ns: int | None = None) -> Iterator[Item]:
        wanted = set(topics)
        for mf in self._files:
            for m in self._iter_file(mf, wanted, start_ns, stop_ns, decode=True):
                if not isinstance(m, tuple):
                    yield m

    def _iter_file(self, mf: _McapFile, wanted: set[str] | None, start_ns: int | None, stop_ns: int | None,
                   *, decode: bool) -> Iterator[Any]:
        from mcap.opcode import Opcode
        from mcap.records import Channel, Chunk, Message, Schema
        from mcap.data_stream import ReadDataStream
        from mcap.stream_reader import breakup_chunk

        schemas: dict[int, Any] = {}
        channels: dict[int, tuple[str, str, Callable[[Any], Any] | None, str]] = {}
        refused: set[int] = set()
        name = mf.path.name

        def add_schema(s: Any) -> None:
            schemas[s.id] = s

        def add_channel(c: Any) -> tuple[str, str]:
            if c.id not in channels:
                msgtype, fn, why = _mcap_decoder(schemas.get(c.schema_id), c)
                channels[c.id] = (normalize_topic(c.topic), msgtype, fn, why)
            return channels[c.id][0], channels[c.id][1]

        def emit(msg: Any) -> Iterator[Any]:
            ch = channels.get(msg.channel_id)
            if ch is None:
                yield ReadProblem("corrupt_data", f"{name}: message on unknown channel {msg.channel_id}")
                return
            topic, msgtype, fn, why = ch
            if wanted is not None and topic not in wanted:
                return
            if (start_ns is not None and msg.log_time < start_ns) or (stop_ns is not None and msg.log_time >= stop_ns):
                return
            if fn is None and decode:
                if msg.channel_id not in refused:
                    refused.add(msg.channel_id)
                    yield ReadProblem("unsupported_encoding", f"{name}: topic {topic}: {why}")
                return
            yield BagMessage(topic, msgtype, int(msg.log_time), msg.data, fn or (lambda b: None))

        def records_of_chunk(body: bytes, off: int) -> tuple[list[Any], ReadProblem | None]:
            try:
                chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
                return breakup_chunk(chunk, validate_crc=True), None
            except Exception as e:  # bad compression, CRC mismatch, cut-short inner record
                return [], ReadProblem("corrupt_chunk", f"{name}: chunk at byte {off}: {type(e).__name__}: {e}")

        def handle(records: list[Any]) -> Iterator[Any]:
            msgs = []
            for r in records:
                if isinstance(r, Schema):
                    add_schema(r)
                elif isinstance(r, Channel):
                    yield add_channel(r)
                elif isinstance(r, Message):
                    msgs.append(r)
            msgs.sort(key=lambda r: r.log_time)  # stable: file order among equal times
            for r in msgs:
                yield from emit(r)

        with mf.path.open("rb") as f:
            summary = mf.summary
            if summary is not None and summary.chunk_indexes:
                for s in summary.schemas.values():
                    add_schema(s)
                for c in summary.channels.values():
                    add_channel(c)
                want_ids = None if wanted is None else {i for i, c in channels.items() if c[0] in wanted}
                for ci in sorted(summary.chunk_indexes, key=lambda c: (c.message_start_time, c.chunk_start_offset)):
                    ids = set(ci.message_index_offsets)
                    if want_ids is not None and ids and not ids & want_ids:
                        continue
                    if (stop_ns is not None and ci.message_start_time >= stop_ns) or (
                            start_ns is not None and ci.message_end_time < start_ns):
                        continue
                    f.seek(ci.chunk_start_offset)
                    try:
                        rec = _McapFile.read_record(f, mf.size)
                    except EOFError as e:
                        yield ReadProblem("corrupt_chunk", f"{name}: {e}")
                        continue
                    if rec is None or rec[0] != Opcode.CHUNK:
                        yield ReadProblem("corrupt_chunk", f"{name}: no chunk at byte {ci.chunk_start_offset}")
                        continue
                    records, problem = records_of_chunk(rec[1], rec[2])
                    if problem:
                        yield problem
                        continue
                    yield from handle(records)
                return
            f.seek(8)
            while True:
                try:
                    rec = _McapFile.read_record(f, mf.size)
                except EOFError as e:
                    yield ReadProblem("truncated", f"{name}: {e}; the rest of the file is unreadable")
                    return
                if rec is None:
                    yield ReadProblem("truncated", f"{name}: ends without a footer")
                    return
                op, body, off = rec
                try:
                    if op == Opcode.CHUNK:
                        records, problem = records_of_chunk(body, off)
                        if problem:
                            yield problem
                            continue
                    elif op == Opcode.SCHEMA:
                        records = [Schema.read(ReadDataStream(io.BytesIO(body)))]
                    elif op == Opcode.CHANNEL:
                        records = [Channel.read(ReadDataStream(io.BytesIO(body)))]
                    elif op == Opcode.MESSAGE:
                        records = [Message.read(ReadDataStream(io.BytesIO(body)), len(body))]
                    elif op == Opcode.FOOTER:
                        return
                    else:
                        continue
                except Exception as e:
                    yield ReadProblem("corrupt_data", f"{name}: record at byte {off}: {type(e).__name__}: {e}")
                    continue
                yield from handle(records)


# ------------------------------------------------------------------------------------------------------------
# ROS 1, read by us (format: wiki.ros.org/Bags/Format/2.0); rosbags deserialises the messages.
# rosbags' own ROS 1 reader keeps an index entry for every message of every topic (~160 bytes each, measured), so
# memory would grow with the bag; the bag's chunk-info records (one per chunk, with per-connection counts and a
# time range) are enough to find the chunks that hold the wanted topics.

_OP_MSG, _OP_BAGHEADER, _OP_INDEX, _OP_CHUNK, _OP_CHUNKINFO, _OP_CONN = 0x02, 0x03, 0x04, 0x05, 0x06, 0x07
_MAX_HEADER = 1 << 20


class _Cut(ValueError):
    """A record that runs past the end of the file."""


def _fields(header: bytes) -> dict[str, bytes]:
    out: dict[str, bytes] = {}
    i = 0
    while i + 4 <= len(header):
        (n,) = struct.unpack_from("<I", header, i)
        i += 4
        if n > len(header) - i:
            raise ValueError("record header field runs past the header")
        name, sep, value = header[i:i + n].partition(b"=")
        if not sep:
            raise ValueError("record header field without '='")
        out[name.decode("latin-1")] = value
        i += n
    if i != len(header):
        raise ValueError("record header has trailing bytes")
    return out


def _u32(b: bytes) -> int:
    return struct.unpack("<I", b)[0]


def _time(b: bytes) -> int:
    sec, nsec = struct.unpack("<II", b)
    return sec * 1_000_000_000 + nsec


def _records(buf: Any, offset0: int = 0) -> Iterator[tuple[dict[str, bytes], memoryview, int]]:
    """Records of an in-memory block (a chunk's data); raises ValueError on a cut-short record."""
    mv = memoryview(buf)
    i = 0
    while i < len(mv):
        if i + 4 > len(mv):
            raise ValueError(f"record cut short at byte {offset0 + i}")
        (hl,) = struct.unpack_from("<I", mv, i)
        if hl > _MAX_HEADER or i + 4 + hl + 4 > len(mv):
            raise ValueError(f"record at byte {offset0 + i} runs past its block")
        hdr = _fields(bytes(mv[i + 4:i + 4 + hl]))
        (dl,) = struct.unpack_from("<I", mv, i + 4 + hl)
        start = i + 8 + hl
        if start + dl > len(mv):
            raise ValueError(f"record data at byte {offset0 + i} runs past its block")
        yield hdr, mv[start:start + dl], offset0 + i
        i = start + dl


def _read_record(f: io.BufferedReader, size: int) -> tuple[dict[str, bytes], bytes, int] | None:
    """The record at the current position: ``(header fields, data, offset)``; None at the end of the file.
    Raises :class:`_Cut` if it runs past the end, ValueError if it is garbled."""
    off = f.tell()
    head = f.read(4)
    if not head:
        return None
    if len(head) < 4:
        raise _Cut("record length cut short")
    (hl,) = struct.unpack("<I", head)
    if hl > size - off - 8:
        raise _Cut(f"header of {hl} bytes runs past the end of the file")
    if hl > _MAX_HEADER:
        raise ValueError(f"header length {hl} is implausible")
    hb = f.read(hl)
    (dl,) = struct.unpack("<I", f.read(4))
    if dl > size - f.tell():
        raise _Cut(f"record claims {dl} data bytes, the file ends {size - f.tell()} bytes later")
    return _fields(hb), f.read(dl), off


@dataclass
class _ChunkInfo:
    pos: int
    start: int  # log time of the chunk's first and last message (inclusive)
    end: int
    counts: dict[int, int]  # connection id -> messages in the chunk


class Ros1Bag(Bag):
    """A ROS 1 bag: chunk by chunk through its index when it has one (``ros1``), else by a linear scan of every
    record (``ros1-unindexed``: a crashed recording, ``*.bag.active``, a truncated copy)."""

    def __init__(self, path: Path):
        super().__init__(path)
        with path.open("rb") as f:
            if f.read(len(ROS1_MAGIC)) != ROS1_MAGIC:
                raise BagError(f"{path}: not a ROS 1 bag (bad magic line)")
        self.size = path.stat().st_size
        self._conns: dict[int, tuple[str, str, dict[str, bytes]]] = {}
        self._stores: dict[str, Any] = {}
        self._chunks: list[_ChunkInfo] | None = None
        self._scan: tuple[dict[str, TopicSummary], tuple[int, int]] | None = None
        try:
            self._read_index()
            self.kind = "ros1"
        except (ValueError, struct.error, KeyError):
            # no index (index_pos 0) or a damaged / cut-off one: every record will be scanned
            self._conns, self._chunks, self.kind = {}, None, "ros1-unindexed"

    # -- index ----------------------------------------------------------------------------------------------
    def _read_index(self) -> None:
        with self.path.open("rb") as f:
            f.seek(len(ROS1_MAGIC))
            rec = _read_record(f, self.size)
            if rec is None or rec[0].get("op", b"\0")[0] != _OP_BAGHEADER:
                raise ValueError("no bag header record")
            hdr = rec[0]
            index_pos = struct.unpack("<Q", hdr["index_pos"])[0]
            n_conn, n_chunk = _u32(hdr["conn_count"]), _u32(hdr["chunk_count"])
            if not 0 < index_pos < self.size:
                raise ValueError("bag is not indexed")
            f.seek(index_pos)
            chunks: list[_ChunkInfo] = []
            while len(self._conns) < n_conn or len(chunks) < n_chunk:
                rec = _read_record(f, self.size)
                if rec is None:
                    raise ValueError("index ends early")
                h, data, _ = rec
                op = h.get("op", b"\0")[0]
                if op == _OP_CONN:
                    self._add_conn(h, data, self._conns)
                elif op == _OP_CHUNKINFO:
                    if _u32(h["ver"]) != 1:
                        raise ValueError("chunk info version is not 1")
                    n = _u32(h["count"])
                    pairs = struct.unpack(f"<{2 * n}I", data[:8 * n])
                    chunks.append(_ChunkInfo(struct.unpack("<Q", h["chunk_pos"])[0], _time(h["start_time"]),
                                             _time(h["end_time"]), dict(zip(pairs[0::2], pairs[1::2]))))
                else:
                    raise ValueError(f"unexpected record op {op} in the index")
        self._chunks = sorted(chunks, key=lambda c: (c.start, c.pos))

    @staticmethod
    def _add_conn(hdr: dict[str, bytes], data: Any, conns: dict) -> tuple[str, str] | None:
        cid = _u32(hdr["conn"])
        if cid in conns:
            return None
        info = _fields(bytes(data))
        topic = normalize_topic(hdr.get("topic", info.get("topic", b"")).decode())
        msgtype = normalize_msgtype(info["type"].decode())
        conns[cid] = (topic, msgtype, info)
        return topic, msgtype

    def _decoder(self, msgtype: str, info: dict[str, bytes]) -> Callable[[Any], Any]:
        stores = self._stores

        def decode(b: Any) -> Any:
            # built on first use, so that a definition that does not parse fails that message, not the scan
            if msgtype not in stores:
                from rosbags.typesys import Stores, get_types_from_msg, get_typestore

                msgdef = info.get("message_definition", b"").decode()
                if msgdef.strip():
                    store = get_typestore(Stores.EMPTY)
                    store.register(get_types_from_msg(msgdef, msgtype))
                else:
                    store = get_typestore(Stores.ROS1_NOETIC)
                stores[msgtype] = store
            return stores[msgtype].deserialize_ros1(bytes(b), msgtype)

        return decode

    # -- records --------------------------------------------------------------------------------------------
    def _chunk_messages(self, hdr: dict[str, bytes], data: bytes, conns: dict, wanted: set[str] | None,
                        start_ns: int | None, stop_ns: int | None) -> list[Any]:
        """The wanted messages of one chunk (sorted by time), and connections first seen in it."""
        out: list[Any] = []
        for h2, d2, _ in _records(_decompress(hdr, data)):  # the whole chunk first: a damaged one is skipped whole
            op2 = h2.get("op", b"\0")[0]
            if op2 == _OP_CONN:
                seen = self._add_conn(h2, d2, conns)
                if seen:
                    out.append(seen)
            elif op2 == _OP_MSG:
                m = self._message(h2, d2, conns, wanted, start_ns, stop_ns)
                if m is not None:
                    out.append(m)
        out.sort(key=lambda m: m.log_ns if isinstance(m, BagMessage) else -1)
        return out

    def _message(self, hdr: dict[str, bytes], data: Any, conns: dict, wanted: set[str] | None,
                 start_ns: int | None, stop_ns: int | None) -> BagMessage | ReadProblem | None:
        cid = _u32(hdr["conn"])
        if cid not in conns:
            return ReadProblem("corrupt_data", f"{self.path.name}: message on unknown connection {cid}")
        topic, msgtype, info = conns[cid]
        if wanted is not None and topic not in wanted:
            return None
        t = _time(hdr["time"])
        if (start_ns is not None and t < start_ns) or (stop_ns is not None and t >= stop_ns):
            return None
        return BagMessage(topic, msgtype, t, bytes(data), self._decoder(msgtype, info))

    def _walk(self, wanted: set[str] | None, start_ns: int | None, stop_ns: int | None
              ) -> Iterator[BagMessage | ReadProblem | tuple[str, str]]:
        name = self.path.name
        with self.path.open("rb") as f:
            if self._chunks is not None:  # indexed: only the chunks that hold wanted topics in the time range
                ids = None if wanted is None else {c for c, v in self._conns.items() if v[0] in wanted}
                for ci in self._chunks:
                    if ids is not None and not ids & ci.counts.keys():
                        continue
                    if (stop_ns is not None and ci.start >= stop_ns) or (start_ns is not None and ci.end < start_ns):
                        continue
                    f.seek(ci.pos)
                    try:
                        rec = _read_record(f, self.size)
                        if rec is None or rec[0].get("op", b"\0")[0] != _OP_CHUNK:
                            raise ValueError("no chunk record there")
                        yield from self._chunk_messages(rec[0], rec[1], self._conns, wanted, start_ns, stop_ns)
                    except Exception as e:  # bad compression, garbled records: this chunk only
                        yield ReadProblem("corrupt_chunk", f"{name}: chunk at byte {ci.pos}: {type(e).__name__}: {e}")
                return
            conns: dict[int, tuple[str, str, dict[str, bytes]]] = {}
            self._conns = conns
            f.seek(len(ROS1_MAGIC))
            while True:
                try:
                    rec = _read_record(f, self.size)
                except (ValueError, struct.error) as e:  # no sync marker to find the next record: stop here
                    reason = "truncated" if isinstance(e, _Cut) else "corrupt_data"
                    yield ReadProblem(reason, f"{name}: record at byte {f.tell()}: {e}; the rest of the file is "
                                              "unreadable")
                    return
                if rec is None:
                    return
                hdr, data, off = rec
                op = hdr.get("op", b"\0")[0]
                try:
                    if op == _OP_CONN:
                        seen = self._add_conn(hdr, data, conns)
                        if seen:
                            yield seen
                    elif op == _OP_MSG:
                        m = self._message(hdr, data, conns, wanted, start_ns, stop_ns)
                        if m is not None:
                            yield m
                    elif op == _OP_CHUNK:
                        yield from self._chunk_messages(hdr, data, conns, wanted, start_ns, stop_ns)
                except Exception as e:  # bad compression, cut-short or garbled records inside the chunk
                    yield ReadProblem("corrupt_chunk", f"{name}: record at byte {off}: {type(e).__name__}: {e}")

    # -- the Bag interface ----------------------------------------------------------------------------------
    def _scan_topics(self) -> tuple[dict[str, TopicSummary], tuple[int, int]]:
        if self._scan is None:
            counts: Counter[str] = Counter()
            types: dict[str, str] = {}
            lo, hi = None, 0
            if self._chunks is not None:
                for cid, (topic, msgtype, _) in self._conns.items():
                    types.setdefault(topic, msgtype)
                    counts[topic] += sum(c.counts.get(cid, 0) for c in self._chunks)
                spans = [c for c in self._chunks if c.counts]
                if spans:
                    lo, hi = min(c.start for c in spans), max(c.end for c in spans)
            else:
                for m in self._walk(None, None, None):
                    if isinstance(m, ReadProblem):
                        self.problems.append(m)
                    elif isinstance(m, tuple):
                        types.setdefault(m[0], m[1])
                    elif isinstance(m, BagMessage):
                        counts[m.topic] += 1
                        lo = m.log_ns if lo is None else min(lo, m.log_ns)
                        hi = max(hi, m.log_ns)
            self._scan = ({t: TopicSummary(t, types[t], counts[t]) for t in sorted(types)},
                          (lo or 0, hi if lo is not None else 0))
        return self._scan

    def messages(self, topics: Collection[str], start_ns: int | None = None,
                 stop_ns: int | None = None) -> Iterator[Item]:
        for m in self._walk(set(topics), start_ns, stop_ns):
            if not isinstance(m, tuple):
                yield m


def _decompress(hdr: dict[str, bytes], data: bytes) -> bytes:
    comp = hdr.get("compression", b"none").decode()
    if comp == "none":
        return data
    if comp == "bz2":
        return bz2.decompress(data)
    if comp == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise ValueError(f"chunk compression {comp!r} is not supported")
