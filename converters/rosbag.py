"""``rosbag``: depth frames from ROS 1 bags, ROS 2 bags (sqlite3 or MCAP storage) and bare MCAP files.

Input: one bag (a ``.bag`` file, a rosbag2 directory with ``metadata.yaml``, a ``.mcap`` file) or a folder that
holds bags at any depth. One bag is one input (``items_per_unit = 1``) that yields many frames.

Which topics: every depth topic, or those named with ``--topic`` (repeatable). A depth topic is
``sensor_msgs/Image`` with encoding ``16UC1`` (mm), ``32FC1`` (m) or ``mono16`` (unit only with ``--mono16-scale``),
or ``sensor_msgs/CompressedImage`` whose format is a 16-bit PNG (``compressed`` transport) or ``compressedDepth``
(png or RVL; 16UC1 mm or 32FC1 inverse depth). ``--list-topics`` shows them with counts, rates and sizes, and what
else the bag holds.

Which frames: ``--start`` / ``--end`` select by log time in seconds from the bag's first message (with
``--absolute-time``: Unix time in seconds), start inclusive, end exclusive; ``--every N`` keeps every N-th message of
each topic (before decoding, so skipped frames cost nothing); ``--min-interval S`` then keeps a frame only if its
header stamp is at least S seconds after the last kept frame of its topic.

Intrinsics: from the ``camera_info`` beside the depth topic (or ``--camera-info DEPTH=INFO``), matched by exact
header stamp, else the nearest stamp within half a frame period, else the latest one received (see
:mod:`defm_data.convert.sources.ros.camera_info`). ``--intrinsics auto`` takes ``P[:3,:3]`` for ``image_rect*`` topics, else ``K``.

Origin of each sample: ``{"bag": relative path, "topic", "stamp": header stamp in ns, "frame_id"}`` (the log time
stands in where a publisher leaves the header stamp at 0; ``extra.stamp_source`` says so).

Point clouds: with ``--projection camera|range`` the bag's ``sensor_msgs/PointCloud2`` topics (or those named with
``--topic``) become depth frames too, projected into the ``--lidar-camera`` camera_info's camera (extrinsics from
``/tf_static`` or ``--extrinsics``) or as range images (``--lidar-model`` or ``--rows --cols --fov-up --fov-down``,
rows from a ``ring`` field where the clouds have one); see :mod:`defm_data.convert.sources.ros.clouds`.

Bad input: a bag that does not open, or holds no depth topic, is skipped with its reason (naming what it does
hold). Inside a bag, a damaged chunk, a truncated tail, an unknown encoding or a payload that does not decode is
skipped per message or chunk (a ``Skipped`` marker the engine counts by reason in the manifest); the frames that
decode are kept.
"""
from __future__ import annotations

import statistics
from collections import Counter, deque
from dataclasses import dataclass, field
from decimal import Decimal
from pathlib import Path
from typing import Any, Collection, Iterator

from defm_data.convert.converter import (ConversionError, Converter, NothingToConvert, SkipInput,
                                        Skipped, as_skip, option, register)
from defm_data.convert.sources.lidar.cloud import CloudError
from defm_data.convert.sources.lidar.frames import LidarOptions, check_lidar_options
from defm_data.convert.sources.ros.bagreader import (CAMERA_INFO, COMPRESSED_IMAGE, IMAGE, POINTCLOUD2, Bag, BagError,
                                                     BagMessage, ReadProblem, ROS1_SUFFIXES, TopicSummary, bag_kind,
                                                     find_bags, open_bag)
from defm_data.convert.sources.ros.camera_info import (CameraInfoTrack, calibration_from_msg, camera_info_topic_for,
                                       image_topic_base, uses_rectified_matrix)
from defm_data.convert.sources.ros.clouds import CloudFrames, cloud_topics, describe_cloud_topic
from defm_data.convert.sources.ros.compressed_depth import compressed_size, decode_compressed, parse_format, png_info
from defm_data.convert.sources.ros.image_decode import (DEPTH_IMAGE_ENCODINGS, DecodedDepth, DepthDecodeError, canonical_encoding,
                                        decode_image)
from defm_data.format.sample import DepthSample

#: examples kept per skip reason in a bag's summary
_EXAMPLES = 2
#: log-time deltas kept per topic to estimate its frame period
_PERIOD_WINDOW = 32


@dataclass
class RosbagOptions(LidarOptions):
    topic: list[str] = option([], "depth or PointCloud2 topic to convert (repeatable); default: every depth topic "
                                  "of each bag, and every PointCloud2 topic with --projection")
    list_topics: bool = option(False, "list each bag's depth topics (counts, rates, sizes) and its other topics, "
                                      "convert nothing")
    every: int = option(1, "keep every N-th message of each topic (counted in the time range, before decoding)")
    min_interval: float = option(0.0, "seconds: keep a frame only if its stamp is this long after the last kept "
                                      "frame of its topic")
    start: float | None = option(None, "start of the time range in seconds from the bag's first message "
                                       "(log time, inclusive); Unix seconds with --absolute-time")
    end: float | None = option(None, "end of the time range (exclusive), like --start")
    absolute_time: bool = option(False, "read --start/--end as Unix time in seconds, not relative to the bag start")
    camera_info: list[str] = option([], "camera_info topic as DEPTH_TOPIC=INFO_TOPIC (repeatable), or INFO_TOPIC "
                                        "alone with a single --topic; default: the camera_info beside the topic")
    intrinsics: str = option("auto", "matrix taken from camera_info: auto (P for image_rect* topics, else K), K, P "
                                      "or none", choices=("auto", "K", "P", "none"))
    mono16_scale: float | None = option(None, "metres per unit of mono16 Images and 16-bit PNGs whose unit the "
                                              "bag does not state (0.001 for mm); without it they are skipped")
    sensor: str = option("", "sensor name recorded in each sample (default: the depth topic)")
    split: str = option("train", "split recorded in each sample")
    max_depth: float = option(1000.0, "depth beyond this many metres becomes invalid")
    projection: str | None = option(None, "convert PointCloud2 topics too: camera (planar depth in --lidar-camera) "
                                          "or range (spherical range images)", choices=("camera", "range"))
    lidar_camera: str | None = option(None, "camera_info topic whose camera the clouds are projected into "
                                            "(--projection camera; default: the bag's only camera_info topic)")
    extrinsics: str | None = option(None, "calibration YAML with lidar_to_camera (and optionally camera), used "
                                          "instead of /tf_static", path=True)
    camera_tolerance: float = option(0.05, "seconds: a cloud takes the camera_info nearest its stamp within this "
                                           "(a camera_info that never changes matches any time)")


@dataclass
class DepthTopic:
    """A topic found to carry depth, described from its first message."""

    topic: str
    msgtype: str
    count: int
    encoding: str  # Image encoding or CompressedImage format
    width: int | None = None
    height: int | None = None
    msg_bytes: int = 0
    note: str = ""  # e.g. why its frames will be skipped


@dataclass
class BagReport:
    """What happened while reading one bag: skip reasons over its messages / chunks, and how frames got their
    intrinsics (exact, nearest, latest, first, none, uncalibrated, size_mismatch)."""

    skips: Counter = field(default_factory=Counter)
    examples: dict[str, list[str]] = field(default_factory=dict)
    intrinsics: Counter = field(default_factory=Counter)
    messages: int = 0  # depth messages read in the time range

    pending: list[Skipped] = field(default_factory=list)  # handed to the engine as Skipped markers

    def skip(self, reason: str, detail: str) -> None:
        self.skips[reason] += 1
        ex = self.examples.setdefault(reason, [])
        if len(ex) < _EXAMPLES:
            ex.append(detail)
        self.pending.append(Skipped(reason, detail))

    def drain(self) -> Iterator[Skipped]:
        while self.pending:
            yield self.pending.pop(0)


@dataclass
class _TopicState:
    seen: int = 0
    last_kept: int | None = None
    last_log: int | None = None
    deltas: deque = field(default_factory=lambda: deque(maxlen=_PERIOD_WINDOW))


def _stamp_ns(msg: Any) -> int:
    st = msg.header.stamp
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


def _seconds_to_ns(s: float) -> int:
    return int(Decimal(repr(float(s))) * 1_000_000_000)  # via the decimal text: no binary rounding of Unix times


def _short_type(msgtype: str) -> str:
    return msgtype.rsplit("/", 1)[-1] if msgtype.startswith("sensor_msgs/") else msgtype


def classify(bag: Bag, topics: dict[str, TopicSummary], mono16_scale: float | None = None,
             only: Collection[str] = ()) -> tuple[list[DepthTopic], list[TopicSummary]]:
    """Split a bag's topics into depth topics (judged by their first message) and the rest; with ``only``, just
    those topics are examined."""
    depth: list[DepthTopic] = []
    other: list[TopicSummary] = []
    for t in topics.values():
        found = None
        if t.msgtype in (IMAGE, COMPRESSED_IMAGE) and t.count > 0 and (not only or t.topic in only):
            found = _depth_topic(bag, t, mono16_scale)
        (depth.append(found) if found else other.append(t))
    return depth, other


def _depth_topic(bag: Bag, t: TopicSummary, mono16_scale: float | None) -> DepthTopic | None:
    first = bag.first_message(t.topic)
    if first is None:
        return None
    try:
        msg = first.decode()
    except Exception:  # a first message that does not deserialise says nothing about the topic
        return None
    if t.msgtype == IMAGE:
        enc = canonical_encoding(str(msg.encoding))
        if enc not in DEPTH_IMAGE_ENCODINGS:
            return None
        note = "mono16: needs --mono16-scale" if enc == "mono16" and mono16_scale is None else ""
        return DepthTopic(t.topic, t.msgtype, t.count, enc, int(msg.width), int(msg.height), first.nbytes, note)
    fmt = str(msg.format)
    f = parse_format(fmt)
    size = compressed_size(fmt, msg.data)
    if f.is_depth:
        note = "needs --mono16-scale" if f.encoding == "mono16" and mono16_scale is None else ""
    elif f.transport == "compressed" and not f.encoding and f.codec in ("png", ""):
        info = png_info(memoryview(bytes(msg.data[:64])))
        if not (info and info[2] == 16 and info[3] == 0):
            return None
        note = "" if mono16_scale is not None else "16-bit PNG of unstated unit: needs --mono16-scale"
    else:
        return None
    return DepthTopic(t.topic, t.msgtype, t.count, fmt.strip(), size[0] if size else None,
                      size[1] if size else None, first.nbytes, note)


def _bag_bytes(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


NO_DEPTH = (f"no depth topics (sensor_msgs/Image with {'/'.join(DEPTH_IMAGE_ENCODINGS)}, or "
            "sensor_msgs/CompressedImage with a depth format)")


def no_depth_text(other: list[TopicSummary]) -> str:
    has = ", ".join(f"{t.topic} ({t.msgtype}, {t.count} msgs)" for t in other) or "no topics at all"
    return f"{NO_DEPTH}; it has: {has}"


def topic_table(name: str, bag: Bag, mono16_scale: float | None = None) -> list[str]:
    """The ``--list-topics`` report of one bag."""
    topics = bag.topics()
    first, last = bag.time_range()
    dur = (last - first) / 1e9
    lines = [f"{name}  [{bag.kind}, {_bag_bytes(bag.path) / 1e6:.1f} MB, "
             f"{sum(t.count for t in topics.values())} messages over {dur:.1f} s]"]
    depth, other = classify(bag, topics, mono16_scale)
    infos = [t.topic for t in topics.values() if t.msgtype == CAMERA_INFO]
    if depth:
        lines.append(f"  depth topics ({len(depth)}):")
        lines.append(f"    {'topic':44s} {'type':16s} {'encoding / format':30s} {'frames':>7s} {'~Hz':>7s} "
                     f"{'size':>10s} {'KB/msg':>8s}  camera_info")
        for d in depth:
            rate = (d.count - 1) / dur if dur > 0 and d.count > 1 else 0.0
            size = f"{d.width}x{d.height}" if d.width else "?"
            info = camera_info_topic_for(d.topic, infos) or "-"
            lines.append(f"    {d.topic:44s} {_short_type(d.msgtype):16s} {d.encoding:30s} {d.count:7d} {rate:7.2f} "
                         f"{size:>10s} {d.msg_bytes / 1e3:8.1f}  {info}" + (f"  ({d.note})" if d.note else ""))
        lines.append("    (~Hz: frames over the bag's duration)")
    else:
        lines.append(f"  {NO_DEPTH}" + ("" if other else "; the bag has no topics at all"))
    clouds = cloud_topics(topics)
    if clouds:
        lines.append(f"  point cloud topics ({len(clouds)}; converted with --projection camera|range):")
        lines.append(f"    {'topic':44s} {'clouds':>7s} {'~Hz':>7s}  first cloud")
        for t in clouds:
            rate = (t.count - 1) / dur if dur > 0 and t.count > 1 else 0.0
            lines.append(f"    {t.topic:44s} {t.count:7d} {rate:7.2f}  {describe_cloud_topic(bag, t)}")
    other = [t for t in other if t.msgtype != POINTCLOUD2]
    if other:
        lines.append(f"  other topics ({len(other)}):")
        for t in other:
            lines.append(f"    {t.topic:44s} {t.msgtype:40s} {t.count:7d}")
    for p in bag.problems:
        lines.append(f"  damaged ({p.reason}): {p.detail}")
    return lines


@register
class Rosbag(Converter):
    name = "rosbag"
    kind = "bag"
    summary = "depth topics of ROS 1 .bag, ROS 2 bags (sqlite3/MCAP) and .mcap files; --list-topics shows them"
    layout = """BAG.bag | BAG/ (rosbag2: metadata.yaml + *.db3 or *.mcap) | BAG.mcap, or a folder of these
    depth topics: sensor_msgs/Image 16UC1 (mm) / 32FC1 (m) / mono16 (--mono16-scale);
    sensor_msgs/CompressedImage 16-bit PNG or compressedDepth (png/rvl, 16UC1 or 32FC1 inverse depth);
    intrinsics from the camera_info beside each depth topic;
    sensor_msgs/PointCloud2 with --projection camera (camera_info + /tf_static or --extrinsics) | range"""
    Options = RosbagOptions
    options: RosbagOptions
    items_per_unit = 1

    def validate(self) -> None:
        o = self.options
        if o.every < 1:
            raise ConversionError(f"rosbag: --every must be >= 1, got {o.every}")
        if o.min_interval < 0:
            raise ConversionError(f"rosbag: --min-interval must be >= 0, got {o.min_interval}")
        if o.start is not None and o.end is not None and o.end <= o.start:
            raise ConversionError(f"rosbag: --end ({o.end}) must be after --start ({o.start})")
        if o.intrinsics not in ("auto", "K", "P", "none"):
            raise ConversionError(f"rosbag: --intrinsics must be auto, K, P or none, got {o.intrinsics!r}")
        if o.mono16_scale is not None and not o.mono16_scale > 0:
            raise ConversionError(f"rosbag: --mono16-scale must be positive, got {o.mono16_scale}")
        if not o.camera_tolerance >= 0:
            raise ConversionError(f"rosbag: --camera-tolerance must be >= 0 seconds, got {o.camera_tolerance}")
        check_lidar_options(o, self.name, o.projection)
        #: the PointCloud2 half of each bag's reading (None: clouds are not converted)
        self.clouds = CloudFrames(o, o.projection, camera_topic=o.lidar_camera, extrinsics=o.extrinsics,
                                  tolerance_s=o.camera_tolerance, matrix="K" if o.intrinsics == "K" else "P") \
            if o.projection else None
        self._info_map: dict[str, str] = {}
        for spec in o.camera_info:
            depth, sep, info = spec.partition("=")
            if sep:
                self._info_map[depth.strip()] = info.strip()
            elif len(o.topic) == 1:
                self._info_map[o.topic[0]] = spec.strip()
            else:
                raise ConversionError(f"rosbag: --camera-info {spec!r}: give DEPTH_TOPIC=INFO_TOPIC, or name exactly "
                                      "one --topic")
        #: per bag item, what reading it found (skips per message / chunk, intrinsics matches)
        self.reports: dict[str, BagReport] = {}

    # -- inputs -------------------------------------------------------------------------------------------------
    def _bags(self) -> list[Path]:
        assert self.root is not None
        if self.root.is_file() or bag_kind(self.root):
            return find_bags(self.root)
        # the shared enumeration (links, metadata files, odd names); a rosbag2 folder is one bag, never entered
        ros2 = sorted({Path(p).parent for p in self.rel_items("**/metadata.yaml")
                       if bag_kind(self.root / Path(p).parent) == "ros2"})
        files = {p for pattern in (*(f"**/*{s}" for s in ROS1_SUFFIXES), "**/*.mcap") for p in self.rel_items(pattern)}
        inside = {p for p in files if set(Path(p).parents) & set(ros2)}
        return sorted([self.root / d for d in ros2] + [self.root / p for p in files - inside])

    def items(self) -> list[str]:
        if self.options.list_topics:
            # reached only where the CLI does not call info() first; the listing is the message
            raise ConversionError("--list-topics converts nothing:\n" + "\n".join(self.list_topics()))
        bags = self._bags()
        if not bags:
            raise NothingToConvert(f"{self.root}: nothing to convert: no bags (expected .bag or .mcap files, or "
                                   f"rosbag2 directories with metadata.yaml); {self.describe_found()}")
        return [self._item_of(b) for b in bags]

    def _item_of(self, bag: Path) -> str:
        assert self.root is not None
        return bag.name if bag == self.root else str(bag.relative_to(self.root))

    def path(self, item: str) -> Path:
        assert self.root is not None
        return self.root if bag_kind(self.root) else self.root / item

    def sequence_of(self, item: str) -> str:
        return item

    def info(self) -> list[str] | None:
        """What to print instead of converting (``--list-topics``), or None to convert."""
        return self.list_topics() if self.options.list_topics else None

    def list_topics(self) -> list[str]:
        lines: list[str] = []
        bags = self._bags()
        if not bags:
            return [f"no bags under {self.root}"]
        for p in bags:
            name = self._item_of(p)
            try:
                with open_bag(p) as bag:
                    lines += topic_table(name, bag, self.options.mono16_scale)
            except BagError as e:
                lines.append(f"{name}  unreadable: {e}")
        return lines

    # -- one bag -----------------------------------------------------------------------------------------------
    def read(self, item: str) -> Iterator[DepthSample]:
        report = self.reports[item] = BagReport()
        try:
            bag = open_bag(self.path(item))
        except BagError as e:
            raise SkipInput("unreadable_bag", str(e)) from None
        with bag:
            for sample in self._read_bag(item, bag, report):
                yield from report.drain()  # per-message skips, counted by the engine without stopping the bag
                yield sample
        yield from report.drain()

    def sequence_of_sample(self, item: str, sample: DepthSample) -> str:
        # each camera of a bag is its own sequence for stride and near-duplicate removal
        return f"{item}:{sample.origin['topic']}"

    def _read_bag(self, item: str, bag: Bag, report: BagReport) -> Iterator[DepthSample]:
        o = self.options
        topics = bag.topics()
        depth, other = classify(bag, topics, o.mono16_scale, o.topic)
        by_name = {d.topic: d for d in depth}
        cloud_names = [t.topic for t in cloud_topics(topics)] if self.clouds is not None else []
        if o.topic:
            chosen, clouds = [], []
            for t in o.topic:
                if t in by_name:
                    chosen.append(by_name[t])
                elif t in cloud_names:
                    clouds.append(t)
                elif t in topics:
                    hint = " (a PointCloud2: convert it with --projection camera|range)" \
                        if topics[t].msgtype == POINTCLOUD2 else ""
                    report.skip("topic_not_depth", f"{t} ({topics[t].msgtype}) is not a depth topic{hint}")
                else:
                    report.skip("topic_missing", f"{t} is not in this bag")
        else:
            chosen, clouds = depth, cloud_names
        if not chosen and not clouds:
            if o.topic:
                return  # the skip records say which topics were asked for and why none is usable
            if bag.problems:  # nothing usable, and the bag is damaged: the damage is the reason
                raise SkipInput(bag.problems[0].reason, "; ".join(p.detail for p in bag.problems[:_EXAMPLES])
                                + f"; {no_depth_text(other)}")
            raise SkipInput("no_depth_topics", no_depth_text(other) + ("" if self.clouds is None else
                                                                       "; and no PointCloud2 topics"))
        if clouds:
            assert self.clouds is not None
            problem = self.clouds.prepare(bag, topics, report.skip)
            if problem:  # nothing to project into: once per topic, with how many clouds it holds
                for t in clouds:
                    report.skip(problem[0], f"{t} ({topics[t].count} clouds): {problem[1]}")
                clouds = []
        cloud_set = set(clouds)
        first, last = bag.time_range()
        start_ns = stop_ns = None
        if o.start is not None:
            start_ns = _seconds_to_ns(o.start) + (0 if o.absolute_time else first)
        if o.end is not None:
            stop_ns = _seconds_to_ns(o.end) + (0 if o.absolute_time else first)
        infos = [t.topic for t in topics.values() if t.msgtype == CAMERA_INFO]
        pairing = {d.topic: self._info_map.get(d.topic) or camera_info_topic_for(d.topic, infos) for d in chosen}
        tracks = self._camera_info(bag, chosen, pairing, report)
        span = (last - first)
        states = {t: _TopicState() for t in [d.topic for d in chosen] + clouds}
        guess = {d.topic: span / (d.count - 1) if d.count > 1 and span > 0 else None for d in chosen}
        min_gap = _seconds_to_ns(o.min_interval) if o.min_interval > 0 else 0
        skip = report.skip
        for m in bag.messages([d.topic for d in chosen] + clouds, start_ns, stop_ns):
            if isinstance(m, ReadProblem):
                skip(m.reason, m.detail)
                continue
            report.messages += 1
            st = states[m.topic]
            st.seen += 1
            if st.last_log is not None and m.log_ns > st.last_log:
                st.deltas.append(m.log_ns - st.last_log)
            st.last_log = m.log_ns
            if (st.seen - 1) % o.every:
                continue
            where = f"{m.topic} @ {m.log_ns}"
            try:
                msg = m.decode()
            except Exception as e:  # deserialisation of damaged bytes: any library error means "this message"
                skip("undecodable_message", f"{where}: {type(e).__name__}: {e}")
                continue
            stamp = _stamp_ns(msg)
            stamp_source = "header"
            if stamp == 0:
                stamp, stamp_source = m.log_ns, "log_time"
            if min_gap and st.last_kept is not None and abs(stamp - st.last_kept) < min_gap:
                continue
            if m.topic in cloud_set:
                cloud = self._cloud_sample(m, msg, item, stamp, stamp_source, report)
                if cloud is not None:
                    st.last_kept = stamp
                    yield cloud
                continue
            try:
                dec = self._decode(m, msg)
            except Exception as e:  # one message's failure is that message's skip (as_skip says what must stop)
                failure = as_skip(e)
                if failure is None:
                    raise
                reason, detail = (e.reason, e.detail) if isinstance(e, DepthDecodeError) else \
                    (failure.reason, failure.detail)
                skip(reason, f"{where}: {detail}")
                continue
            st.last_kept = stamp
            period = statistics.median(st.deltas) if st.deltas else guess[m.topic]
            yield self._sample(m, msg, dec, item, stamp, stamp_source, pairing[m.topic], tracks, period, report)

    def _cloud_sample(self, m: BagMessage, msg: Any, item: str, stamp: int, stamp_source: str,
                      report: BagReport) -> DepthSample | None:
        """The frame of one PointCloud2 message, or None with its skip recorded."""
        o = self.options
        assert self.clouds is not None
        try:
            return self.clouds.sample(m, msg, item=item, stamp=stamp, split=o.split,
                                      sensor=o.sensor or o.lidar_model or m.topic,
                                      extra={"log_time": m.log_ns, "stamp_source": stamp_source})
        except CloudError as e:
            report.skip(e.reason, e.detail)
        except Exception as e:  # one message's failure is that message's skip (as_skip says what must stop)
            failure = as_skip(e)
            if failure is None:
                raise
            report.skip(failure.reason, f"{m.topic} @ {m.log_ns}: {failure.detail}")
        return None

    def _matrix(self, topic: str) -> str:
        o = self.options
        if o.intrinsics == "auto":
            return "P" if uses_rectified_matrix(topic) else "K"
        return o.intrinsics

    def _camera_info(self, bag: Bag, chosen: list[DepthTopic], pairing: dict[str, str | None],
                     report: BagReport) -> dict[tuple[str, str], CameraInfoTrack]:
        """One pass over the paired camera_info topics (small messages), the whole bag regardless of the range:
        a latched camera_info recorded before ``--start`` still applies."""
        if self.options.intrinsics == "none":
            return {}
        wanted: dict[str, set[str]] = {}
        for d in chosen:
            info = pairing[d.topic]
            if info:
                wanted.setdefault(info, set()).add(self._matrix(d.topic))
        tracks = {(t, mx): CameraInfoTrack(t) for t, mxs in wanted.items() for mx in mxs}
        if not wanted:
            return tracks
        for m in bag.messages(sorted(wanted)):
            if isinstance(m, ReadProblem):
                report.skip(m.reason, m.detail)
                continue
            try:
                msg = m.decode()
                stamp = _stamp_ns(msg)
                for mx in wanted[m.topic]:
                    tracks[(m.topic, mx)].add(stamp, m.log_ns, calibration_from_msg(msg, mx))
            except Exception as e:  # a damaged camera_info: that one message is unusable
                report.skip("undecodable_camera_info", f"{m.topic} @ {m.log_ns}: {type(e).__name__}: {e}")
        return tracks

    def _decode(self, m: BagMessage, msg: Any) -> DecodedDepth:
        o = self.options
        if m.msgtype == IMAGE:
            return decode_image(str(msg.encoding), int(msg.height), int(msg.width), int(msg.step),
                                int(msg.is_bigendian), msg.data, mono16_scale=o.mono16_scale)
        if m.msgtype == COMPRESSED_IMAGE:
            return decode_compressed(str(msg.format), msg.data, mono16_scale=o.mono16_scale)
        raise DepthDecodeError("not_an_image", f"message type {m.msgtype}")

    def _sample(self, m: BagMessage, msg: Any, dec: DecodedDepth, item: str, stamp: int, stamp_source: str,
                info_topic: str | None, tracks: dict[tuple[str, str], CameraInfoTrack], period: float | None,
                report: BagReport) -> DepthSample:
        o = self.options
        h, w = dec.shape
        extra: dict[str, Any] = {"log_time": m.log_ns, "stamp_source": stamp_source}
        intr = None
        how = "none"
        track = tracks.get((info_topic, self._matrix(m.topic))) if info_topic else None
        if track is not None:
            calib, how = track.match(stamp, m.log_ns, period)
            if calib is None:
                how = "uncalibrated" if how != "none" else how
                extra["camera_info"] = {"topic": info_topic, "match": how}
            elif calib.width and (calib.width, calib.height) != (w, h):
                how = f"size_mismatch ({calib.width}x{calib.height} vs {w}x{h})"
                extra["camera_info"] = {"topic": info_topic, "match": how}
            else:
                intr = calib.intrinsics
                extra["camera_info"] = {"topic": info_topic, "match": how, "matrix": self._matrix(m.topic)}
                if calib.distortion:
                    extra["camera_info"]["distortion_model"] = calib.distortion_model
                    extra["camera_info"]["distortion"] = list(calib.distortion)
        report.intrinsics[how.split(" ")[0]] += 1
        origin = {"bag": item, "topic": m.topic, "stamp": stamp, "frame_id": str(msg.header.frame_id)}
        common = dict(origin=origin, source_encoding=dec.encoding, sensor=o.sensor or image_topic_base(m.topic),
                      split=o.split, intrinsics=intr, extra=extra, max_depth=o.max_depth)
        if dec.codes is not None:
            return DepthSample(codes=dec.codes, divisor=dec.divisor, **common)
        return DepthSample(depth=dec.metres, **common)

